"""Procedural layouts: a furnished room (indoor) or building blocks on a ground plane (outdoor).

World frame: metres, z up, the floor / ground at ``z = 0``, the scene centred on the z axis.
The camera trajectory is drawn first; objects are then placed by rejection sampling so that
every primitive keeps a clearance (:data:`INDOOR_CLEARANCE_M`, :data:`OUTDOOR_CLEARANCE_M`) from
every camera centre, and a final check re-verifies the clearance with exact signed distances.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable

import numpy as np
import torch

from selfgeom.datasets.synthetic import trajectories
from selfgeom.datasets.synthetic.config import SyntheticSceneConfig
from selfgeom.datasets.synthetic.primitives import (
    PrimitiveKind,
    PrimitiveSpec,
    build_primitive_set,
    signed_distance,
)
from selfgeom.datasets.synthetic.render import SceneGeometry
from selfgeom.datasets.synthetic.textures import (
    Lighting,
    Material,
    MaterialStyle,
    Sky,
    build_material_table,
    sample_material,
    sample_sky,
)
from selfgeom.errors import GeometryError
from selfgeom.geometry.camera import camera_centers

logger = logging.getLogger(__name__)

__all__ = ["INDOOR_CLEARANCE_M", "OUTDOOR_CLEARANCE_M", "Layout", "build_layout"]

INDOOR_CLEARANCE_M = 0.45
OUTDOOR_CLEARANCE_M = 2.0
_INDOOR_PLACEMENT_M = 0.6
_OUTDOOR_PLACEMENT_M = 6.0
"""Objects are placed this far from every camera (so none fills a view); the clearance check
afterwards only requires the smaller *_CLEARANCE_M."""
_PLACEMENT_TRIES = 200
_TRAJECTORY_TRIES = 10

Rot = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
Maker = Callable[[float, float, float, int], tuple[list[PrimitiveSpec], float]]
"""``make(x, y, yaw, object_id) -> (primitives, footprint radius)`` of an object standing at (x, y)."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """A scene's geometry and camera poses."""

    geometry: SceneGeometry
    cam_from_world: torch.Tensor
    """``(V, 4, 4)`` float64."""
    min_camera_distance_m: float
    """Smallest distance between a camera centre and a surface (at least half the clearance)."""


def _rot_from_columns(x: np.ndarray, z: np.ndarray) -> Rot:
    """world_from_local with local x along ``x`` and local z along ``z`` (orthonormalised)."""
    z = z / np.linalg.norm(z)
    x = x - np.dot(x, z) * z
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return _tup(np.stack([x, y, z], axis=1))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _tup(m: np.ndarray) -> Rot:
    return (_triple(m[0]), _triple(m[1]), _triple(m[2]))


