"""evaluate_scene on an analytic closed-box room: perfect predictions and known degradations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from selfgeom.errors import BadInputError, ShapeError
from selfgeom.eval.presets import get_preset
from selfgeom.eval.recon import sample_mesh_points
from selfgeom.eval.scene import GroundTruthScene, PredictedScene, evaluate_scene
from selfgeom.geometry.sim3 import apply_sim3_to_cam_from_world

from .deps import require_open3d
from .plane_scenes import box_cameras, closed_box, intrinsics, rectangles_fully_visible, rectangles_mesh, render_depth

HW = (48, 64)
# The synthetic preset with a 4 cm voxel and a 10 cm F-score threshold, so that 20k sampled
# points (1.5-2.5 cm apart on this 13 m^2 box) are dense against the threshold, as 1M points are
# on a real room at 5 cm; fusion then costs well under a second.
PRESET = get_preset(
    "synthetic",
    tsdf_voxel_length_m=0.04,
    tsdf_sdf_trunc_m=0.16,
    fscore_threshold_m=0.1,
    eval_voxel_m=0.04,
    num_sample_points=20_000,
)


@dataclasses.dataclass(frozen=True)
class Box:
    K: np.ndarray
    poses: np.ndarray
    depth: np.ndarray
    gt: GroundTruthScene


@pytest.fixture(scope="module")
def box() -> Box:
    require_open3d()
    K = intrinsics(*HW, 30.0)
    rects = closed_box()
    poses = box_cameras()
    assert rectangles_fully_visible(rects, K, poses, HW)
    depth = np.stack([render_depth(rects, K, T, HW) for T in poses])
    assert np.all(depth > 0)
    Ks = np.repeat(K[None], len(poses), 0)
    gt = GroundTruthScene(poses, Ks, HW, depth=depth, valid=depth > 0, mesh=rectangles_mesh(rects))
    return Box(Ks, poses, depth, gt)


def _in_other_frame(poses: np.ndarray, a: float, seed: int = 4) -> np.ndarray:
    """The same cameras in a world scaled by ``a``, rotated and shifted."""
    R = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    t = torch.tensor([1.5, -4.0, 0.7], dtype=torch.float64)
    return apply_sim3_to_cam_from_world(torch.from_numpy(poses), torch.tensor(a, dtype=torch.float64), R, t).numpy()


@pytest.fixture(scope="module")
def perfect(box: Box):
    a = 2.7
    pred = PredictedScene(_in_other_frame(box.poses, a), box.K, box.depth * a)
    return a, evaluate_scene(pred, box.gt, PRESET, keep_points=True)


def test_gt_as_prediction_in_a_sim3_frame_is_perfect(perfect) -> None:
    a, res = perfect
    m = res.metrics
    assert m["pose"] == {"auc01": 1.0, "auc03": 1.0, "auc05": 1.0, "auc15": 1.0, "auc30": 1.0}
    assert m["sim3"]["scale"] == pytest.approx(1 / a, rel=1e-12)
    assert m["sim3"]["centre_rmse_m"] < 1e-12
    for mode in ("recon_unposed", "recon_posed"):
        assert m[mode]["precision"] == 1.0 and m[mode]["recall"] == 1.0 and m[mode]["fscore"] == 1.0, m[mode]
        assert m[mode]["empty_mesh"] == 0.0
        assert m[mode]["acc"] < PRESET.tsdf_voxel_length_m
    assert m["depth"]["abs_rel"] < 1e-6 and m["depth"]["delta_1_25"] == 1.0
    assert m["depth"]["abs_rel_median_scaled"] < 1e-6
    assert m["depth"]["num_valid_px"] == 8 * HW[0] * HW[1]
    assert any("seeded" in note and "unseeded" in note for note in res.notes)
    assert res.fused_points["recon_unposed"].shape == (PRESET.num_sample_points, 3)
    assert res.pose_errors.max_deg.shape == (28,)


def test_same_inputs_same_numbers(box: Box, perfect) -> None:
    a, first = perfect
    pred = PredictedScene(_in_other_frame(box.poses, a), box.K, box.depth * a)
    again = evaluate_scene(pred, box.gt, PRESET, modes=("recon_posed",), keep_points=True)
    assert again.metrics["recon_posed"] == first.metrics["recon_posed"]
    np.testing.assert_array_equal(again.fused_points["recon_posed"], first.fused_points["recon_posed"])


@pytest.mark.parametrize(("error", "delta"), [(0.1, 1.0), (0.3, 0.0)])
def test_depth_scale_error_gives_that_absrel(box: Box, error: float, delta: float) -> None:
    pred = PredictedScene(box.poses, box.K, box.depth * (1 + error))
    res = evaluate_scene(pred, box.gt, PRESET, modes=("pose", "depth"))
    assert res.metrics["sim3"]["scale"] == pytest.approx(1.0, rel=1e-12)
    assert res.metrics["depth"]["abs_rel"] == pytest.approx(error, abs=1e-6)
    assert res.metrics["depth"]["delta_1_25"] == delta
    assert res.metrics["depth"]["abs_rel_median_scaled"] < 1e-6
    assert "recon_posed" not in res.metrics


def test_reconstruction_degrades_with_depth_error(box: Box) -> None:
    f1 = {}
    for error in (0.02, 0.5):
        pred = PredictedScene(box.poses, box.K, box.depth * (1 + error))
        f1[error] = evaluate_scene(pred, box.gt, PRESET, modes=("recon_posed",)).metrics["recon_posed"]
    assert f1[0.02]["precision"] == 1.0 and f1[0.02]["fscore"] > 0.99
    assert f1[0.5]["fscore"] < 0.5 and f1[0.5]["acc"] > 5 * f1[0.02]["acc"]


def test_posed_prediction_brings_its_own_scale_and_gt_points_are_used_as_given(box: Box) -> None:
    wrong = PredictedScene(box.poses, box.K, box.depth * 1.5)  # unposed run: bad depth
    posed = PredictedScene(_in_other_frame(box.poses, 2.0, seed=9), box.K, box.depth * 2.0)
    points = sample_mesh_points(box.gt.mesh, 20_000, 123)
    gt = dataclasses.replace(box.gt, mesh=None, points=points)
    res = evaluate_scene(wrong, gt, PRESET, posed_prediction=posed, modes=("recon_posed",), keep_points=True)
    assert res.metrics["sim3"]["posed_scale"] == pytest.approx(0.5, rel=1e-12)
    assert res.metrics["recon_posed"]["fscore"] == 1.0
    np.testing.assert_array_equal(res.gt_points, points)
    assert any("GT points used as given" in note for note in res.notes)


def test_model_resolution_differs_from_gt(box: Box) -> None:
    """Prediction at half resolution: depth NEAREST-upsampled, K scaled by rows (DA3)."""
    hw = (HW[0] // 2, HW[1] // 2)
    K_model = box.K.copy()
    K_model[:, :2] *= 0.5
    rects = closed_box()
    depth = np.stack([render_depth(rects, K_model[0], T, hw) for T in box.poses])
    res = evaluate_scene(PredictedScene(box.poses, K_model, depth), box.gt, PRESET, modes=("recon_unposed", "depth"))
    assert res.metrics["recon_unposed"]["fscore"] > 0.99
    assert res.metrics["depth"]["abs_rel"] < 0.05


def test_empty_fused_mesh_is_reported(box: Box) -> None:
    gt = dataclasses.replace(box.gt, valid=np.zeros_like(box.gt.valid))
    res = evaluate_scene(PredictedScene(box.poses, box.K, box.depth), gt, PRESET, modes=("recon_posed",))
    m = res.metrics["recon_posed"]
    assert m["empty_mesh"] == 1.0 and m["fscore"] == 0.0 and m["acc"] == float("inf")
    assert any("empty" in note for note in res.notes)


def test_collinear_gt_centres_skip_alignment_modes(box: Box) -> None:
    n = 4
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = -np.arange(n, dtype=float)  # centres (k, 0, 0)
    gt = GroundTruthScene(poses, box.K[:n], HW, mesh=box.gt.mesh)
    res = evaluate_scene(PredictedScene(poses, box.K[:n], box.depth[:n]), gt, PRESET)
    assert set(res.metrics) == {"pose"} and res.metrics["pose"]["auc30"] == 1.0
    assert any("Sim(3) alignment failed" in note for note in res.notes)


def test_bad_inputs(box: Box) -> None:
    pred = PredictedScene(box.poses, box.K, box.depth)
    with pytest.raises(ShapeError):
        evaluate_scene(PredictedScene(box.poses[:3], box.K, box.depth), box.gt, PRESET)
    with pytest.raises(ShapeError):
        evaluate_scene(pred, dataclasses.replace(box.gt, valid=box.gt.valid[:, :10]), PRESET)
    with pytest.raises(BadInputError, match="unknown evaluation modes"):
        evaluate_scene(pred, box.gt, PRESET, modes=("recon",))
    with pytest.raises(BadInputError, match="GT geometry"):
        evaluate_scene(pred, dataclasses.replace(box.gt, mesh=None), PRESET, modes=("recon_posed",))
    with pytest.raises(BadInputError, match="fuses at"):
        evaluate_scene(pred, box.gt, "scannetpp")
    with pytest.raises(BadInputError, match="raw_hw"):
        evaluate_scene(pred, box.gt, get_preset("scannetpp", fusion_hw=HW))
