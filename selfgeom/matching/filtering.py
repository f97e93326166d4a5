"""Pseudo-Correspondence Filtering (paper Sec. GDO): an EC-based filter, then an MVC-based filter.

Before every TTA iteration the paper removes mismatches with the current predictions: first by
the epipolar residual under the predicted cameras (depth-independent, removes matches that no
pose explains), then by the reprojection residual through the predicted depth (removes the rest).
These are pure torch functions for the TTA loop; nothing is stored.

Residuals, in pixels:

- EC: ``r = sqrt(d_Sampson(x_i, x_j; F_{i<-j}))`` (the paper's EC-loss term), computed by
  :func:`selfgeom.geometry.epipolar.sampson_distance`.
- MVC: ``r = || reproject(x_src, D_src(x_src)) - x_tgt ||_2`` (the paper's MVC-loss term), via
  :func:`selfgeom.geometry.epipolar.reproject_pixels`; a match whose source depth is invalid
  (``<= 0`` or non-finite) or whose point lands behind the target camera gets ``r = inf``.

Robust thresholds (:class:`ThresholdRule`), computed over the last dim ``N`` of each batch row from
the residuals still valid (pass one pair per row for per-pair thresholds, or a flat ``(M,)`` list for
one scene-wide threshold, or a flat list with a ``group`` id per match for per-pair thresholds):

- ``mad``: ``t = median(r) + k * 1.4826 * median(|r - median(r)|)``, the MAD scale of the paper's
  Huber threshold (1.4826 makes MAD a standard deviation for Gaussian data); ``median`` is torch's
  lower median (the smaller middle value for an even count);
- ``percentile``: ``t = quantile(r, q / 100)``;
- ``fixed_px``: ``t = fixed_px``.

Use one scene-wide threshold (a flat list without ``group``) unless an ablation says otherwise.
The defaults (``mad`` with k = 4 for both filters, floors 1 px EC / 2 px MVC) are the ones
``benchmarks/bench_filtering.py`` picks: the k maximising the mean EC+MVC F1 on held-out synthetic
scenes over two camera-noise levels (its results: ``benchmarks/RESULTS.md``). Per-pair MAD thresholds
break on pairs that are mostly outliers (beyond MAD's 50 % breakdown point), and fixed pixel
thresholds lose most correct matches once the cameras are off.

Adaptive thresholds are clamped to ``[min_px, max_px]`` (``min_px`` stops a near-perfect set from
cutting its own noise; ``max_px`` bounds a set dominated by outliers). A match is kept when
``r <= t`` (and ``r`` is finite).

Pixel convention: centre-origin pixels (the centre of the top-left pixel is ``(0, 0)``).

Shapes: ``uv`` are ``(*B, N, 2)``. Camera arguments are per batch row, ``F`` ``(*B, 3, 3)``,
``K`` ``(*B, 3, 3)``, poses ``(*B, 4, 4)``/``(*B, 3, 4)``, or per match, one more dim:
``(*B, N, 3, 3)`` etc. (for a flat scene-wide list of matches from many pairs).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.geometry.checks import check_tensor
from selfgeom.geometry.epipolar import reproject_pixels, sampson_distance
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = [
    "FilterConfig",
    "FilterOutput",
    "FilterResult",
    "ThresholdRule",
    "ec_residuals",
    "filter_matches",
    "mvc_residuals",
    "robust_threshold",
    "sample_depth",
    "threshold_filter",
]

MAD_TO_SIGMA = 1.4826


@dataclasses.dataclass(frozen=True, kw_only=True)
class ThresholdRule(StageConfig):
    """Robust residual threshold in pixels (rules in the module docstring)."""

    rule: Literal["mad", "fixed_px", "percentile"] = "mad"
    """``mad``: median + ``k`` MAD scales; ``fixed_px``: a constant; ``percentile``: that share of the residuals (the
    adaptive rules clamped to ``[min_px, max_px]``)."""
    k: float = 4.0
    """``mad``: multiple of the MAD scale above the median."""
    percentile: float = 90.0
    """``percentile``: share of residuals below the threshold, in percent."""
    fixed_px: float = 4.0
    """``fixed_px``: the threshold."""
    min_px: float = 1.0
    """Floor of the adaptive thresholds."""
    max_px: float | None = None
    """Cap of the adaptive thresholds (``None``: no cap)."""

    def validate(self) -> None:
        if self.k <= 0 or not 0.0 < self.percentile <= 100.0 or self.fixed_px <= 0 or self.min_px < 0:
            raise ConfigError("ThresholdRule: need k > 0, 0 < percentile <= 100, fixed_px > 0, min_px >= 0")
        if self.max_px is not None and self.max_px < self.min_px:
            raise ConfigError(f"ThresholdRule: max_px={self.max_px} < min_px={self.min_px}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class FilterConfig(StageConfig):
    """EC filter then MVC filter (the paper's order); either can be switched off for ablations."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "raw": {"use_ec": False, "use_mvc": False},
        "ec": {"use_mvc": False},
        "mvc": {"use_ec": False},
    }

    use_ec: bool = True
    """Apply the EC (Sampson) filter."""
    use_mvc: bool = True
    """Apply the MVC (reprojection) filter, after EC."""
    # MAD multiple k = 4 for both filters: benchmarks/bench_filtering.py's choice (see the module docstring).
    ec: ThresholdRule = dataclasses.field(default_factory=ThresholdRule)
    """Threshold on ``sqrt(Sampson)``, px."""
    mvc: ThresholdRule = dataclasses.field(default_factory=lambda: ThresholdRule(min_px=2.0))
    """Threshold on the reprojection error, px."""