def _triple(v: np.ndarray | tuple[float, ...]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


_IDENTITY: Rot = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class _Builder:
    """Accumulates primitives and materials; ``object_id`` groups the primitives of one object."""

    def __init__(self, rng: np.random.Generator, texture_scale: float) -> None:
        self.rng = rng
        self.texture_scale = texture_scale
        self.specs: list[PrimitiveSpec] = []
        self.materials: list[Material] = []
        self.n_objects = 0

    def material(self, style: MaterialStyle) -> int:
        self.materials.append(sample_material(self.rng, style, scale=self.texture_scale))
        return len(self.materials) - 1

    def new_object(self) -> int:
        self.n_objects += 1
        return self.n_objects - 1

    @staticmethod
    def spec(
        kind: PrimitiveKind,
        centre: np.ndarray | tuple[float, ...],
        rot: Rot,
        size: tuple[float, float, float],
        obj: int,
        mat: int,
    ) -> PrimitiveSpec:
        return PrimitiveSpec(kind=kind, centre=_triple(centre), rotation=rot, size=size, object_id=obj, material_id=mat)


def _clear_of_cameras(specs: list[PrimitiveSpec], centres: torch.Tensor, clearance: float) -> bool:
    sdf = signed_distance(build_primitive_set(specs), centres)
    return bool((sdf >= clearance).all())


def _place(
    b: _Builder,
    centres: torch.Tensor,
    clearance: float,
    discs: list[tuple[float, float, float]],
    sample_xy: Callable[[], tuple[float, float]],
    make: Maker,
    materials: list[MaterialStyle],
    half_extent: tuple[float, float],
) -> bool:
    """Rejection-sample one object: footprint inside ``|x|, |y| <= half_extent``, free of other
    footprints, and ``clearance`` from every camera. ``make``'s material ids index ``materials``."""
    mats = [b.material(style) for style in materials]
    obj = b.n_objects
    for _ in range(_PLACEMENT_TRIES):
        x, y = sample_xy()
        yaw = b.rng.uniform(0.0, 2 * math.pi)
        specs, radius = make(x, y, yaw, obj)
        specs = [dataclasses.replace(s, material_id=mats[s.material_id]) for s in specs]
        if abs(x) + radius > half_extent[0] or abs(y) + radius > half_extent[1]:
            continue
        if any(math.hypot(x - dx, y - dy) < radius + dr + 0.05 for dx, dy, dr in discs):
            continue
        # cheap necessary test first: no camera above the footprint disc
        if bool((torch.hypot(centres[:, 0] - x, centres[:, 1] - y) < radius + 0.25 * clearance).any()):
            continue
        if not _clear_of_cameras(specs, centres, clearance):
            continue
        discs.append((x, y, radius))
        b.specs.extend(specs)
        b.new_object()
        return True
    return False


# --------------------------------------------------------------------------- indoor objects


def _table(b: _Builder) -> Maker:
    rng = b.rng
    w, d, height = rng.uniform(0.7, 1.3), rng.uniform(0.5, 0.8), rng.uniform(0.65, 0.8)
    leg_r = rng.uniform(0.02, 0.04)
    ball = rng.uniform() < 0.6
    ball_r = rng.uniform(0.08, 0.18)
    ball_uv = rng.uniform(-0.5, 0.5, size=2) * np.array([w, d]) * 0.6

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        R = _rot_z(yaw)
        c = np.array([x, y, 0.0])
        specs = [b.spec("box", c + [0.0, 0.0, height - 0.025], _tup(R), (w / 2, d / 2, 0.025), obj, 0)]
        leg_h = (height - 0.05) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                p = c + R @ np.array([sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), leg_h])
                specs.append(b.spec("cylinder", p, _IDENTITY, (leg_r, leg_r, leg_h), obj, 1))
        if ball:
            p = c + R @ np.array([ball_uv[0], ball_uv[1], height + ball_r])
            specs.append(b.spec("sphere", p, _tup(R), (ball_r, ball_r, ball_r), obj, 2))
        return specs, math.hypot(w, d) / 2

    return make


def _cabinet(b: _Builder) -> Maker:
    w, d, h = b.rng.uniform(0.4, 1.1), b.rng.uniform(0.3, 0.6), b.rng.uniform(0.5, 2.0)

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        return [b.spec("box", (x, y, h / 2), _tup(_rot_z(yaw)), (w / 2, d / 2, h / 2), obj, 0)], math.hypot(w, d) / 2

    return make


def _ball(b: _Builder) -> Maker:
    r = b.rng.uniform(0.15, 0.45)

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        return [b.spec("sphere", (x, y, r), _tup(_rot_z(yaw)), (r, r, r), obj, 0)], r

    return make


def _upright_cylinder(b: _Builder, radius: tuple[float, float], half_height: tuple[float, float]) -> Maker:
    """A cylinder standing on the ground, its radius and half height drawn from the two ranges."""
    r, hh = b.rng.uniform(*radius), b.rng.uniform(*half_height)

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        return [b.spec("cylinder", (x, y, hh), _tup(_rot_z(yaw)), (r, r, hh), obj, 0)], r

    return make


def _barrel(b: _Builder) -> Maker:
    return _upright_cylinder(b, (0.12, 0.35), (0.2, 0.6))


def _log(b: _Builder) -> Maker:
    r, hl = b.rng.uniform(0.1, 0.25), b.rng.uniform(0.3, 0.8)

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        rot = _rot_from_columns(np.array([0.0, 0.0, 1.0]), axis)
        return [b.spec("cylinder", (x, y, r), rot, (r, r, hl), obj, 0)], hl

    return make


def _crate(b: _Builder) -> Maker:
    half = b.rng.uniform(0.15, 0.35, size=3)
    tilt = math.radians(b.rng.uniform(10.0, 35.0))

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        R = _rot_z(yaw) @ _rot_x(tilt)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        lift = -float((corners @ R.T)[:, 2].min())
        return [b.spec("box", (x, y, lift), _tup(R), _triple(half), obj, 0)], float(np.linalg.norm(half))

    return make


