"""Ray-cast rendering of a synthetic scene: RGB, exact z-depth, normals and ids per pixel.

Threads: rendering is a long stream of small tensor ops, for which torch's intra-op thread pool
only adds synchronisation (100x slower on a loaded 2-core machine). :func:`render_view` therefore
runs with one intra-op thread (:func:`one_intra_op_thread`, restored afterwards); scale out by
generating scenes in parallel processes.

Pixel convention: centre-origin (the centre of the top-left pixel is ``(0, 0)``); each pixel is
rendered with one ray through its centre, so ``depth_m[r, c]`` is the exact z-depth of the surface
at ``(u, v) = (c, r)`` (computed in float64, stored as float32). Pixels without a surface (the
outdoor sky) have ``depth_m = 0``, ``valid = False``, normal 0 and ids -1.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Iterator

import numpy as np
import torch

from selfgeom.datasets.synthetic.primitives import PrimitiveSet, RayHits, cast_rays
from selfgeom.datasets.synthetic.textures import Lighting, MaterialTable, Sky, albedo, shade, sky_colour
from selfgeom.errors import ConfigError, ShapeError
from selfgeom.geometry.camera import camera_centers, pixel_grid, unproject_pixels

logger = logging.getLogger(__name__)

__all__ = ["RenderedView", "SceneGeometry", "camera_rays", "cast_camera_rays", "one_intra_op_thread", "render_view"]

_TILE = 64
"""Views are rendered in square tiles of this many pixels a side: a tile's narrow ray cone culls
most primitives and its temporaries stay in cache."""


@dataclasses.dataclass(frozen=True)
class SceneGeometry:
    """Everything needed to render: primitives, materials, light, and the sky (outdoor only)."""

    primitives: PrimitiveSet
    materials: MaterialTable
    lighting: Lighting
    sky: Sky | None
    """``None`` for closed scenes; a ray that escapes then renders black with invalid depth."""


@dataclasses.dataclass(frozen=True)
class RenderedView:
    """One rendered view (``H x W``)."""

    rgb: torch.Tensor
    """``(H, W, 3)`` uint8."""
    depth_m: torch.Tensor
    """``(H, W)`` float32 z-depth in metres, 0 where invalid."""
    valid: torch.Tensor
    """``(H, W)`` bool, ``depth_m > 0``."""
    normal_world: torch.Tensor
    """``(H, W, 3)`` float32 unit normals facing the camera, world frame; 0 where invalid."""
    prim_id: torch.Tensor
    """``(H, W)`` int32 primitive index, -1 where invalid."""
    object_id: torch.Tensor
    """``(H, W)`` int32 object index, -1 where invalid."""


@contextlib.contextmanager
def one_intra_op_thread() -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(1)``; the previous count is restored on exit.

    The setting is process-wide: torch work in other threads meanwhile also runs on one thread.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _check_camera(K: torch.Tensor, cam_from_world: torch.Tensor) -> None:
    if K.shape != (3, 3) or K.dtype != torch.float64:
        raise ShapeError(f"K must be a (3, 3) float64 tensor, got {tuple(K.shape)} {K.dtype}")
    if cam_from_world.shape not in ((4, 4), (3, 4)) or cam_from_world.dtype != torch.float64:
        raise ShapeError(
            f"cam_from_world must be a (4, 4) or (3, 4) float64 tensor, got {tuple(cam_from_world.shape)} {cam_from_world.dtype}"
        )


def camera_rays(
    K: torch.Tensor, cam_from_world: torch.Tensor, uv_px: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World rays through pixels, scaled so that the ray parameter is the z-depth.

    Args:
        K: ``(3, 3)`` float64.
        cam_from_world: ``(4, 4)`` or ``(3, 4)`` float64.
        uv_px: ``(N, 2)`` float64 centre-origin pixel coordinates.

    Returns:
        ``origin`` ``(1, 3)`` (the camera centre) and ``directions`` ``(N, 3)`` (world frame,
        camera-frame z component exactly 1).
    """
    _check_camera(K, cam_from_world)
    d_cam = unproject_pixels(uv_px, torch.ones(uv_px.shape[0], dtype=torch.float64), K)
    R = cam_from_world[:3, :3]
    d_world = torch.stack(
        [d_cam[:, 0] * R[0, k] + d_cam[:, 1] * R[1, k] + d_cam[:, 2] * R[2, k] for k in range(3)], dim=1
    )
    return camera_centers(cam_from_world[None])[0][None], d_world


def cast_camera_rays(
    geometry: SceneGeometry, K: torch.Tensor, cam_from_world: torch.Tensor, uv_px: torch.Tensor
) -> RayHits:
    """Exact surface hits of the rays through ``uv_px`` (``(N, 2)``); ``hits.t`` is z-depth."""
    origin, directions = camera_rays(K, cam_from_world, uv_px)
    return cast_rays(geometry.primitives, origin, directions)