@dataclasses.dataclass(frozen=True, eq=False)
class FilterResult:
    """One filter: ``keep`` ``(*B, N)`` bool, ``residual_px`` ``(*B, N)`` (``inf`` where undefined),
    ``threshold_px`` ``(*B,)``."""

    keep: torch.Tensor
    residual_px: torch.Tensor
    threshold_px: torch.Tensor


@dataclasses.dataclass(frozen=True, eq=False)
class FilterOutput:
    """EC then MVC: ``keep`` ``(*B, N)`` is the final mask; ``ec`` / ``mvc`` are ``None`` when off."""

    keep: torch.Tensor
    ec: FilterResult | None
    mvc: FilterResult | None


def robust_threshold(
    residual: torch.Tensor, valid: torch.Tensor, rule: ThresholdRule, group: torch.Tensor | None = None
) -> torch.Tensor:
    """Threshold ``(*B,)`` over the last dim of ``residual`` ``(*B, N)``, using entries where
    ``valid`` and finite. A row without such entries gets ``min_px`` (adaptive) or ``fixed_px``.

    With ``group`` ``(N,)`` int64 ids in ``[0, G)`` (flat ``(N,)`` residuals only, e.g. the pair
    index of each match of a scene), the statistics are per group and the result is ``(G,)``.
    """
    if group is not None:
        return robust_threshold(*_pad_groups(residual, valid, group), rule)
    if rule.rule == "fixed_px":
        return torch.full(residual.shape[:-1], rule.fixed_px, dtype=residual.dtype, device=residual.device)
    use = valid & torch.isfinite(residual)
    r = torch.where(use, residual, torch.full_like(residual, float("nan")))
    if rule.rule == "mad":
        med = torch.nanmedian(r, dim=-1).values
        mad = torch.nanmedian((r - med[..., None]).abs(), dim=-1).values
        t = med + rule.k * MAD_TO_SIGMA * mad
    else:
        t = torch.nanquantile(r, rule.percentile / 100.0, dim=-1)
    t = torch.where(torch.isnan(t), torch.full_like(t, rule.min_px), t).clamp_min(rule.min_px)
    if rule.max_px is not None:
        t = t.clamp_max(rule.max_px)
    return t


