"""Umeyama Sim(3), the DA3 RANSAC variant and pose alignment (selfgeom.geometry.sim3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from selfgeom.errors import GeometryError, ShapeError
from selfgeom.geometry.camera import camera_centers
from selfgeom.geometry.sim3 import (
    align_poses_umeyama,
    apply_sim3_to_cam_from_world,
    apply_sim3_to_points,
    ransac_umeyama_da3,
    umeyama_sim3,
)


def _random_sim3(rng: np.random.Generator, dtype: torch.dtype = torch.float64):
    s = torch.tensor(float(np.exp(rng.uniform(-2, 2))), dtype=dtype)
    R = torch.tensor(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), dtype=dtype)
    t = torch.tensor(rng.normal(size=3) * 5, dtype=dtype)
    return s, R, t


def _random_w2c(rng: np.random.Generator, n: int) -> torch.Tensor:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 2
    return torch.from_numpy(T)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 40))
def test_umeyama_recovers_random_sim3_exactly(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    src = torch.tensor(rng.normal(size=(n, 3)), dtype=torch.float64)
    s, R, t = _random_sim3(rng)
    dst = apply_sim3_to_points(src, s, R, t)
    s_hat, R_hat, t_hat = umeyama_sim3(src, dst)
    torch.testing.assert_close(s_hat, s, rtol=1e-9, atol=0)
    torch.testing.assert_close(R_hat, R, rtol=0, atol=1e-9)
    torch.testing.assert_close(t_hat, t, rtol=0, atol=1e-8 * (1 + float(t.abs().max())))


def test_umeyama_float32_batched_and_rigid() -> None:
    rng = np.random.default_rng(3)
    fits = [_random_sim3(rng, torch.float32) for _ in range(6)]
    s = torch.stack([f[0] for f in fits]).reshape(2, 3)
    R = torch.stack([f[1] for f in fits]).reshape(2, 3, 3, 3)
    t = torch.stack([f[2] for f in fits]).reshape(2, 3, 3)
    src = torch.tensor(rng.normal(size=(2, 3, 12, 3)), dtype=torch.float32)
    dst = apply_sim3_to_points(src, s, R, t)
    s_hat, R_hat, t_hat = umeyama_sim3(src, dst)
    assert s_hat.shape == (2, 3) and R_hat.shape == (2, 3, 3, 3) and t_hat.shape == (2, 3, 3)
    assert s_hat.dtype == R_hat.dtype == t_hat.dtype == torch.float32
    torch.testing.assert_close(s_hat, s, rtol=1e-4, atol=0)
    torch.testing.assert_close(R_hat, R, rtol=0, atol=1e-4)
    # Rigid fit of a scaled copy: s fixed to 1, rotation still exact.
    s1, R1, _ = umeyama_sim3(
        src[0, 0].double(),
        apply_sim3_to_points(
            src[0, 0].double(), torch.tensor(2.0, dtype=torch.float64), R[0, 0].double(), t[0, 0].double()
        ),
        with_scale=False,
    )
    assert float(s1) == 1.0
    torch.testing.assert_close(R1, R[0, 0].double(), rtol=0, atol=1e-5)


def test_umeyama_reflection_is_fixed_to_a_rotation() -> None:
    """A mirrored target has a best orthogonal fit with det -1; Umeyama's S keeps det +1."""
    rng = np.random.default_rng(5)
    src = torch.tensor(rng.normal(size=(20, 3)))
    dst = src * torch.tensor([1.0, 1.0, -1.0])
    _, R, _ = umeyama_sim3(src, dst)
    assert float(torch.linalg.det(R)) == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "points",
    [
        np.ones((5, 3)) * 2.0,  # coincident
        np.stack([np.arange(6.0), np.zeros(6), np.zeros(6)], axis=1),  # collinear on an axis
        np.stack([np.zeros(4), np.arange(4.0), 2 * np.arange(4.0)], axis=1) * 0.5,  # collinear, exact in binary
        np.array([[0.0, 0.0, 0.0]]),  # a single point
    ],
)
def test_umeyama_degenerate_raises(points: np.ndarray) -> None:
    src = torch.tensor(points)
    with pytest.raises(GeometryError, match="Degenerate"):
        umeyama_sim3(src, src + 1.0)


def test_umeyama_bad_inputs() -> None:
    a = torch.zeros(5, 3, dtype=torch.float64)
    with pytest.raises(ShapeError):
        umeyama_sim3(a, torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ShapeError):
        umeyama_sim3(a, a.float())
    with pytest.raises(ShapeError):
        umeyama_sim3(torch.zeros(5, 2), torch.zeros(5, 2))
    bad = torch.tensor(np.random.default_rng(0).normal(size=(5, 3)))
    bad[2, 1] = float("nan")
    with pytest.raises(GeometryError, match="non-finite"):
        umeyama_sim3(bad, bad)