def _render_rays(
    geometry: SceneGeometry, origin: torch.Tensor, directions: torch.Tensor, f_px: float
) -> tuple[RayHits, torch.Tensor]:
    """Hits and linear RGB ``(N, 3)`` float64 of one block of camera rays."""
    hits = cast_rays(geometry.primitives, origin, directions)
    hit = hits.hit
    rgb = torch.zeros((directions.shape[0], 3), dtype=torch.float64)
    rows = torch.nonzero(hit).flatten()
    if rows.numel():
        d = directions[rows]
        d_len = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        n = hits.normal_world[rows]
        cos = ((n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2]) / d_len).abs()
        footprint = hits.t[rows] / f_px / cos.clamp_min(0.2)
        base = albedo(geometry.materials, hits.material_id[rows], hits.point_local[rows], footprint)
        rgb[rows] = shade(base, hits.point_world[rows], n, geometry.lighting)
    misses = torch.nonzero(~hit).flatten()
    if misses.numel() and geometry.sky is not None:
        angle = torch.full((misses.numel(),), 1.0 / f_px, dtype=torch.float64)
        rgb[misses] = sky_colour(geometry.sky, directions[misses], angle)
    elif misses.numel():
        logger.warning("%d rays escaped a closed scene; they render black with invalid depth", misses.numel())
    return hits, rgb


def render_view(
    geometry: SceneGeometry,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    height: int,
    width: int,
    *,
    noise_sigma: float = 0.0,
    noise_rng: np.random.Generator | None = None,
) -> RenderedView:
    """Render one view.

    Args:
        geometry: the scene.
        K: ``(3, 3)`` float64 intrinsics (pixels, centre-origin).
        cam_from_world: ``(4, 4)`` float64.
        height, width: image size.
        noise_sigma: Gaussian noise std in 8-bit levels, added before quantisation.
        noise_rng: source of the noise (required when ``noise_sigma > 0``).

    Returns:
        The rendered view.
    """
    if noise_sigma > 0 and noise_rng is None:
        raise ConfigError("render_view: noise_sigma > 0 needs a noise_rng")
    _check_camera(K, cam_from_world)
    f_px = float(torch.sqrt(K[0, 0] * K[1, 1]))
    noise = None
    if noise_sigma > 0 and noise_rng is not None:
        noise = noise_sigma * torch.from_numpy(noise_rng.standard_normal(size=(height, width, 3)))
    rgb8 = torch.empty((height, width, 3), dtype=torch.uint8)
    depth = torch.empty((height, width), dtype=torch.float32)
    normal = torch.empty((height, width, 3), dtype=torch.float32)
    prim_id = torch.empty((height, width), dtype=torch.int32)
    object_id = torch.empty((height, width), dtype=torch.int32)
    with one_intra_op_thread():
        _render_tiles(geometry, K, cam_from_world, f_px, noise, (rgb8, depth, normal, prim_id, object_id))
    return RenderedView(
        rgb=rgb8, depth_m=depth, valid=depth > 0, normal_world=normal, prim_id=prim_id, object_id=object_id
    )


def _render_tiles(
    geometry: SceneGeometry,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    f_px: float,
    noise: torch.Tensor | None,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
) -> None:
    """Fill the output images ``(rgb8, depth, normal, prim_id, object_id)`` tile by tile.

    ``noise`` ``(H, W, 3)`` is added to the 8-bit levels before rounding.
    """
    rgb8, depth, normal, prim_id, object_id = out
    height, width = depth.shape
    for r in range(0, height, _TILE):
        for c in range(0, width, _TILE):
            th, tw = min(_TILE, height - r), min(_TILE, width - c)
            uv = pixel_grid(th, tw, dtype=torch.float64).reshape(-1, 2) + torch.tensor([c, r], dtype=torch.float64)
            origin, directions = camera_rays(K, cam_from_world, uv)
            hits, rgb = _render_rays(geometry, origin, directions, f_px)
            levels = rgb.reshape(th, tw, 3) * 255.0
            if noise is not None:
                levels = levels + noise[r : r + th, c : c + tw]
            rgb8[r : r + th, c : c + tw] = torch.round(levels).clamp(0, 255).to(torch.uint8)
            depth[r : r + th, c : c + tw] = hits.t.masked_fill(~hits.hit, 0.0).to(torch.float32).reshape(th, tw)
            normal[r : r + th, c : c + tw] = hits.normal_world.to(torch.float32).reshape(th, tw, 3)
            prim_id[r : r + th, c : c + tw] = hits.prim_id.to(torch.int32).reshape(th, tw)
            object_id[r : r + th, c : c + tw] = hits.object_id.to(torch.int32).reshape(th, tw)
