"""Depth metrics (selfgeom.eval.depth)."""

from __future__ import annotations

import numpy as np
import pytest

from selfgeom.errors import BadInputError, ShapeError
from selfgeom.eval.depth import depth_metrics, median_scaled_depth_metrics, valid_depth_mask


def test_known_values_and_masking() -> None:
    gt = np.array([[[1.0, 2.0, 4.0, 0.0, np.nan, 3.0]]])
    pred = np.array([[[0.5, 1.0, 2.6, 9.0, 9.0, np.nan]]])  # x2 scale: 1, 2, 5.2 | ignored | ignored | 0
    valid = np.array([[[True, True, True, True, True, True]]])
    m = depth_metrics(pred, gt, valid, 2.0)
    assert m["num_valid_px"] == 4.0  # GT 0 and NaN are not valid
    assert m["abs_rel"] == pytest.approx((0 + 0 + 0.3 + 1.0) / 4)
    assert m["delta_1_25"] == pytest.approx(2 / 4)  # 5.2/4 = 1.3 fails, a zero prediction fails
    masked = depth_metrics(pred, gt, np.array([[[True, True, False, True, True, False]]]), 2.0)
    assert masked["abs_rel"] == 0.0 and masked["delta_1_25"] == 1.0 and masked["num_valid_px"] == 2.0


def test_median_scaled_is_per_view_and_labelled() -> None:
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 5, size=(3, 4, 5))
    pred = gt * np.array([0.5, 2.0, 7.0])[:, None, None]  # a different wrong scale per view
    m = median_scaled_depth_metrics(pred, gt, None)
    assert set(m) == {"abs_rel_median_scaled", "delta_1_25_median_scaled"}
    assert m["abs_rel_median_scaled"] < 1e-12 and m["delta_1_25_median_scaled"] == 1.0
    assert depth_metrics(pred, gt, None, 1.0)["abs_rel"] > 0.5


def test_errors() -> None:
    gt = np.ones((1, 2, 2))
    with pytest.raises(ShapeError):
        depth_metrics(np.ones((1, 2, 3)), gt, None, 1.0)
    with pytest.raises(ShapeError):
        valid_depth_mask(gt, np.ones((1, 2, 3), dtype=bool))
    with pytest.raises(BadInputError):
        depth_metrics(gt, np.zeros_like(gt), None, 1.0)
    with pytest.raises(BadInputError):
        median_scaled_depth_metrics(gt, gt, np.zeros_like(gt, dtype=bool))
