"""Procedural solid textures, sky and Lambert shading.

A texture is a function of the 3D surface point in the primitive's *local* frame (a solid
texture), so every view sees the same colour at the same surface point and textures move with
their primitive. Components, mixed per material:

- fractal value noise (5 octaves, lacunarity 2, gain 0.5),
- a 3D checker (anisotropic cells: tiles, window grids),
- warped stripes (wood, wallpaper),
- random blobs: thresholded low-frequency noise in a contrasting colour (sharp-edged shapes
  that give SIFT corners).

Anti-aliasing is analytic: each component is band-limited by the pixel footprint on the surface
(``footprint_m``): noise octaves whose period is under ~4 pixels fade to their mean, and pattern
edges are smoothed over one pixel. So textures do not shimmer between views and a pixel's colour
is close to the surface's local mean colour at that scale.

Only integer hashing, +, *, /, sqrt and comparisons are used (no transcendental functions), so
renders are bit-reproducible on any IEEE machine.
"""

from __future__ import annotations

import colorsys
import dataclasses
import logging
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

logger = logging.getLogger(__name__)

__all__ = [
    "Lighting",
    "Material",
    "MaterialStyle",
    "MaterialTable",
    "Sky",
    "albedo",
    "build_material_table",
    "sample_material",
    "sample_sky",
    "shade",
    "sky_colour",
    "value_noise",
]

MaterialStyle = Literal[
    "wall", "floor", "ceiling", "wood", "painted", "poster", "facade", "roof", "ground", "foliage", "stone"
]

_OCTAVES = 5
_MASK31 = 0x7FFFFFFF


@dataclasses.dataclass(frozen=True)
class Material:
    """Parameters of one procedural material (plain numbers; lengths in metres)."""

    palette: tuple[tuple[float, float, float], ...]
    """4 RGB colours in [0, 1] at texture values 0, 1/3, 2/3, 1; their brightness is not monotonic
    (the darkest and brightest of the style's range are among them), so noise level sets make edges."""
    weights: tuple[float, float, float]
    """Mix of (fractal noise, checker, stripes); sums to 1."""
    noise_period_m: float
    """Period of the coarsest noise octave."""
    contrast: float
    """Gain of the fractal noise around 0.5 (noise sums cluster near the mean)."""
    checker_m: tuple[float, float, float]
    stripe_dir: tuple[float, float, float]
    stripe_period_m: float
    stripe_warp: float
    """Stripe displacement by the noise, in stripe periods."""
    blob_period_m: float
    blob_threshold: float
    """Noise level above which a blob starts; 1 disables blobs."""
    blob_colour: tuple[float, float, float]
    seed: int
    offset_m: tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class MaterialTable:
    """All materials as tensors (``M`` materials), indexed by ``material_id``."""

    palette: torch.Tensor  # (M, 4, 3)
    weights: torch.Tensor  # (M, 3)
    noise_freq: torch.Tensor  # (M,)
    contrast: torch.Tensor  # (M,)
    checker_m: torch.Tensor  # (M, 3)
    stripe_dir: torch.Tensor  # (M, 3)
    stripe_period_m: torch.Tensor  # (M,)
    stripe_warp: torch.Tensor  # (M,)
    blob_freq: torch.Tensor  # (M,)
    blob_threshold: torch.Tensor  # (M,)
    blob_colour: torch.Tensor  # (M, 3)
    seed: torch.Tensor  # (M,) int64
    offset_m: torch.Tensor  # (M, 3)


@dataclasses.dataclass(frozen=True)
class Lighting:
    """A point light (indoor) or a directional sun (outdoor) plus ambient light."""

    kind: Literal["point", "directional"]
    vector: tuple[float, float, float]
    """Light position (point) or unit direction towards the light (directional), world frame."""
    ambient: float


@dataclasses.dataclass(frozen=True)
class Sky:
    """Sky colour as a function of the view direction only (a background at infinity)."""

    horizon: tuple[float, float, float]
    zenith: tuple[float, float, float]
    below: tuple[float, float, float]
    cloud_colour: tuple[float, float, float]
    cloud_freq: float
    """Cycles per unit of direction vector."""
    cloud_threshold: float
    seed: int


