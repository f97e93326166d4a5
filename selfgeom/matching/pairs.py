"""Pair selection: every pair (the paper's default), sequential and retrieval pairs for long captures,
or covisibility pruning from (predicted) cameras.

Long captures (:class:`PairSelectionConfig`, what the match stage uses): all ``N (N - 1) / 2``
pairs grow quadratically, so above ``all_pairs_max_views`` views the ``auto`` mode matches each
view with the next ``window`` views in capture order (the manifest's order) and with its
``retrieval_k`` most similar views outside that window by a global image descriptor
(:func:`vlad_descriptors`, built from the views' own local descriptors): revisits and loop
closures that the window misses, and longer baselines that keep a long chain from drifting.
Selection needs no cameras: the match stage runs before anything is adapted, and pairs chosen
from the baseline's cameras would follow the baseline's pose errors.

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
from typing import Any, Literal

import torch
import torch.nn.functional as F

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.geometry.camera import (
    invert_pose,
    project_points,
    to_homogeneous_pose,
    transform_points,
    unproject_pixels,
)
from selfgeom.geometry.checks import check_pose, check_same_dtype, check_tensor
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = [
    "CovisiblePairs",
    "PairSelection",
    "PairSelectionConfig",
    "all_pairs",
    "covisible_pairs",
    "frustum_overlap",
    "pair_selection_recall",
    "retrieval_pairs",
    "select_pairs",
    "sequential_pairs",
    "vlad_descriptors",
]

PairMode = Literal["auto", "all", "sequential", "retrieval", "sequential+retrieval"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class PairSelectionConfig(StageConfig):
    """Which view pairs are matched (see the module docstring)."""

    mode: PairMode = "auto"
    """``all``: every pair (the paper). ``sequential``: each view with the next ``window`` views.
    ``retrieval``: each view with its ``retrieval_k`` most similar views. ``sequential+retrieval``:
    the window, plus each view's ``retrieval_k`` most similar views outside it (revisits, loop
    closures). ``auto``: ``all`` up to ``all_pairs_max_views`` views, ``sequential+retrieval`` above."""
    all_pairs_max_views: int = 30
    """``auto`` matches every pair of a scene with at most this many views (435 pairs at 30)."""
    window: int = 5
    """Sequential neighbours of each view, in capture order."""
    retrieval_k: int = 5
    """Most similar views per view by the global descriptor (outside the window with ``sequential+retrieval``)."""
    retrieval_clusters: int = 32
    """Visual words of the per-scene VLAD vocabulary."""

    def validate(self) -> None:
        if self.all_pairs_max_views < 2:
            raise ConfigError(f"PairSelectionConfig.all_pairs_max_views must be >= 2, got {self.all_pairs_max_views}")
        if self.window < 0 or self.retrieval_k < 0 or self.retrieval_clusters < 1:
            raise ConfigError("PairSelectionConfig: window and retrieval_k must be >= 0, retrieval_clusters >= 1")
        if self.mode == "sequential" and self.window < 1:
            raise ConfigError("PairSelectionConfig: mode 'sequential' needs window >= 1")
        if self.mode == "retrieval" and self.retrieval_k < 1:
            raise ConfigError("PairSelectionConfig: mode 'retrieval' needs retrieval_k >= 1")
        if self.mode in ("auto", "sequential+retrieval") and self.window + self.retrieval_k < 1:
            raise ConfigError(f"PairSelectionConfig: mode {self.mode!r} needs window + retrieval_k >= 1")


@dataclasses.dataclass(frozen=True)
class PairSelection:
    """The pairs ``(i, j)``, ``i < j``, lexicographic; the mode that chose them and why."""

    pairs: list[tuple[int, int]]
    mode: str
    reason: str

    def record(self, n_views: int) -> dict[str, Any]:
        """JSON-ready summary for the stage output and run record."""
        total = n_views * (n_views - 1) // 2
        return {
            "mode": self.mode,
            "reason": self.reason,
            "n_views": n_views,
            "n_pairs": len(self.pairs),
            "n_pairs_all": total,
        }


def sequential_pairs(n_views: int, window: int) -> list[tuple[int, int]]:
    """Each view ``i`` with views ``i + 1 .. i + window``, lexicographic."""
    return [(i, j) for i in range(n_views) for j in range(i + 1, min(n_views, i + window + 1))]


def _kmeans(x: torch.Tensor, k: int, iters: int, generator: torch.Generator) -> torch.Tensor:
    """Lloyd's k-means on unit rows ``x`` ``(S, D)``: centres ``(k, D)``, seeded by ``generator``."""
    centres = x[torch.randperm(x.shape[0], generator=generator, device="cpu")[:k].to(x.device)].clone()
    for _ in range(iters):
        assign = (x @ centres.T).argmax(dim=1)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k).to(x.dtype)
        empty = counts == 0
        centres = torch.where(empty[:, None], centres, sums / counts.clamp_min(1)[:, None])
    return centres