def _pad_groups(residual: torch.Tensor, valid: torch.Tensor, group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows ``(G, max group size)`` of each group's residuals, padded with invalid entries."""
    if residual.ndim != 1 or group.shape != residual.shape or group.dtype not in (torch.int32, torch.int64):
        raise ShapeError(
            f"group needs flat (N,) residuals and (N,) integer ids, got {tuple(residual.shape)} and "
            f"{tuple(group.shape)} {group.dtype}"
        )
    group = group.long()
    n_groups = int(group.max()) + 1 if group.numel() else 0
    counts = torch.bincount(group, minlength=n_groups)
    order = torch.argsort(group, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    pos = torch.arange(group.numel(), device=group.device) - starts[group[order]]
    width = int(counts.max()) if n_groups else 0
    rows = torch.full((n_groups, width), float("nan"), dtype=residual.dtype, device=residual.device)
    ok = torch.zeros((n_groups, width), dtype=torch.bool, device=residual.device)
    rows[group[order], pos] = residual[order]
    ok[group[order], pos] = valid[order]
    return rows, ok


def _per_match(x: torch.Tensor, uv: torch.Tensor) -> bool:
    """True when a camera argument has one entry per match (one more dim than ``uv``)."""
    return x.ndim == uv.ndim + 1


def ec_residuals(uv_i: torch.Tensor, uv_j: torch.Tensor, F_ij: torch.Tensor) -> torch.Tensor:
    """``sqrt(Sampson)`` in px, ``(*B, N)``; ``F_ij`` = ``F_{i<-j}`` (``x_i^T F x_j = 0``),
    ``(*B, 3, 3)`` or per match ``(*B, N, 3, 3)``."""
    check_tensor("uv_i", uv_i, (None, 2))
    check_tensor("F_ij", F_ij, (3, 3))
    if _per_match(F_ij, uv_i):
        d = sampson_distance(F_ij, uv_i[..., None, :], uv_j[..., None, :])[..., 0]
    else:
        d = sampson_distance(F_ij, uv_i, uv_j)
    return d.clamp_min(0.0).sqrt()


def mvc_residuals(
    uv_src: torch.Tensor,
    uv_tgt: torch.Tensor,
    depth_src_at_uv: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
) -> torch.Tensor:
    """Reprojection error in px, ``(*B, N)``; ``inf`` for invalid source depth or a point behind
    the target camera. Cameras per row ``(*B, ...)`` or per match ``(*B, N, ...)``."""
    check_tensor("uv_src", uv_src, (None, 2))
    check_tensor("uv_tgt", uv_tgt, (None, 2))
    check_tensor("depth_src_at_uv", depth_src_at_uv, (None,))
    if uv_src.shape != uv_tgt.shape or uv_src.shape[:-1] != depth_src_at_uv.shape:
        raise ShapeError(
            f"uv_src {tuple(uv_src.shape)}, uv_tgt {tuple(uv_tgt.shape)} and depth_src_at_uv "
            f"{tuple(depth_src_at_uv.shape)} must be (*B, N, 2), (*B, N, 2), (*B, N)"
        )
    ok = torch.isfinite(depth_src_at_uv) & (depth_src_at_uv > 0)
    depth = torch.where(ok, depth_src_at_uv, torch.ones_like(depth_src_at_uv))
    if _per_match(K_src, uv_src):
        uv_hat, z = reproject_pixels(
            uv_src[..., None, :], depth[..., None], K_src, cam_from_world_src, K_tgt, cam_from_world_tgt
        )
        uv_hat, z = uv_hat[..., 0, :], z[..., 0]
    else:
        uv_hat, z = reproject_pixels(uv_src, depth, K_src, cam_from_world_src, K_tgt, cam_from_world_tgt)
    err = (uv_hat - uv_tgt).norm(dim=-1)
    return torch.where(ok & (z > 1e-8), err, torch.full_like(err, float("inf")))


def threshold_filter(
    residual: torch.Tensor, rule: ThresholdRule, valid: torch.Tensor | None = None, group: torch.Tensor | None = None
) -> FilterResult:
    """Keep the matches with ``residual <= t`` (``t`` by ``rule``, see the module docstring), e.g. the
    EC filter on :func:`ec_residuals`, the MVC filter on :func:`mvc_residuals`.

    Args:
        residual: ``(*B, N)`` residuals in px.
        rule: threshold rule.
        valid: ``(*B, N)`` entries taking part (padding or earlier removals are ``False``).
        group: ``(N,)`` ids for per-group thresholds of a flat list (see :func:`robust_threshold`).
    """
    valid = torch.ones_like(residual, dtype=torch.bool) if valid is None else valid
    t = robust_threshold(residual, valid, rule, group)
    per_entry = t[..., None] if group is None else t[group.long()]
    keep = valid & torch.isfinite(residual) & (residual <= per_entry)
    return FilterResult(keep=keep, residual_px=residual, threshold_px=t)


def filter_matches(
    uv_i: torch.Tensor,
    uv_j: torch.Tensor,
    *,
    F_ij: torch.Tensor,
    depth_j_at_uv: torch.Tensor,
    K_i: torch.Tensor,
    cam_from_world_i: torch.Tensor,
    K_j: torch.Tensor,
    cam_from_world_j: torch.Tensor,
    config: FilterConfig,
    valid: torch.Tensor | None = None,
    group: torch.Tensor | None = None,
) -> FilterOutput:
    """EC filter, then MVC filter on the EC survivors (thresholds of the MVC rule are computed on
    them), as the paper. View ``i`` is the target, ``j`` the source (the paper's MVC reprojects
    ``x_j`` with ``D_j`` into ``i``).

    Args:
        uv_i, uv_j: ``(*B, N, 2)``.
        F_ij: ``F_{i<-j}``, per row or per match.
        depth_j_at_uv: ``(*B, N)`` current depth of view ``j`` at ``uv_j``.
        K_i, cam_from_world_i, K_j, cam_from_world_j: current cameras, per row or per match.
        config: which filters and their thresholds.
        valid: ``(*B, N)`` entries taking part.
        group: ``(N,)`` pair id of each match of a flat list, for per-pair thresholds.

    Returns:
        :class:`FilterOutput`; ``keep`` is ``valid`` when both filters are off.
    """
    keep = torch.ones(uv_i.shape[:-1], dtype=torch.bool, device=uv_i.device) if valid is None else valid.clone()
    ec = mvc = None
    if config.use_ec:
        ec = threshold_filter(ec_residuals(uv_i, uv_j, F_ij), config.ec, keep, group)
        keep = ec.keep
    if config.use_mvc:
        r = mvc_residuals(uv_j, uv_i, depth_j_at_uv, K_j, cam_from_world_j, K_i, cam_from_world_i)
        mvc = threshold_filter(r, config.mvc, keep, group)
        keep = mvc.keep
    return FilterOutput(keep=keep, ec=ec, mvc=mvc)


def sample_depth(
    depth: torch.Tensor, uv_px: torch.Tensor, mode: Literal["bilinear", "nearest"] = "bilinear"
) -> torch.Tensor:
    """Depth map ``(*B, H, W)`` read at centre-origin pixels ``uv_px`` ``(*B, N, 2)`` -> ``(*B, N)``.

    The map and the pixels must share the resolution (scale ``K`` and pixels first otherwise).
    Pixels outside the image, ``[-0.5, W-0.5] x [-0.5, H-0.5]``, give ``nan``; within half a pixel
    of the border the edge value is used. Bilinear reads next to an invalid (``<= 0``) depth are
    not masked, so use ``nearest`` at depth edges.
    """
    check_tensor("depth", depth, (None, None))
    check_tensor("uv_px", uv_px, (None, 2))
    H, W = depth.shape[-2:]
    batch = torch.broadcast_shapes(depth.shape[:-2], uv_px.shape[:-2])
    if uv_px.shape[-2] == 0 or batch.numel() == 0:
        return depth.new_zeros((*batch, uv_px.shape[-2]))
    d = depth.expand(*batch, H, W).reshape(-1, 1, H, W)
    uv = uv_px.expand(*batch, *uv_px.shape[-2:]).reshape(-1, 1, uv_px.shape[-2], 2)
    grid = torch.stack([2.0 * uv[..., 0] / max(W - 1, 1) - 1.0, 2.0 * uv[..., 1] / max(H - 1, 1) - 1.0], dim=-1)
    out = F.grid_sample(d, grid.to(d.dtype), mode=mode, padding_mode="border", align_corners=True)[:, 0, 0]
    u, v = uv[:, 0, :, 0], uv[:, 0, :, 1]
    inside = (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
    out = torch.where(inside, out, torch.full_like(out, float("nan")))
    return out.reshape(*batch, uv_px.shape[-2])