# (dominant-pattern probabilities for (noise, checker, stripes), length-scale range in metres,
#  value range of the palette, saturation range)
_STYLES: dict[str, tuple[tuple[float, float, float], tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "wall": ((0.7, 0.1, 0.2), (0.15, 0.6), (0.25, 0.95), (0.1, 0.7)),
    "floor": ((0.5, 0.35, 0.15), (0.2, 0.6), (0.15, 0.85), (0.1, 0.6)),
    "ceiling": ((0.7, 0.2, 0.1), (0.2, 0.8), (0.45, 0.98), (0.0, 0.35)),
    "wood": ((0.1, 0.0, 0.9), (0.04, 0.15), (0.2, 0.8), (0.35, 0.75)),
    "painted": ((0.6, 0.2, 0.2), (0.08, 0.4), (0.1, 0.95), (0.3, 0.95)),
    "poster": ((0.5, 0.25, 0.25), (0.03, 0.2), (0.05, 1.0), (0.4, 1.0)),
    "facade": ((0.2, 0.7, 0.1), (1.0, 3.5), (0.2, 0.95), (0.05, 0.5)),
    "roof": ((0.5, 0.2, 0.3), (0.5, 2.0), (0.1, 0.6), (0.05, 0.4)),
    "ground": ((0.5, 0.4, 0.1), (0.3, 2.0), (0.15, 0.8), (0.1, 0.5)),
    "foliage": ((0.9, 0.0, 0.1), (0.3, 1.2), (0.1, 0.6), (0.4, 0.8)),
    "stone": ((0.6, 0.3, 0.1), (0.3, 1.5), (0.25, 0.85), (0.0, 0.3)),
}
_STYLE_HUES = {"foliage": (0.22, 0.4), "ground": (0.05, 0.35)}


def _palette(
    rng: np.random.Generator,
    value_range: tuple[float, float],
    sat_range: tuple[float, float],
    hue_range: tuple[float, float] | None,
) -> tuple[tuple[float, float, float], ...]:
    hue = rng.uniform(*hue_range) if hue_range else rng.uniform(0.0, 1.0)
    lo, hi = value_range
    values = np.array([lo, hi, rng.uniform(lo, hi), rng.uniform(lo, hi)])
    rng.shuffle(values)  # non-monotonic ramp: noise level sets give edges, not only gradients
    colours = []
    for k in range(4):
        h = (hue + rng.uniform(-0.08, 0.08) + (0.5 if rng.uniform() < 0.2 else 0.0)) % 1.0
        s = rng.uniform(*sat_range)
        colours.append(tuple(float(c) for c in colorsys.hsv_to_rgb(h, s, float(values[k]))))
    return tuple(colours)


def _triple(values: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))


def sample_material(rng: np.random.Generator, style: MaterialStyle, *, scale: float = 1.0) -> Material:
    """A random material of a style; ``scale`` multiplies all its length scales."""
    probs, (s_lo, s_hi), value_range, sat_range = _STYLES[style]
    length = float(np.exp(rng.uniform(np.log(s_lo), np.log(s_hi)))) * scale
    dominant = int(rng.choice(3, p=np.asarray(probs) / sum(probs)))
    raw = rng.uniform(0.05, 0.35, size=3)
    raw[dominant] = rng.uniform(0.8, 1.2)
    weights = raw / raw.sum()
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    palette = _palette(rng, value_range, sat_range, _STYLE_HUES.get(style))
    blob_hue = rng.uniform()
    blob_colour = colorsys.hsv_to_rgb(blob_hue, rng.uniform(0.3, 1.0), rng.choice([0.2, 0.95]) * rng.uniform(0.8, 1.0))
    return Material(
        palette=palette,
        weights=(float(weights[0]), float(weights[1]), float(weights[2])),
        noise_period_m=length * float(rng.uniform(2.0, 5.0)),
        contrast=float(rng.uniform(1.8, 2.8)),
        checker_m=_triple(length * rng.uniform(0.6, 1.6, size=3)),
        stripe_dir=_triple(direction),
        stripe_period_m=length * float(rng.uniform(0.3, 0.8)),
        stripe_warp=float(rng.uniform(0.0, 1.5)),
        blob_period_m=length * float(rng.uniform(1.0, 3.0)),
        blob_threshold=float(rng.uniform(0.55, 0.72)) if rng.uniform() < 0.85 else 1.0,
        blob_colour=_triple(blob_colour),
        seed=int(rng.integers(0, 2**31 - 1)),
        offset_m=_triple(rng.uniform(0.0, 1000.0, size=3)),
    )