def vlad_descriptors(
    descriptors: Sequence[torch.Tensor],
    *,
    n_clusters: int = 32,
    iters: int = 10,
    max_samples: int = 50_000,
    seed: int = 0,
) -> torch.Tensor:
    """Global descriptor of each view from its local descriptors (VLAD, Jegou et al. 2010).

    A vocabulary of ``n_clusters`` words is learnt by k-means on at most ``max_samples`` of the
    scene's own descriptors (a seeded subsample); a view's descriptor sums the residuals of its
    local descriptors to their nearest word, L2-normalised per word (intra-normalisation), then
    signed square root and global L2 normalisation.

    Args:
        descriptors: per view ``(K_v, D)`` (any ``K_v >= 0``), one dtype and device.

    Returns:
        ``(N, n_clusters * D)``, unit rows (zero for a view without descriptors).
    """
    if not descriptors:
        raise BadInputError("vlad_descriptors needs at least one view")
    dim = descriptors[0].shape[-1]
    ref = descriptors[0]
    rows = [F.normalize(d.reshape(-1, dim).to(torch.float32), dim=1) for d in descriptors]
    pool = torch.cat(rows) if rows else ref.new_zeros(0, dim)
    n = len(rows)
    if pool.shape[0] == 0:
        return pool.new_zeros(n, n_clusters * dim)
    gen = torch.Generator().manual_seed(seed)
    if pool.shape[0] > max_samples:
        pool = pool[torch.randperm(pool.shape[0], generator=gen)[:max_samples].to(pool.device)]
    k = min(n_clusters, pool.shape[0])
    centres = _kmeans(pool, k, iters, gen)
    out = pool.new_zeros(n, n_clusters, dim)
    for v, d in enumerate(rows):
        if d.shape[0] == 0:
            continue
        assign = (d @ centres.T).argmax(dim=1)
        out[v, :k].index_add_(0, assign, d - centres[assign])
    out = F.normalize(out, dim=2)
    out = torch.sign(out) * out.abs().sqrt()
    return F.normalize(out.reshape(n, -1), dim=1)


def retrieval_pairs(global_descriptors: torch.Tensor, k: int, min_gap: int = 1) -> list[tuple[int, int]]:
    """Each view with its ``k`` most similar views at least ``min_gap`` apart in capture order (cosine
    of ``(N, G)`` descriptors), as pairs ``i < j``, lexicographic; ties go to the lower index."""
    n = global_descriptors.shape[0]
    if k <= 0 or n < 2:
        return []
    sim = (global_descriptors @ global_descriptors.T).double()
    idx = torch.arange(n, device=sim.device)
    allowed = (idx[:, None] - idx[None, :]).abs() >= max(1, min_gap)
    sim = torch.where(allowed, sim - 1e-12 * idx[None, :].double(), torch.full_like(sim, -math.inf))
    vals, top = torch.topk(sim, min(k, n - 1), dim=1)
    out = {
        (min(i, int(j)), max(i, int(j)))
        for i in range(n)
        for j, v in zip(top[i].tolist(), vals[i].tolist(), strict=True)
        if v > -math.inf
    }
    return sorted(out)


def select_pairs(
    config: PairSelectionConfig, n_views: int, descriptors: Sequence[torch.Tensor] | None = None
) -> PairSelection:
    """The pairs ``config`` selects for ``n_views`` views; retrieval reads each view's local
    ``descriptors`` ``(K_v, D)``.

    Raises:
        BadInputError: a retrieval mode without descriptors.
    """
    mode = config.mode
    if mode == "auto":
        if n_views <= config.all_pairs_max_views:
            mode, reason = "all", f"{n_views} views <= all_pairs_max_views={config.all_pairs_max_views}"
        else:
            mode = "sequential+retrieval"
            reason = f"{n_views} views > all_pairs_max_views={config.all_pairs_max_views}"
    else:
        reason = "configured"
    pairs: set[tuple[int, int]] = set()
    if mode == "all":
        pairs.update(all_pairs(n_views))
    if mode in ("sequential", "sequential+retrieval"):
        pairs.update(sequential_pairs(n_views, config.window))
    if mode in ("retrieval", "sequential+retrieval") and config.retrieval_k > 0:
        if descriptors is None:
            raise BadInputError(f"pair selection {mode!r} needs the views' descriptors")
        glob = vlad_descriptors(descriptors, n_clusters=config.retrieval_clusters)
        min_gap = config.window + 1 if mode == "sequential+retrieval" else 1
        pairs.update(retrieval_pairs(glob, config.retrieval_k, min_gap=min_gap))
    out = PairSelection(pairs=sorted(pairs), mode=mode, reason=reason)
    logger.info("pair selection %s (%s): %d of %d pairs", mode, reason, len(out.pairs), n_views * (n_views - 1) // 2)
    return out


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