def test_ransac_rejects_outliers_and_refits_on_inliers() -> None:
    rng = np.random.default_rng(11)
    n = 30
    src = torch.tensor(rng.normal(size=(n, 3)) * 3)
    s, R, t = _random_sim3(rng)
    dst = apply_sim3_to_points(src, s, R, t)
    outliers = torch.zeros(n, dtype=torch.bool)
    # DA3's half-size subsets tolerate few outliers: with 2 of 30, a subset is clean with p = 0.24.
    outliers[torch.tensor(rng.choice(n, 2, replace=False))] = True
    dst[outliers] += torch.tensor(rng.normal(size=(2, 3)) * 20 * float(s))
    s_hat, R_hat, _, inliers = ransac_umeyama_da3(src, dst, random_state=42)
    assert torch.equal(inliers, ~outliers)
    torch.testing.assert_close(s_hat, s, rtol=1e-9, atol=0)
    torch.testing.assert_close(R_hat, R, rtol=0, atol=1e-9)
    # The plain fit is pulled away by the outliers.
    s_plain, _, _ = umeyama_sim3(src, dst)
    assert abs(float(s_plain) / float(s) - 1) > 1e-3


def test_ransac_is_deterministic_and_needs_three_points() -> None:
    rng = np.random.default_rng(2)
    src = torch.tensor(rng.normal(size=(9, 3)))
    dst = src + 0.05 * torch.tensor(rng.normal(size=(9, 3)))
    a = ransac_umeyama_da3(src, dst, random_state=42)
    b = ransac_umeyama_da3(src, dst, random_state=42)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    with pytest.raises(GeometryError, match="at least 3"):
        ransac_umeyama_da3(src[:2], dst[:2])
    with pytest.raises(ShapeError):
        ransac_umeyama_da3(src[None], dst[None])


@pytest.mark.parametrize("ransac", [True, False])
@pytest.mark.parametrize("rows", [4, 3])
def test_align_poses_gt_in_arbitrary_sim3_frame(ransac: bool, rows: int) -> None:
    """The prediction is GT expressed in another similarity frame: alignment undoes it exactly."""
    rng = np.random.default_rng(7)
    gt = _random_w2c(rng, 12)
    a, Q, b = _random_sim3(rng)
    pred = apply_sim3_to_cam_from_world(gt, a, Q, b)[:, :rows]
    aligned, s, R, _ = align_poses_umeyama(gt[:, :rows], pred, ransac=ransac)
    assert aligned.shape == (12, 4, 4)
    torch.testing.assert_close(s, 1 / a, rtol=1e-10, atol=0)
    torch.testing.assert_close(R, Q.T, rtol=0, atol=1e-10)
    torch.testing.assert_close(aligned, gt, rtol=0, atol=1e-9)
    torch.testing.assert_close(camera_centers(aligned), camera_centers(gt), rtol=0, atol=1e-9)


def test_align_poses_batched_float32_matches_per_scene() -> None:
    rng = np.random.default_rng(8)
    gt = torch.stack([_random_w2c(rng, 10) for _ in range(3)]).float()
    pred = gt.clone()
    pred[..., :3, 3] += 0.1 * torch.tensor(rng.normal(size=(3, 10, 3)), dtype=torch.float32)
    aligned, s, R, _ = align_poses_umeyama(gt, pred)
    assert aligned.dtype == s.dtype == torch.float32 and s.shape == (3,) and R.shape == (3, 3, 3)
    for k in range(3):
        a_k, s_k, R_k, _ = align_poses_umeyama(gt[k], pred[k])
        assert torch.equal(s[k], s_k) and torch.equal(R[k], R_k) and torch.equal(aligned[k], a_k)


def test_align_poses_collinear_centres_raise_and_shapes_checked() -> None:
    T = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    T[:, 0, 3] = -torch.arange(6.0, dtype=torch.float64)  # centres on the x axis
    with pytest.raises(GeometryError):
        align_poses_umeyama(T, T)
    with pytest.raises(ShapeError):
        align_poses_umeyama(T, T[:5])


def test_apply_sim3_to_cam_from_world_moves_centres_and_rotations() -> None:
    rng = np.random.default_rng(9)
    T = _random_w2c(rng, 5)
    s, R, t = _random_sim3(rng)
    out = apply_sim3_to_cam_from_world(T, s, R, t)
    torch.testing.assert_close(camera_centers(out), apply_sim3_to_points(camera_centers(T), s, R, t), rtol=0, atol=1e-9)
    torch.testing.assert_close(out[:, :3, :3], T[:, :3, :3] @ R.T, rtol=0, atol=1e-12)
    torch.testing.assert_close(out[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(5, 4))
