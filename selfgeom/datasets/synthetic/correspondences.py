"""Ground-truth pixel correspondences between two views of a synthetic scene.

Pixels are centre-origin (the centre of the top-left pixel is ``(0, 0)``). A pixel of view ``i``
is lifted with its z-depth, transformed with the GT poses and projected into view ``j``. It
corresponds when the projection lies inside image ``j`` (``-0.5 <= u <= W - 0.5``, same for ``v``)
in front of the camera, and passes the occlusion test: view ``j``'s z-depth at the projected
position ``z_j_surface`` agrees with the point's z-depth ``z_j`` in view ``j``,
``|z_j_surface - z_j| <= occlusion_tol * z_j``. View ``j``'s depth is evaluated exactly at the
sub-pixel position by casting its ray into the analytic scene (no depth-map interpolation, so
no false matches across depth edges).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING

import torch

from selfgeom.datasets.synthetic.render import cast_camera_rays, one_intra_op_thread
from selfgeom.errors import ShapeError
from selfgeom.geometry.camera import invert_pose, pixel_grid, project_points, transform_points, unproject_pixels

if TYPE_CHECKING:
    from selfgeom.datasets.synthetic.scene import SyntheticScene

logger = logging.getLogger(__name__)

__all__ = ["GTCorrespondences", "gt_correspondences", "reproject_to_view"]


@dataclasses.dataclass(frozen=True)
class GTCorrespondences:
    """``M`` corresponding pixels of views ``i`` and ``j``."""

    uv_i_px: torch.Tensor
    """``(M, 2)`` float32 pixel centres in view ``i``."""
    uv_j_px: torch.Tensor
    """``(M, 2)`` float32 sub-pixel positions in view ``j``."""
    depth_i_m: torch.Tensor
    """``(M,)`` float32 z-depth in view ``i``."""
    depth_j_m: torch.Tensor
    """``(M,)`` float32 z-depth of the same points in view ``j``."""


def _check_views(scene: SyntheticScene, i: int, j: int) -> None:
    n = len(scene.views)
    if not (0 <= i < n and 0 <= j < n):
        raise ShapeError(f"view indices ({i}, {j}) out of range for {n} views")


def _project_and_test(
    scene: SyntheticScene, i: int, j: int, uv_i: torch.Tensor, depth_i: torch.Tensor, occlusion_tol: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """uv in ``j`` ``(N, 2)``, z in ``j`` ``(N,)`` and the visibility mask ``(N,)`` (float64)."""
    T_i, T_j = scene.cam_from_world[i], scene.cam_from_world[j]
    points_cam_i = unproject_pixels(uv_i, depth_i, scene.K)
    points_world = transform_points(invert_pose(T_i), points_cam_i)
    uv_j, z_j = project_points(transform_points(T_j, points_world), scene.K)
    h, w = scene.config.height, scene.config.width
    inside = (
        (z_j > 1e-6) & (uv_j[:, 0] >= -0.5) & (uv_j[:, 0] <= w - 0.5) & (uv_j[:, 1] >= -0.5) & (uv_j[:, 1] <= h - 0.5)
    )
    visible = torch.zeros_like(inside)
    rows = torch.nonzero(inside).flatten()
    if rows.numel():
        with one_intra_op_thread():
            hits = cast_camera_rays(scene.geometry, scene.K, T_j, uv_j[rows])
        agree = (hits.t - z_j[rows]).abs() <= occlusion_tol * z_j[rows]
        visible[rows] = hits.hit & agree
    return uv_j, z_j, visible


def gt_correspondences(
    scene: SyntheticScene,
    i: int,
    j: int,
    *,
    max_points: int | None = None,
    occlusion_tol: float = 1e-3,
    seed: int = 0,
) -> GTCorrespondences:
    """All (or ``max_points`` seeded random) valid pixels of view ``i`` visible in view ``j``.

    Uses view ``i``'s stored float32 depth map and the GT poses; rows are in raster order of
    view ``i``.

    Args:
        scene: a generated scene.
        i, j: view indices.
        max_points: subsample the valid pixels of view ``i`` to at most this many *before* the
            visibility test (``None``: all).
        occlusion_tol: relative depth tolerance of the occlusion test.
        seed: seed of the subsampling.
    """
    _check_views(scene, i, j)
    view = scene.views[i]
    h, w = view.depth_m.shape
    uv = pixel_grid(h, w, dtype=torch.float64).reshape(-1, 2)
    depth = view.depth_m.reshape(-1).to(torch.float64)
    idx = torch.nonzero(depth > 0).flatten()
    if max_points is not None and idx.numel() > max_points:
        gen = torch.Generator().manual_seed(seed)
        idx = torch.sort(idx[torch.randperm(idx.numel(), generator=gen)[:max_points]]).values
    uv_j, z_j, visible = _project_and_test(scene, i, j, uv[idx], depth[idx], occlusion_tol)
    return GTCorrespondences(
        uv_i_px=uv[idx][visible].to(torch.float32),
        uv_j_px=uv_j[visible].to(torch.float32),
        depth_i_m=depth[idx][visible].to(torch.float32),
        depth_j_m=z_j[visible].to(torch.float32),
    )


def reproject_to_view(
    scene: SyntheticScene, i: int, j: int, uv_i_px: torch.Tensor, *, occlusion_tol: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """GT position in view ``j`` of arbitrary sub-pixel points of view ``i`` (e.g. keypoints).

    The depth at ``uv_i_px`` is exact (ray cast), not read from the depth map.

    Args:
        uv_i_px: ``(N, 2)`` centre-origin pixels of view ``i`` (any float dtype).

    Returns:
        ``uv_j_px`` ``(N, 2)`` float64 and ``visible`` ``(N,)`` bool (surface hit in ``i``, inside
        and unoccluded in ``j``); ``uv_j_px`` is meaningless where not visible.
    """
    _check_views(scene, i, j)
    if uv_i_px.ndim != 2 or uv_i_px.shape[1] != 2:
        raise ShapeError(f"uv_i_px must have shape (N, 2), got {tuple(uv_i_px.shape)}")
    uv = uv_i_px.to(torch.float64)
    with one_intra_op_thread():
        hits = cast_camera_rays(scene.geometry, scene.K, scene.cam_from_world[i], uv)
    depth = torch.where(hits.hit, hits.t, torch.ones_like(hits.t))
    uv_j, _, visible = _project_and_test(scene, i, j, uv, depth, occlusion_tol)
    return uv_j, visible & hits.hit
