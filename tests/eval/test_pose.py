"""Pose AUC (selfgeom.eval.pose): known answers and known degradations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from selfgeom.errors import BadInputError, ShapeError
from selfgeom.eval.pose import auc_key, evaluate_poses, mean_over_scenes, pose_auc_da3, relative_pose_errors_da3
from selfgeom.geometry.sim3 import apply_sim3_to_cam_from_world


def _trajectory(n: int, seed: int = 0) -> np.ndarray:
    """w2c with camera 0 at the world origin, axis-aligned (E_0 = I)."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[1:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n - 1, 3)) * 0.4).as_matrix()
    T[1:, :3, 3] = rng.normal(size=(n - 1, 3))
    return T


def test_auc_formula_known_answer() -> None:
    # bins [0,1) [1,2) [2,3]: 0.5 | 1.0 | 2.999, 3.0 ; 3.0001 and NaN miss; M = 6
    e = np.array([0.5, 1.0, 2.999, 3.0, 3.0001, np.nan], dtype=np.float32)
    assert pose_auc_da3(e, 3) == pytest.approx((1 / 6 + 2 / 6 + 4 / 6) / 3, abs=1e-15)
    assert pose_auc_da3(e, 1) == pytest.approx(2 / 6, abs=1e-15)  # AUC@1 = P(e <= 1)
    assert pose_auc_da3(np.zeros(4), 30) == 1.0
    assert pose_auc_da3(np.full(4, 31.0), 30) == 0.0
    with pytest.raises(ValueError):
        pose_auc_da3(e, 0)
    with pytest.raises(ShapeError):
        pose_auc_da3(np.zeros((0,)), 3)


def test_gt_in_arbitrary_sim3_frame_gives_auc_one() -> None:
    gt = torch.from_numpy(_trajectory(12, seed=1))
    R = torch.from_numpy(Rotation.random(random_state=4).as_matrix())
    pred = apply_sim3_to_cam_from_world(
        gt, torch.tensor(3.7, dtype=torch.float64), R, torch.tensor([5.0, -2.0, 1.0], dtype=torch.float64)
    )
    result = evaluate_poses(pred, gt)
    assert result.auc == {"auc01": 1.0, "auc03": 1.0, "auc05": 1.0, "auc15": 1.0, "auc30": 1.0}
    assert result.errors.max_deg.shape == (66,) and float(result.errors.max_deg.max()) < 0.1


def test_rotating_one_camera_by_2_5_degrees_moves_exactly_its_pairs() -> None:
    """Camera k rotated by 2.5 deg in place of its w2c rotation (t kept): every pair with k has a
    rotation error of 2.5 deg and a translation error <= 2.5 deg, all other pairs ~0, so with
    N = 10 the share of clean pairs is f = 36/45 and AUC@T = (f * 2 + (T - 2)) / T for T >= 3.
    "~0" allows 0.1 deg: near zero, float32 arccos(1 - 2x) moves in quanta of 0.02-0.06 deg."""
    n, k = 10, 3
    gt = _trajectory(n, seed=2)
    pred = gt.copy()
    delta = Rotation.from_rotvec(
        np.deg2rad(2.5) * np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52])
    ).as_matrix()
    pred[k, :3, :3] = delta @ pred[k, :3, :3]
    result = evaluate_poses(pred, gt)
    err = result.errors
    involved = (err.pair_i == k) | (err.pair_j == k)
    assert involved.sum() == n - 1
    np.testing.assert_allclose(err.rotation_deg[involved], 2.5, atol=2e-3)
    assert np.all(err.translation_deg[involved] <= 2.5 + 2e-3)
    # pairs (i, k) with i < k keep t_M = R_i^T (t_k - t_i): zero translation error
    assert np.all(err.translation_deg[err.pair_j == k] < 0.1)
    assert np.all(err.max_deg[~involved] < 0.1)
    f = 36 / 45
    assert result.auc["auc01"] == pytest.approx(f, abs=1e-12)
    for T in (3, 5, 15, 30):
        assert result.auc[auc_key(T)] == pytest.approx((2 * f + (T - 2)) / T, abs=1e-12)


def test_translation_direction_is_sign_agnostic() -> None:
    """Reflecting every centre through camera 0 flips all relative translations: no error."""
    gt = _trajectory(8, seed=3)
    pred = gt.copy()
    pred[:, :3, 3] *= -1.0  # E_0 = I, so C_i -> -C_i
    result = evaluate_poses(pred, gt)
    assert float(result.errors.translation_deg.max()) < 0.1
    assert result.auc["auc03"] == 1.0


def test_shapes_and_small_inputs() -> None:
    gt = _trajectory(4)
    with pytest.raises(ShapeError):
        relative_pose_errors_da3(gt[:3], gt)
    with pytest.raises(ShapeError):
        relative_pose_errors_da3(gt[:, :2], gt[:, :2])
    with pytest.raises(BadInputError):
        relative_pose_errors_da3(gt[:1], gt[:1])
    errs = relative_pose_errors_da3(gt[:2], gt[:2])
    assert errs.max_deg.dtype == np.float32 and errs.max_deg.shape == (1,)


def test_mean_over_scenes_unweighted() -> None:
    scenes = [{"auc03": 0.2, "auc30": 0.9}, {"auc03": 0.4, "auc30": 0.5, "extra": 1.0}]
    assert mean_over_scenes(scenes) == pytest.approx({"auc03": 0.3, "auc30": 0.7})
    assert mean_over_scenes([]) == {}
