"""Pair selection: every pair (the paper's default) or covisibility pruning from (predicted) cameras.

Pixel convention: centre-origin pixels (the centre of the top-left pixel is ``(0, 0)``); a pixel
``(u, v)`` is inside a ``H x W`` image when ``-0.5 <= u <= W - 0.5`` and ``-0.5 <= v <= H - 0.5``.

Covisibility (beyond the paper): view ``i`` is sampled on a regular ``grid`` of pixel centres; each
sample is lifted to 3D with its depth (a per-view depth map, or ``n_depths`` depths spaced uniformly
in inverse depth over ``depth_range``, which sweeps the frustum) and projected into view ``j``.
``overlap[i, j]`` is the fraction of view ``i``'s valid samples that land in front of camera ``j``
and inside its image (and, with depth maps and ``occlusion_rel_tol``, not behind ``j``'s depth).
A pair is kept when ``max(overlap[i, j], overlap[j, i]) >= min_overlap`` (the max keeps a close-up
that lies inside a wide view) and, if given, the angle between the optical axes is at most
``max_angle_deg``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterable, Sequence
from typing import Any

import torch
import torch.nn.functional as F

from selfgeom.errors import BadInputError, ShapeError
from selfgeom.geometry.camera import (
    invert_pose,
    project_points,
    to_homogeneous_pose,
    transform_points,
    unproject_pixels,
)
from selfgeom.geometry.checks import check_pose, check_same_dtype, check_tensor

logger = logging.getLogger(__name__)

__all__ = [
    "CovisiblePairs",
    "all_pairs",
    "covisible_pairs",
    "frustum_overlap",
    "pair_selection_recall",
]


def all_pairs(n_views: int) -> list[tuple[int, int]]:
    """Every pair ``(i, j)`` with ``0 <= i < j < n_views``, in lexicographic order."""
    return [(i, j) for i in range(n_views) for j in range(i + 1, n_views)]


@dataclasses.dataclass(frozen=True, eq=False)
class CovisiblePairs:
    """Selected pairs ``(P, 2)`` int64 (``i < j``, lexicographic), their symmetric ``overlap``
    ``(P,)`` and optical-axis angle ``axis_angle_deg`` ``(P,)``, and the full asymmetric
    ``overlap_matrix`` ``(N, N)`` (row ``i``: fraction of view ``i`` seen by view ``j``)."""

    pairs: torch.Tensor
    overlap: torch.Tensor
    axis_angle_deg: torch.Tensor
    overlap_matrix: torch.Tensor

    def as_list(self) -> list[tuple[int, int]]:
        return [(int(i), int(j)) for i, j in self.pairs.tolist()]


def _sizes(image_hw: tuple[int, int] | Sequence[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    if len(image_hw) == 2 and all(isinstance(x, int) for x in image_hw):
        sizes = [(int(image_hw[0]), int(image_hw[1]))] * n  # type: ignore[arg-type]
    else:
        sizes = [(int(h), int(w)) for h, w in image_hw]  # type: ignore[misc]
    if len(sizes) != n or any(h <= 0 or w <= 0 for h, w in sizes):
        raise ShapeError(f"image_hw must be one (H, W) or {n} positive (H, W) pairs, got {image_hw}")
    return sizes


def _grid_pixels(hw: tuple[int, int], grid: tuple[int, int], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    h, w = hw
    gx, gy = grid
    u = (torch.arange(gx, dtype=dtype, device=device) + 0.5) * (w / gx) - 0.5
    v = (torch.arange(gy, dtype=dtype, device=device) + 0.5) * (h / gy) - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1).reshape(-1, 2)


def _sample_depth_nearest(depth_maps: torch.Tensor, uv_px: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
    """Nearest depth of map ``n`` at image pixels ``uv_px[n]``; 0 outside the map.

    ``depth_maps`` ``(N, h, w)`` may have another resolution than the image ``sizes`` ``(N, 2)``
    (H, W): pixel ``u`` of an image of width ``W`` is ``(u + 0.5) w / W - 0.5`` in the map.
    """
    _n, h, w = depth_maps.shape
    scale = torch.stack([w / sizes[:, 1], h / sizes[:, 0]], dim=-1).to(uv_px.dtype)  # (N, 2)
    uv_d = (uv_px + 0.5) * scale[:, None, :] - 0.5
    norm = torch.stack([2.0 * uv_d[..., 0] / max(w - 1, 1) - 1.0, 2.0 * uv_d[..., 1] / max(h - 1, 1) - 1.0], -1)
    out = F.grid_sample(
        depth_maps[:, None].to(uv_px.dtype), norm[:, None], mode="nearest", padding_mode="zeros", align_corners=True
    )
    return out[:, 0, 0]


def frustum_overlap(
    cam_from_world: torch.Tensor,
    K: torch.Tensor,
    image_hw: tuple[int, int] | Sequence[tuple[int, int]],
    *,
    depth_range: tuple[float, float] | None = None,
    depth_maps: torch.Tensor | None = None,
    grid: tuple[int, int] = (16, 12),
    n_depths: int = 8,
    occlusion_rel_tol: float | None = None,
) -> torch.Tensor:
    """Asymmetric overlap matrix ``(N, N)``: ``[i, j]`` = fraction of view ``i``'s samples seen by ``j``.

    Args:
        cam_from_world: ``(N, 4, 4)`` or ``(N, 3, 4)``.
        K: ``(N, 3, 3)`` for images of ``image_hw``.
        image_hw: one ``(H, W)`` for all views or one per view.
        depth_range: ``(near, far)`` z-depths, ``0 < near < far < inf``; used without depth maps.
        depth_maps: ``(N, h, w)`` z-depth (any resolution; ``<= 0`` or non-finite = invalid).
        grid: samples per view ``(columns, rows)``.
        n_depths: depths per pixel for ``depth_range``.
        occlusion_rel_tol: with depth maps, a sample is hidden in ``j`` when its depth exceeds
            ``j``'s depth there by more than this fraction (or ``j`` has no valid depth there).

    Returns:
        ``(N, N)`` in ``[0, 1]``, diagonal 1 where a view has valid samples.
    """
    check_pose("cam_from_world", cam_from_world)
    check_tensor("K", K, (3, 3))
    check_same_dtype(cam_from_world=cam_from_world, K=K)
    if cam_from_world.ndim != 3 or K.ndim != 3 or K.shape[0] != cam_from_world.shape[0]:
        raise ShapeError(
            f"cam_from_world (N, 4, 4) and K (N, 3, 3) expected, got {tuple(cam_from_world.shape)}, {tuple(K.shape)}"
        )
    if (depth_range is None) == (depth_maps is None):
        raise BadInputError("give exactly one of depth_range and depth_maps")
    n = cam_from_world.shape[0]
    dtype, dev = K.dtype, K.device
    sizes_list = _sizes(image_hw, n)
    sizes = torch.tensor(sizes_list, dtype=dtype, device=dev)
    T = to_homogeneous_pose(cam_from_world)
    uv = torch.stack([_grid_pixels(hw, grid, dtype, dev) for hw in sizes_list])  # (N, G, 2)
    if depth_maps is not None:
        check_tensor("depth_maps", depth_maps, (None, None))
        if depth_maps.ndim != 3 or depth_maps.shape[0] != n:
            raise ShapeError(f"depth_maps must be (N={n}, h, w), got {tuple(depth_maps.shape)}")
        depth = _sample_depth_nearest(depth_maps, uv, sizes)  # (N, G)
        valid = torch.isfinite(depth) & (depth > 0)
        depth = torch.where(valid, depth, torch.ones_like(depth))
    else:
        near, far = depth_range  # type: ignore[misc]
        if not (0.0 < near < far < math.inf):
            raise BadInputError(f"depth_range must satisfy 0 < near < far < inf, got {depth_range}")
        inv = torch.linspace(1.0 / near, 1.0 / far, n_depths, dtype=dtype, device=dev)
        g = uv.shape[1]
        uv = uv.repeat_interleave(n_depths, dim=1)  # (N, G*D, 2)
        depth = (1.0 / inv).repeat(g)[None].expand(n, -1).contiguous()
        valid = torch.ones_like(depth, dtype=torch.bool)
    points_world = transform_points(invert_pose(T), unproject_pixels(uv, depth, K))  # (N, S, 3)
    points_j = transform_points(T[:, None], points_world[None])  # (Nj, Ni, S, 3)
    uv_j, z_j = project_points(points_j, K[:, None])
    h_j, w_j = sizes[:, 0, None, None], sizes[:, 1, None, None]
    seen = (
        (z_j > 1e-9)
        & (uv_j[..., 0] >= -0.5)
        & (uv_j[..., 0] <= w_j - 0.5)
        & (uv_j[..., 1] >= -0.5)
        & (uv_j[..., 1] <= h_j - 0.5)
    )
    if depth_maps is not None and occlusion_rel_tol is not None:
        s = uv_j.shape[2]
        d_j = _sample_depth_nearest(depth_maps, uv_j.reshape(n, n * s, 2), sizes).reshape(n, n, s)
        ok = torch.isfinite(d_j) & (d_j > 0)
        seen &= ok & (z_j <= torch.where(ok, d_j, torch.zeros_like(d_j)) * (1.0 + occlusion_rel_tol))
    seen &= valid[None]
    counts = valid.sum(dim=1).clamp_min(1).to(dtype)  # (Ni,)
    return (seen.sum(dim=2).to(dtype) / counts[None]).T  # [i, j]


def covisible_pairs(
    cam_from_world: torch.Tensor,
    K: torch.Tensor,
    image_hw: tuple[int, int] | Sequence[tuple[int, int]],
    depth_range: tuple[float, float] | None = None,
    depth_maps: torch.Tensor | None = None,
    *,
    min_overlap: float = 0.05,
    max_angle_deg: float | None = None,
    grid: tuple[int, int] = (16, 12),
    n_depths: int = 8,
    occlusion_rel_tol: float | None = None,
) -> CovisiblePairs:
    """Pairs whose frustums overlap (see the module docstring for the rule).

    Args: as :func:`frustum_overlap`, plus ``min_overlap`` in ``[0, 1]`` on the symmetric
    overlap and ``max_angle_deg`` on the angle between the optical axes (``None``: no test).

    Returns:
        :class:`CovisiblePairs`.
    """
    ov = frustum_overlap(
        cam_from_world,
        K,
        image_hw,
        depth_range=depth_range,
        depth_maps=depth_maps,
        grid=grid,
        n_depths=n_depths,
        occlusion_rel_tol=occlusion_rel_tol,
    )
    n = ov.shape[0]
    sym = torch.maximum(ov, ov.T)
    axes = cam_from_world[:, 2, :3]  # world direction of each camera's +z axis (row 3 of R)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    angle = torch.rad2deg(torch.arccos((axes @ axes.T).clamp(-1.0, 1.0)))
    ii, jj = torch.triu_indices(n, n, offset=1, device=ov.device)
    keep = sym[ii, jj] >= min_overlap
    if max_angle_deg is not None:
        keep &= angle[ii, jj] <= max_angle_deg
    ii, jj = ii[keep], jj[keep]
    logger.debug("covisibility kept %d of %d pairs", int(keep.sum()), n * (n - 1) // 2)
    return CovisiblePairs(
        pairs=torch.stack([ii, jj], dim=-1),
        overlap=sym[ii, jj],
        axis_angle_deg=angle[ii, jj],
        overlap_matrix=ov,
    )


def _pair_set(pairs: Iterable[Any] | torch.Tensor) -> set[tuple[int, int]]:
    rows = pairs.tolist() if isinstance(pairs, torch.Tensor) else list(pairs)
    return {(min(int(a), int(b)), max(int(a), int(b))) for a, b in rows}


def pair_selection_recall(
    selected: Iterable[Any] | torch.Tensor, truth: Iterable[Any] | torch.Tensor, n_views: int
) -> dict[str, float]:
    """Recall of the truly overlapping pairs ``truth`` by ``selected``, and the pair fraction.

    Returns:
        ``recall`` = |selected ∩ truth| / |truth| (1 when ``truth`` is empty), ``precision``,
        ``fraction`` = |selected| / (N (N - 1) / 2), and the counts.
    """
    sel, tru = _pair_set(selected), _pair_set(truth)
    total = n_views * (n_views - 1) // 2
    hit = len(sel & tru)
    return {
        "recall": hit / len(tru) if tru else 1.0,
        "precision": hit / len(sel) if sel else 1.0,
        "fraction": len(sel) / total if total else 0.0,
        "n_selected": float(len(sel)),
        "n_true": float(len(tru)),
        "n_all": float(total),
    }