def build_material_table(materials: Sequence[Material]) -> MaterialTable:
    """Pack materials into tensors (``material_id`` = position in ``materials``)."""

    def t(values: list, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        return torch.tensor(values, dtype=dtype)

    return MaterialTable(
        palette=t([m.palette for m in materials]).reshape(-1, 4, 3),
        weights=t([m.weights for m in materials]).reshape(-1, 3),
        noise_freq=t([1.0 / m.noise_period_m for m in materials]),
        contrast=t([m.contrast for m in materials]),
        checker_m=t([m.checker_m for m in materials]).reshape(-1, 3),
        stripe_dir=t([m.stripe_dir for m in materials]).reshape(-1, 3),
        stripe_period_m=t([m.stripe_period_m for m in materials]),
        stripe_warp=t([m.stripe_warp for m in materials]),
        blob_freq=t([1.0 / m.blob_period_m for m in materials]),
        blob_threshold=t([m.blob_threshold for m in materials]),
        blob_colour=t([m.blob_colour for m in materials]).reshape(-1, 3),
        seed=t([m.seed for m in materials], torch.int64),
        offset_m=t([m.offset_m for m in materials]).reshape(-1, 3),
    )


def sample_sky(rng: np.random.Generator) -> Sky:
    """A random daytime sky."""
    hue = rng.uniform(0.55, 0.65)
    zenith = colorsys.hsv_to_rgb(hue, rng.uniform(0.45, 0.75), rng.uniform(0.7, 0.9))
    horizon = colorsys.hsv_to_rgb(hue + rng.uniform(-0.03, 0.03), rng.uniform(0.1, 0.25), rng.uniform(0.85, 1.0))
    below = colorsys.hsv_to_rgb(rng.uniform(0.05, 0.15), rng.uniform(0.1, 0.3), rng.uniform(0.4, 0.6))
    return Sky(
        horizon=_triple(horizon),
        zenith=_triple(zenith),
        below=_triple(below),
        cloud_colour=(0.97, 0.97, 0.98),
        cloud_freq=float(rng.uniform(2.0, 4.0)),
        cloud_threshold=float(rng.uniform(0.5, 0.62)),
        seed=int(rng.integers(0, 2**31 - 1)),
    )


# --------------------------------------------------------------------------- noise


def _mix(h: torch.Tensor) -> torch.Tensor:
    """Integer avalanche (xorshift-multiply-xorshift-multiply-xorshift, as ``lowbias32``) on 31 bits.

    Products stay below 2**62, so int64 never overflows and results are exact everywhere.
    """
    h = h ^ (h >> 15)
    h = (h * 0x2C1B3C6D) & _MASK31
    h = h ^ (h >> 12)
    h = (h * 0x297A2D39) & _MASK31
    return h ^ (h >> 15)


def _fade(t: torch.Tensor) -> torch.Tensor:
    """Quintic fade ``6t^5 - 15t^4 + 10t^3`` (C2-continuous noise)."""
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


_P = (73856093, 19349663, 83492791)
_CORNERS = [dx * _P[0] + dy * _P[1] + dz * _P[2] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
"""Lattice hash offsets of the 8 cell corners, in (dx, dy, dz) binary order."""


def value_noise(p: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    """3D value noise in ``[0, 1]``: hashed lattice values, quintic interpolation.

    Args:
        p: ``(*S, 3)`` float64 coordinates in lattice units.
        seed: ``(*S,)`` int64 seeds (each selects an independent noise field).

    Returns:
        ``(*S,)`` float64.
    """
    fl = torch.floor(p)
    w = _fade(p - fl)
    i = fl.to(torch.int64)
    base = i[..., 0] * _P[0] + i[..., 1] * _P[1] + i[..., 2] * _P[2] + (seed & _MASK31) * 1000003
    h = _mix((base[..., None] + torch.tensor(_CORNERS)) & _MASK31)
    v = h.to(torch.float64) * (1.0 / 2**31)  # (*S, 8)
    wx, wy, wz = w[..., 0, None], w[..., 1, None], w[..., 2, None]
    vz = v[..., 0::2] + (v[..., 1::2] - v[..., 0::2]) * wz  # (*S, 4): (dx, dy)
    vy = vz[..., 0::2] + (vz[..., 1::2] - vz[..., 0::2]) * wy  # (*S, 2): dx
    return (vy[..., 0:1] + (vy[..., 1:2] - vy[..., 0:1]) * wx)[..., 0]


def _dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise dot product of ``(N, 3)`` tensors, summed in a fixed order."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _smoothstep(e0: torch.Tensor | float, e1: torch.Tensor | float, x: torch.Tensor) -> torch.Tensor:
    t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _square_wave(x: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """Square wave of period 1 in ``[-1, 1]`` with edges smoothed over ``width`` (in periods)."""
    tri = (2.0 * (x - torch.floor(x)) - 1.0).abs()  # 1 at integers, 0 at half-integers
    half = width.clamp(1e-6, 0.5)
    return 2.0 * _smoothstep(0.5 - half, 0.5 + half, tri) - 1.0


def _octave_coords(q: torch.Tensor, freq: torch.Tensor) -> torch.Tensor:
    """``(N, OCTAVES, 3)`` lattice coordinates of the noise octaves."""
    scale = freq[:, None] * torch.tensor([2.0**k for k in range(_OCTAVES)], dtype=torch.float64)
    return q[:, None, :] * scale[..., None]


def _octave_sum(noise: torch.Tensor, freq: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
    """Fractal sum in [0, 1] of octave noise ``(N, OCTAVES)``; octaves finer than ~4 px fade to 0.5."""
    value = torch.zeros_like(freq)
    amp, total = 1.0, 0.0
    for k in range(_OCTAVES):
        fade = ((1.0 / (freq * float(2**k)) / footprint - 2.0) * 0.5).clamp(0.0, 1.0)
        value = value + amp * (fade * noise[:, k] + (1.0 - fade) * 0.5)
        total += amp
        amp *= 0.5
    return value / total


def _fbm(q: torch.Tensor, freq: torch.Tensor, seed: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
    """Fractal value noise in [0, 1] at ``q`` ``(N, 3)`` with base frequency ``freq`` ``(N,)``."""
    seeds = seed[:, None] + 7919 * torch.arange(_OCTAVES)
    return _octave_sum(value_noise(_octave_coords(q, freq), seeds), freq, footprint)


def _palette_lookup(palette: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear colour ramp through 4 colours: ``(N, 4, 3)``, ``v`` ``(N,)`` -> ``(N, 3)``."""
    x = v.clamp(0.0, 1.0) * 3.0
    k = torch.floor(x).clamp_max(2.0)
    frac = (x - k)[:, None]
    k = k.to(torch.int64)
    rows = torch.arange(v.shape[0])
    c0 = palette[rows, k]
    c1 = palette[rows, k + 1]
    return c0 + (c1 - c0) * frac


def albedo(
    table: MaterialTable, material_id: torch.Tensor, p_local: torch.Tensor, footprint_m: torch.Tensor
) -> torch.Tensor:
    """Surface colour at local points.

    Args:
        table: the scene materials.
        material_id: ``(N,)`` int64.
        p_local: ``(N, 3)`` float64 points in the primitive's local frame (metres).
        footprint_m: ``(N,)`` float64 pixel footprint on the surface (metres).

    Returns:
        ``(N, 3)`` float64 linear RGB in [0, 1].
    """
    m = material_id
    q = p_local + table.offset_m[m]
    seed = table.seed[m]
    freq, blob_freq = table.noise_freq[m], table.blob_freq[m]
    # one noise evaluation for the fractal octaves and the two blob octaves
    coords = torch.cat(
        [
            _octave_coords(q, freq),
            q[:, None, :] * blob_freq[:, None, None],
            q[:, None, :] * (3.0 * blob_freq)[:, None, None],
            q[:, None, :] * (1.7 * blob_freq)[:, None, None],
        ],
        dim=1,
    )
    seeds = seed[:, None] + torch.tensor([7919 * k for k in range(_OCTAVES)] + [101, 211, 307])
    noise = value_noise(coords, seeds)
    fbm = _octave_sum(noise[:, :_OCTAVES], freq, footprint_m)
    fbm = (0.5 + (fbm - 0.5) * table.contrast[m]).clamp(0.0, 1.0)

    cell = table.checker_m[m]
    checker = torch.ones_like(fbm)
    for axis in range(3):
        checker = checker * _square_wave(q[:, axis] / cell[:, axis], footprint_m / cell[:, axis])
    checker = 0.5 + 0.5 * checker

    period = table.stripe_period_m[m]
    d = table.stripe_dir[m]
    x = _dot3(q, d) / period + table.stripe_warp[m] * (fbm - 0.5)
    stripes = 0.5 + 0.5 * _square_wave(x, footprint_m / period)

    w = table.weights[m]
    v = w[:, 0] * fbm + w[:, 1] * checker + w[:, 2] * stripes
    # keep some noise detail inside checker/stripe patterns (texture at every scale)
    v = 0.8 * v + 0.2 * fbm
    colour = _palette_lookup(table.palette[m], v)

    blob_field = 0.7 * noise[:, _OCTAVES] + 0.3 * noise[:, _OCTAVES + 1]
    edge = (footprint_m * blob_freq * 1.5).clamp(0.01, 0.5)
    thr = table.blob_threshold[m]
    blob = _smoothstep(thr - edge, thr + edge, blob_field)
    colour = colour + (table.blob_colour[m] - colour) * blob[:, None]
    spots = _smoothstep(thr - edge, thr + edge, 0.6 * noise[:, _OCTAVES + 2] + 0.4 * noise[:, _OCTAVES + 1])
    return colour + (1.0 - table.blob_colour[m] - colour) * spots[:, None]


def sky_colour(sky: Sky, directions: torch.Tensor, pixel_angle_rad: torch.Tensor) -> torch.Tensor:
    """Sky colour of view directions (``(N, 3)``, any length); ``pixel_angle_rad`` ``(N,)``."""
    norm = torch.sqrt(_dot3(directions, directions))[:, None]
    u = directions / norm
    elev = u[:, 2]
    t = lambda c: torch.tensor(c, dtype=torch.float64)
    grad = t(sky.horizon) + (t(sky.zenith) - t(sky.horizon)) * _smoothstep(0.0, 0.6, elev)[:, None]
    seed = torch.full((u.shape[0],), sky.seed, dtype=torch.int64)
    freq = torch.full((u.shape[0],), sky.cloud_freq, dtype=torch.float64)
    clouds = _fbm(u, freq, seed, pixel_angle_rad)
    cover = _smoothstep(sky.cloud_threshold - 0.06, sky.cloud_threshold + 0.06, clouds) * _smoothstep(0.0, 0.15, elev)
    colour = grad + (t(sky.cloud_colour) - grad) * cover[:, None]
    below = _smoothstep(0.0, -0.02, elev)[:, None]
    return colour + (t(sky.below) - colour) * below


def shade(
    albedo_rgb: torch.Tensor, points_world: torch.Tensor, normals_world: torch.Tensor, lighting: Lighting
) -> torch.Tensor:
    """Lambert + ambient: ``albedo * (ambient + (1 - ambient) * max(0, n . l))`` (no shadows).

    View-independent, so a surface point has the same colour in every view.
    """
    light = torch.tensor(lighting.vector, dtype=torch.float64)
    if lighting.kind == "point":
        to_light = light[None] - points_world
        to_light = to_light / torch.sqrt(_dot3(to_light, to_light)).clamp_min(1e-9)[:, None]
    else:
        to_light = light[None].expand_as(points_world)
    lambert = _dot3(normals_world, to_light).clamp_min(0.0)
    return albedo_rgb * (lighting.ambient + (1.0 - lighting.ambient) * lambert)[:, None]
