"""Depth metrics: AbsRel and δ < 1.25 on valid GT pixels (not part of the DA3 benchmark code).

The prediction is the model's depth resized to the GT resolution exactly as for fusion
(:func:`selfgeom.eval.recon.resize_depth`), non-finite values set to 0, and multiplied by one
scale per scene: the Sim(3) scale of the pose alignment (the same ``s`` that scales the fused
depth), so depth is judged in the frame the reconstruction metrics use. Pixels count when the GT
mask is true and GT depth is finite and > 0; all valid pixels of all views are pooled with equal
weight. A zero prediction there counts as a miss (relative error 1, δ fails).

``abs_rel = mean(|s d - d*| / d*)``, ``delta_1_25 = mean(max(s d / d*, d* / (s d)) < 1.25)``.

:func:`median_scaled_depth_metrics` is the common per-view variant, labelled as such: each view
gets its own ``s_i = median(d*) / median(d)`` over its valid pixels; it ignores scale drift
between views and is not comparable with the Sim(3)-scaled numbers.
"""

from __future__ import annotations

import logging

import numpy as np

from selfgeom.errors import BadInputError, ShapeError

logger = logging.getLogger(__name__)

__all__ = ["depth_metrics", "median_scaled_depth_metrics", "valid_depth_mask"]


def valid_depth_mask(gt_depth: np.ndarray, gt_valid: np.ndarray | None) -> np.ndarray:
    """``gt_valid & isfinite(gt) & gt > 0``, ``(N, H, W)`` bool."""
    gt = np.asarray(gt_depth)
    valid = np.isfinite(gt) & (np.nan_to_num(gt, nan=0.0, posinf=0.0, neginf=0.0) > 0)
    if gt_valid is not None:
        mask = np.asarray(gt_valid, dtype=bool)
        if mask.shape != gt.shape:
            raise ShapeError(f"gt_valid {mask.shape} must match gt_depth {gt.shape}")
        valid &= mask
    return valid


def _check(pred_depth: np.ndarray, gt_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ShapeError(f"pred_depth and gt_depth must both be (N, H, W), got {pred.shape} and {gt.shape}")
    return np.where(np.isfinite(pred), pred, 0.0), gt


def _abs_rel_delta(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    abs_rel = float(np.mean(np.abs(pred - gt) / gt))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(pred / gt, gt / pred)
    delta = float(np.mean(np.nan_to_num(ratio, nan=np.inf) < 1.25))
    return abs_rel, delta


def depth_metrics(
    pred_depth: np.ndarray, gt_depth: np.ndarray, gt_valid: np.ndarray | None, scale: float
) -> dict[str, float]:
    """``abs_rel``, ``delta_1_25`` and ``num_valid_px`` for ``scale * pred_depth``.

    Args:
        pred_depth: ``(N, H, W)`` at the GT resolution, unscaled.
        gt_depth: ``(N, H, W)`` metres.
        gt_valid: ``(N, H, W)`` bool or None.
        scale: the Sim(3) alignment scale.

    Raises:
        BadInputError: no valid GT pixel.
    """
    pred, gt = _check(pred_depth, gt_depth)
    valid = valid_depth_mask(gt, gt_valid)
    if not valid.any():
        raise BadInputError("depth metrics need at least one valid GT depth pixel, found none")
    abs_rel, delta = _abs_rel_delta(scale * pred[valid], gt[valid])
    return {"abs_rel": abs_rel, "delta_1_25": delta, "num_valid_px": float(valid.sum())}


def median_scaled_depth_metrics(
    pred_depth: np.ndarray, gt_depth: np.ndarray, gt_valid: np.ndarray | None
) -> dict[str, float]:
    """``abs_rel_median_scaled``, ``delta_1_25_median_scaled``: per-view median scaling.

    A view without valid pixels is skipped; one whose median prediction is 0 gets scale 0
    (every pixel a miss).
    """
    pred, gt = _check(pred_depth, gt_depth)
    valid = valid_depth_mask(gt, gt_valid)
    if not valid.any():
        raise BadInputError("depth metrics need at least one valid GT depth pixel, found none")
    scaled, target = [], []
    for p, g, m in zip(pred, gt, valid):
        if not m.any():
            continue
        med = float(np.median(p[m]))
        s = float(np.median(g[m])) / med if med > 0 else 0.0
        scaled.append(s * p[m])
        target.append(g[m])
    abs_rel, delta = _abs_rel_delta(np.concatenate(scaled), np.concatenate(target))
    return {"abs_rel_median_scaled": abs_rel, "delta_1_25_median_scaled": delta}