def _indoor(config: SyntheticSceneConfig, rng: np.random.Generator) -> Layout:
    b = _Builder(rng, config.texture_scale)
    lx, ly, lz = rng.uniform(5.0, 8.0), rng.uniform(4.5, 7.0), rng.uniform(2.6, 3.2)
    clearance = INDOOR_CLEARANCE_M
    orbit_r = rng.uniform(0.5, 0.62) * min(lx, ly) / 2

    poses = _contained_trajectory(config, rng, orbit_r, lx, ly, lz, clearance)
    centres = camera_centers(poses)

    room = b.new_object()
    eps = 1e-3  # walls overlap slightly at the edges so no ray slips through a corner
    faces = [  # centre, local x, inward normal, half extents
        ((0.0, 0.0, 0.0), (1, 0, 0), (0, 0, 1), (lx / 2 + eps, ly / 2 + eps), "floor"),
        ((0.0, 0.0, lz), (1, 0, 0), (0, 0, -1), (lx / 2 + eps, ly / 2 + eps), "ceiling"),
        ((-lx / 2, 0.0, lz / 2), (0, 1, 0), (1, 0, 0), (ly / 2 + eps, lz / 2 + eps), "wall"),
        ((lx / 2, 0.0, lz / 2), (0, 1, 0), (-1, 0, 0), (ly / 2 + eps, lz / 2 + eps), "wall"),
        ((0.0, -ly / 2, lz / 2), (1, 0, 0), (0, 1, 0), (lx / 2 + eps, lz / 2 + eps), "wall"),
        ((0.0, ly / 2, lz / 2), (1, 0, 0), (0, -1, 0), (lx / 2 + eps, lz / 2 + eps), "wall"),
    ]
    walls = []
    for centre, xa, normal, (hx, hy), style in faces:
        rot = _rot_from_columns(np.array(xa, float), np.array(normal, float))
        b.specs.append(b.spec("quad", centre, rot, (hx, hy, 0.0), room, b.material(style)))
        if style == "wall":
            walls.append((np.array(centre), np.array(xa, float), np.array(normal, float), hx))

    discs: list[tuple[float, float, float]] = []
    central = config.trajectory == "orbit"
    kinds = ["table", "cabinet", "ball", "barrel", "log", "crate", "poster", "rug"]
    probs = np.array([0.15, 0.18, 0.14, 0.12, 0.07, 0.1, 0.17, 0.07])
    n_flat = 0
    for k in range(config.n_objects):
        kind = kinds[int(rng.choice(len(kinds), p=probs / probs.sum()))]
        if kind in ("poster", "rug"):
            obj = b.new_object()
            n_flat += 1
            offset = 0.004 + 0.002 * n_flat  # distinct offsets: no coplanar overlaps
            if kind == "poster":
                centre, xa, normal, hw = walls[int(rng.integers(len(walls)))]
                w, h = rng.uniform(0.4, 1.4), rng.uniform(0.3, 1.0)
                along = rng.uniform(-(hw - w / 2 - 0.1), hw - w / 2 - 0.1)
                zc = rng.uniform(max(0.9, h / 2 + 0.3), lz - h / 2 - 0.3)
                p = centre + along * xa + offset * normal
                p[2] = zc
                rot = _rot_from_columns(xa, normal)
                b.specs.append(b.spec("quad", p, rot, (w / 2, h / 2, 0.0), obj, b.material("poster")))
            else:
                w, d, yaw = rng.uniform(1.0, 2.5), rng.uniform(0.8, 2.0), rng.uniform(0, 2 * math.pi)
                x, y = rng.uniform(-lx / 4, lx / 4), rng.uniform(-ly / 4, ly / 4)
                rot = _tup(_rot_z(yaw))
                b.specs.append(b.spec("quad", (x, y, offset), rot, (w / 2, d / 2, 0.0), obj, b.material("painted")))
            continue
        make, styles = {
            "table": (_table, ["wood", "painted", "painted"]),
            "cabinet": (_cabinet, [str(rng.choice(["wood", "painted"]))]),
            "ball": (_ball, ["painted"]),
            "barrel": (_barrel, [str(rng.choice(["wood", "painted", "stone"]))]),
            "log": (_log, ["wood"]),
            "crate": (_crate, [str(rng.choice(["wood", "painted"]))]),
        }[kind]
        in_centre = central and k % 3 == 0

        def sample_xy(in_centre: bool = in_centre) -> tuple[float, float]:
            if in_centre:
                r, a = orbit_r * 0.6 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
                return r * math.cos(a), r * math.sin(a)
            return rng.uniform(-lx / 2 + 0.3, lx / 2 - 0.3), rng.uniform(-ly / 2 + 0.3, ly / 2 - 0.3)

        inside = (lx / 2 - 0.02, ly / 2 - 0.02)
        if not _place(b, centres, _INDOOR_PLACEMENT_M, discs, sample_xy, make(b), styles, inside):
            logger.debug("no free spot for a %s; skipped", kind)

    light = (rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), lz - 0.3)
    lighting = Lighting(kind="point", vector=light, ambient=float(rng.uniform(0.35, 0.45)))
    return _finish(b, poses, lighting, None, clearance)


