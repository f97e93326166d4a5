"""Model-free geometric verification: a robust fundamental matrix of the matches alone."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import ShapeError
from selfgeom.matching.verification import MIN_VERIFY_MATCHES, verify_fundamental


def _two_view(seed: int, n: int = 200, outlier_share: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matches of a random two-view scene, ``outlier_share`` of them moved 8-40 px off their true spot."""
    rng = np.random.default_rng(seed)
    points = rng.uniform([-1, -1, 3], [1, 1, 6], (n, 3))
    K = np.array([[220.0, 0, 128], [0, 220.0, 96], [0, 0, 1]])
    axis = rng.normal(size=3)
    angle = rng.uniform(0.05, 0.3)
    axis = axis / np.linalg.norm(axis) * angle
    A = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(angle) / angle * A + (1 - np.cos(angle)) / angle**2 * A @ A
    t = rng.normal(size=3) * np.array([1.0, 0.3, 0.2])
    t *= rng.uniform(0.4, 0.8) / np.linalg.norm(t)  # enough baseline for a well-conditioned F

    def project(X: np.ndarray) -> np.ndarray:
        p = X @ K.T
        return p[:, :2] / p[:, 2:]

    uv_i, uv_j = project(points), project(points @ R.T + t)
    uv_i += rng.normal(scale=0.2, size=uv_i.shape)
    wrong = rng.random(n) < outlier_share
    offset = rng.normal(size=(n, 2))
    offset *= rng.uniform(8, 40, (n, 1)) / np.linalg.norm(offset, axis=1, keepdims=True)
    uv_j[wrong] += offset[wrong]
    return uv_i, uv_j, wrong


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_inliers_kept_and_gross_outliers_removed(seed: int) -> None:
    uv_i, uv_j, wrong = _two_view(seed)
    ok = verify_fundamental(uv_i, uv_j, threshold_px=1.0)
    assert ok[~wrong].mean() >= 0.9
    # a wrong match survives only where its offset runs along its epipolar line
    assert (~ok[wrong]).mean() >= 0.6


def test_deterministic_and_small_sets() -> None:
    uv_i, uv_j, _ = _two_view(3)
    a = verify_fundamental(uv_i, uv_j, threshold_px=1.0, seed=5)
    assert np.array_equal(a, verify_fundamental(uv_i, uv_j, threshold_px=1.0, seed=5))
    few = verify_fundamental(uv_i[: MIN_VERIFY_MATCHES - 1], uv_j[: MIN_VERIFY_MATCHES - 1], threshold_px=1.0)
    assert few.shape == (MIN_VERIFY_MATCHES - 1,) and not few.any()
    with pytest.raises(ShapeError):
        verify_fundamental(uv_i, uv_j[:10], threshold_px=1.0)
