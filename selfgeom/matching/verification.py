"""Model-free geometric verification of a pair's matches (beyond the paper): a robust fundamental
matrix fitted to the matches alone, as COLMAP and hloc verify every pair before using it.

The paper filters pseudo-correspondences only under the model's own predictions (EC, then MVC;
:mod:`selfgeom.matching.filtering`). Those thresholds come from the baseline's residuals, so a weak
baseline (large, spread residuals) cannot tell a wrong match from a right one. A fundamental matrix
estimated from the matches does not depend on the model: matches off its epipolar lines are wrong
whatever the baseline predicts.

Estimator: OpenCV's USAC MAGSAC++ (``cv2.USAC_MAGSAC``, its default parameters: a fixed random
state), which falls back to seeded ``cv2.FM_RANSAC`` where USAC's estimator fails on degenerate
input (OpenCV 5 raises instead of returning no model): the same matches give the same mask. A
match is verified when its Sampson distance to the fitted F is within the threshold (MAGSAC++'s
own labels are stricter). Pixels are centre-origin, original-image px.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import torch

from selfgeom.errors import ShapeError
from selfgeom.geometry.epipolar import sampson_distance

logger = logging.getLogger(__name__)

__all__ = ["MIN_VERIFY_MATCHES", "verify_fundamental"]

MIN_VERIFY_MATCHES = 15
"""Fewer matches than this are not verified (every match rejected): seven points fit any F, and a
robust fit needs a margin of inliers over that."""


def verify_fundamental(
    uv_i: np.ndarray,
    uv_j: np.ndarray,
    *,
    threshold_px: float,
    confidence: float = 0.9999,
    max_iters: int = 10_000,
    seed: int = 0,
) -> np.ndarray:
    """``(M,)`` bool: the matches ``uv_i[m] <-> uv_j[m]`` (``(M, 2)`` px) consistent with one robust
    fundamental matrix within ``threshold_px``; all False for fewer than :data:`MIN_VERIFY_MATCHES`.
    ``seed`` seeds the RANSAC fallback (MAGSAC++ runs from OpenCV's fixed random state)."""
    a = np.ascontiguousarray(uv_i, dtype=np.float64)
    b = np.ascontiguousarray(uv_j, dtype=np.float64)
    if a.ndim != 2 or a.shape[-1] != 2 or a.shape != b.shape:
        raise ShapeError(f"verify_fundamental: uv_i {a.shape} and uv_j {b.shape} must both be (M, 2)")
    m = a.shape[0]
    if m < MIN_VERIFY_MATCHES:
        return np.zeros(m, bool)
    try:
        F, _ = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, float(threshold_px), float(confidence), int(max_iters))
    except cv2.error as exc:
        logger.debug("USAC MAGSAC failed on %d matches (%s); using RANSAC", m, str(exc).strip().splitlines()[-1])
        cv2.setRNGSeed(int(seed))
        F, _ = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, float(threshold_px), float(confidence), int(max_iters))
    if F is None or F.shape[0] < 3:
        return np.zeros(m, bool)
    # MAGSAC++ labels its inliers by its own sigma weighting, stricter than ``threshold_px``; the
    # threshold's meaning is kept by labelling with the Sampson distance to the fitted F instead.
    # OpenCV's F maps uv_i to lines in j (uv_j^T F uv_i = 0): F_{i<-j} is its transpose.
    F_ij = torch.from_numpy(np.ascontiguousarray(F[:3].T))
    d = sampson_distance(F_ij, torch.from_numpy(a), torch.from_numpy(b)).sqrt().numpy()
    return d <= threshold_px