def _contained_trajectory(
    config: SyntheticSceneConfig,
    rng: np.random.Generator,
    orbit_r: float,
    lx: float,
    ly: float,
    lz: float,
    clearance: float,
) -> torch.Tensor:
    """Draw indoor trajectories until every camera is inside the room with clearance."""
    for _ in range(_TRAJECTORY_TRIES):
        poses = _indoor_trajectory(config, rng, orbit_r, lx, ly)
        c = camera_centers(poses)
        inside = (c[:, 0].abs() <= lx / 2 - clearance) & (c[:, 1].abs() <= ly / 2 - clearance)
        inside &= (c[:, 2] >= clearance) & (c[:, 2] <= lz - clearance)
        if bool(inside.all()):
            return poses
        logger.debug("indoor trajectory left the room; resampling")
    raise GeometryError(f"no indoor {config.trajectory} trajectory inside the room after {_TRAJECTORY_TRIES} draws")


def _indoor_trajectory(
    config: SyntheticSceneConfig, rng: np.random.Generator, orbit_r: float, lx: float, ly: float
) -> torch.Tensor:
    jit = {"rot_jitter_deg": config.rot_jitter_deg, "pos_jitter_m": config.pos_jitter_m}
    if config.trajectory == "orbit":
        target = (0.0, 0.0, rng.uniform(0.6, 1.0))
        return trajectories.orbit(rng, config.n_views, centre=target, radius_m=orbit_r, height_m=(1.2, 1.8), **jit)
    if config.trajectory == "look_around":
        pos = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(1.4, 1.7))
        return trajectories.look_around(
            rng,
            config.n_views,
            position=pos,
            pitch_deg=(-30.0, 15.0),
            rot_jitter_deg=config.rot_jitter_deg,
            pos_jitter_m=3 * config.pos_jitter_m,
        )
    radii = (0.5 * lx / 2, 0.5 * ly / 2)
    return trajectories.walk(
        rng,
        config.n_views,
        centre=(0.0, 0.0),
        radius_m=radii,
        height_m=(1.4, 1.7),
        arc_deg=270.0,
        inward_deg=50.0,
        **jit,
    )


# --------------------------------------------------------------------------- outdoor


def _building(b: _Builder) -> Maker:
    rng = b.rng
    w, d, h = rng.uniform(4.0, 10.0), rng.uniform(4.0, 10.0), rng.uniform(4.0, 16.0)
    top = rng.uniform() < 0.5
    tw, td, th = w * rng.uniform(0.3, 0.7), d * rng.uniform(0.3, 0.7), rng.uniform(1.5, 4.0)

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        rot = _tup(_rot_z(yaw))
        specs = [b.spec("box", (x, y, h / 2), rot, (w / 2, d / 2, h / 2), obj, 0)]
        if top:
            specs.append(b.spec("box", (x, y, h + th / 2), rot, (tw / 2, td / 2, th / 2), obj, 1))
        return specs, math.hypot(w, d) / 2

    return make


def _tree(b: _Builder) -> Maker:
    rng = b.rng
    tr, th, cr = rng.uniform(0.15, 0.35), rng.uniform(1.0, 2.2), rng.uniform(1.2, 2.6)

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        rot = _tup(_rot_z(yaw))
        return [
            b.spec("cylinder", (x, y, th), rot, (tr, tr, th), obj, 0),
            b.spec("sphere", (x, y, 2 * th + 0.7 * cr), rot, (cr, cr, cr), obj, 1),
        ], cr

    return make


def _tower(b: _Builder) -> Maker:
    return _upright_cylinder(b, (1.5, 3.0), (3.0, 8.0))


def _dome(b: _Builder) -> Maker:
    r = b.rng.uniform(2.0, 4.0)

    def make(x: float, y: float, yaw: float, obj: int) -> tuple[list[PrimitiveSpec], float]:
        return [b.spec("sphere", (x, y, 0.0), _tup(_rot_z(yaw)), (r, r, r), obj, 0)], r

    return make


def _outdoor(config: SyntheticSceneConfig, rng: np.random.Generator) -> Layout:
    b = _Builder(rng, config.texture_scale)
    clearance = OUTDOOR_CLEARANCE_M
    ground_half = 90.0
    cam_r = rng.uniform(24.0, 34.0)
    jit = {"rot_jitter_deg": config.rot_jitter_deg, "pos_jitter_m": 5 * config.pos_jitter_m}
    if config.trajectory == "orbit":
        target = (0.0, 0.0, rng.uniform(2.0, 4.0))
        poses = trajectories.orbit(rng, config.n_views, centre=target, radius_m=cam_r, height_m=(1.6, 8.0), **jit)
    elif config.trajectory == "look_around":
        pos = (rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), 1.7)
        half_vfov_deg = math.degrees(math.atan(config.height / (2.0 * config.focal_px)))
        pitch = (-15.0, min(20.0, 0.8 * half_vfov_deg))  # keep the horizon in view: never only sky
        poses = trajectories.look_around(rng, config.n_views, position=pos, pitch_deg=pitch, **jit)
    else:
        radii = (cam_r * rng.uniform(0.7, 0.85), cam_r * rng.uniform(0.7, 0.85))
        poses = trajectories.walk(
            rng,
            config.n_views,
            centre=(0.0, 0.0),
            radius_m=radii,
            height_m=(1.6, 1.8),
            arc_deg=160.0,
            inward_deg=70.0,
            **jit,
        )
    centres = camera_centers(poses)

    ground = b.new_object()
    b.specs.append(
        b.spec("quad", (0.0, 0.0, 0.0), _IDENTITY, (ground_half, ground_half, 0.0), ground, b.material("ground"))
    )

    discs: list[tuple[float, float, float]] = []
    kinds = ["building", "tree", "tower", "dome"]
    probs = np.array([0.55, 0.25, 0.1, 0.1])
    for k in range(config.n_objects):
        kind = kinds[int(rng.choice(len(kinds), p=probs))]
        make, styles = {
            "building": (_building, ["facade", "roof"]),
            "tree": (_tree, ["wood", "foliage"]),
            "tower": (_tower, [str(rng.choice(["facade", "stone"]))]),
            "dome": (_dome, ["stone"]),
        }[kind]
        inner = config.trajectory != "look_around" and k % 5 < 3

        def sample_xy(inner: bool = inner) -> tuple[float, float]:
            lo, hi = (
                (0.0, 0.55 * cam_r) if inner else (1.3 * cam_r if config.trajectory != "look_around" else 10.0, 60.0)
            )
            r, a = math.sqrt(rng.uniform(lo * lo, hi * hi)), rng.uniform(0, 2 * math.pi)
            return r * math.cos(a), r * math.sin(a)

        inside = (ground_half - 1.0, ground_half - 1.0)
        if not _place(b, centres, _OUTDOOR_PLACEMENT_M, discs, sample_xy, make(b), styles, inside):
            logger.debug("no free spot for a %s; skipped", kind)

    elev, azim = math.radians(rng.uniform(30.0, 65.0)), rng.uniform(0.0, 2 * math.pi)
    sun = (math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev))
    lighting = Lighting(kind="directional", vector=sun, ambient=float(rng.uniform(0.4, 0.5)))
    return _finish(b, poses, lighting, sample_sky(rng), clearance)


def _finish(b: _Builder, poses: torch.Tensor, lighting: Lighting, sky: Sky | None, clearance: float) -> Layout:
    prims = build_primitive_set(b.specs)
    sdf = signed_distance(prims, camera_centers(poses))
    worst = float(sdf.min())
    if worst < 0.5 * clearance:
        raise GeometryError(f"a camera is {worst:.3f} m from a surface (clearance {clearance} m)")
    geometry = SceneGeometry(primitives=prims, materials=build_material_table(b.materials), lighting=lighting, sky=sky)
    return Layout(geometry=geometry, cam_from_world=poses, min_camera_distance_m=worst)


def build_layout(config: SyntheticSceneConfig, rng: np.random.Generator) -> Layout:
    """The scene geometry and camera poses of a config (all draws from ``rng``)."""
    return _indoor(config, rng) if config.kind == "indoor" else _outdoor(config, rng)
