"""Cross-check against the official DA3 0.1.1 benchmark code on identical inputs.

Needs ``depth-anything-3==0.1.1`` (installed ``--no-deps``), ``evo``, ``einops``, ``addict`` and,
for the reconstruction part, ``open3d``. A missing package FAILS these tests (see tests/eval/deps.py).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from selfgeom.eval.pose import evaluate_poses, pose_auc_da3, relative_pose_errors_da3
from selfgeom.eval.recon import reconstruction_metrics, tsdf_fuse
from selfgeom.geometry.sim3 import align_poses_umeyama

from .deps import require_da3, require_open3d
from .plane_scenes import corner_room, intrinsics, orbit_cameras, render_depth

TOL = 1e-6


@pytest.fixture(scope="module")
def da3():
    return require_da3()


def _w2c(rng: np.random.Generator, n: int, spread: float = 2.0) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3)) * spread
    return T.astype(np.float32)


def _perturbed(rng: np.random.Generator, gt: np.ndarray, rot_rad: float, trans: float) -> np.ndarray:
    pred = gt.astype(np.float64).copy()
    noise = Rotation.from_rotvec(rng.normal(size=(len(gt), 3)) * rot_rad).as_matrix()
    pred[:, :3, :3] = noise @ pred[:, :3, :3]
    pred[:, :3, 3] += rng.normal(size=(len(gt), 3)) * trans
    return pred.astype(np.float32)


def _cases() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(2024)
    cases: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for n in (2, 3, 10, 40):
        cases[f"random_n{n}"] = (_w2c(rng, n), _w2c(rng, n))
    gt = _w2c(rng, 25)
    cases["identical"] = (gt.copy(), gt)
    cases["near_identity"] = (_perturbed(rng, gt, 1e-4, 1e-4), gt)
    cases["small_noise"] = (_perturbed(rng, gt, 0.01, 0.02), gt)
    cases["bin_edges"] = (_perturbed(rng, gt, np.deg2rad(1.0) / np.sqrt(3), 0.03), gt)
    scaled = gt.copy()
    scaled[:, :3, 3] *= 1000.0
    cases["scaled_1000"] = (scaled, gt)
    flipped = gt.copy()
    axes = rng.normal(size=(len(flipped[::4]), 3))
    flip = Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=1, keepdims=True)).as_matrix()
    flipped[::4, :3, :3] = (flip @ flipped[::4, :3, :3].astype(np.float64)).astype(np.float32)
    cases["flip_180"] = (flipped, gt)
    z = Rotation.from_euler("z", 180, degrees=True).as_matrix().astype(np.float32)
    exact_flip = gt.copy()
    exact_flip[3, :3, :3] = z @ exact_flip[3, :3, :3]
    cases["exact_180_about_z"] = (exact_flip, gt)
    zero_t = gt.copy()
    zero_t[:, :3, 3] = 0.0
    cases["zero_translation_pred"] = (zero_t, gt)
    cases["zero_translation_both"] = (zero_t, zero_t.copy())
    nan_pred = gt.copy()
    nan_pred[4] = np.nan
    nan_pred[7, :3, 3] = np.inf
    cases["nan_inf"] = (nan_pred, gt)
    cases["rows_3x4"] = (_perturbed(rng, gt, 0.02, 0.05)[:, :3], gt[:, :3])
    return cases


CASES = _cases()


def _to_h(a: np.ndarray) -> np.ndarray:
    if a.shape[-2] == 4:
        return a
    out = np.zeros((len(a), 4, 4), dtype=a.dtype)
    out[:, :3] = a
    out[:, 3, 3] = 1
    return out


@pytest.mark.parametrize("name", sorted(CASES))
def test_pose_errors_and_auc_equal_da3(da3, name: str) -> None:
    bench, _ = da3
    pred, gt = CASES[name]
    ours = evaluate_poses(pred, gt)
    pred_t, gt_t = torch.from_numpy(_to_h(pred)), torch.from_numpy(_to_h(gt))
    theirs = bench.compute_pose(pred_t, gt_t)
    for T in (3, 5, 15, 30):
        assert abs(ours.auc[f"auc{T:02d}"] - float(theirs[f"auc{T:02d}"])) <= TOL
    r, t = bench.se3_to_relative_pose_error(
        bench.align_to_first_camera(pred_t), bench.align_to_first_camera(gt_t), len(pred_t)
    )
    np.testing.assert_allclose(ours.errors.rotation_deg, r.numpy(), rtol=0, atol=TOL, equal_nan=True)
    np.testing.assert_allclose(ours.errors.translation_deg, t.numpy(), rtol=0, atol=TOL, equal_nan=True)
    # AUC@1 (our extension) is DA3's formula at T = 1.
    auc1, _ = bench.calculate_auc_np(r.numpy(), t.numpy(), max_threshold=1)
    assert abs(ours.auc["auc01"] - auc1) <= TOL
    i1, i2 = bench.build_pair_index(len(pred_t))
    assert np.array_equal(ours.errors.pair_i, i1.numpy()) and np.array_equal(ours.errors.pair_j, i2.numpy())


def test_structured_cases_behave_as_the_protocol_says(da3) -> None:
    """Sanity of the structured inputs themselves (so the cross-check covers those regimes)."""
    err = relative_pose_errors_da3(*CASES["exact_180_about_z"])
    involved = (err.pair_i == 3) | (err.pair_j == 3)
    assert np.all(err.rotation_deg[involved] > 179.9) and np.all(err.rotation_deg[~involved] < 0.1)
    err = relative_pose_errors_da3(*CASES["zero_translation_pred"])
    np.testing.assert_array_equal(err.translation_deg, np.float32(90.0))
    err = relative_pose_errors_da3(*CASES["nan_inf"])
    assert np.isnan(err.max_deg).any() and (err.translation_deg > 1e7).any()
    assert pose_auc_da3(err.max_deg, 30) < 1.0


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("n", [3, 5, 10, 25, 60])
@pytest.mark.parametrize("ransac", [True, False])
def test_sim3_alignment_equals_da3(da3, n: int, dtype: type, ransac: bool) -> None:
    _, pose_align = da3
    rng = np.random.default_rng(100 + n)
    gt = _w2c(rng, n).astype(np.float64)
    q = Rotation.random(random_state=n).as_matrix()
    a, b = float(np.exp(rng.uniform(-1.5, 1.5))), rng.normal(size=3) * 3
    c2w = np.linalg.inv(gt)
    pred_c2w = c2w.copy()
    pred_c2w[:, :3, :3] = q @ c2w[:, :3, :3]
    pred_c2w[:, :3, 3] = a * c2w[:, :3, 3] @ q.T + b + rng.normal(size=(n, 3)) * 0.05 * a
    pred_c2w[rng.random(n) < 0.15, :3, 3] += 2.0 * a
    pred = np.linalg.inv(pred_c2w)
    gt_in, pred_in = gt.astype(dtype), pred.astype(dtype)
    r_ref, t_ref, s_ref, ext_ref = pose_align.align_poses_umeyama(
        gt_in.copy(), pred_in.copy(), return_aligned=True, ransac=ransac, random_state=42
    )
    aligned, s, R, t = align_poses_umeyama(
        torch.from_numpy(gt_in), torch.from_numpy(pred_in), ransac=ransac, random_state=42
    )
    rel = 1e-6 if dtype is np.float64 else 1e-5
    assert abs(float(s) / s_ref - 1) <= rel
    np.testing.assert_allclose(R.double().numpy(), r_ref, rtol=0, atol=rel)
    np.testing.assert_allclose(t.double().numpy(), t_ref, rtol=0, atol=rel * (1 + np.abs(t_ref).max()))
    np.testing.assert_allclose(
        aligned.double().numpy(), _to_h(ext_ref), rtol=0, atol=rel * 10 * (1 + np.abs(ext_ref).max())
    )


def test_reconstruction_metrics_equal_da3(da3) -> None:
    require_open3d()
    bench, _ = da3
    rng = np.random.default_rng(5)
    gt = rng.uniform(-1, 1, size=(20_000, 3))
    pred = gt[:15_000] + rng.normal(size=(15_000, 3)) * 0.03
    pred = np.concatenate([pred, rng.uniform(-1.5, 1.5, size=(2_000, 3))])
    for threshold, voxel in ((0.05, 4.0 / 512.0), (0.25, 4.0 / 512.0 * 5), (0.05, None)):
        theirs = bench.evaluate_3d_reconstruction(pred, gt, threshold=threshold, down_sample=voxel)
        ours = reconstruction_metrics(pred, gt, threshold_m=threshold, voxel_m=voxel)
        for key in ("acc", "comp", "overall", "precision", "recall", "fscore"):
            assert ours[key] == pytest.approx(theirs[key], rel=1e-12, abs=1e-15), key


def test_tsdf_fusion_equals_da3(da3) -> None:
    o3d = require_open3d()
    bench, _ = da3
    hw = (48, 64)
    K = intrinsics(*hw, 40.0)
    poses = orbit_cameras(5)
    depth = np.stack([render_depth(corner_room(), K, T, hw) for T in poses])
    Ks = np.repeat(K[None], 5, 0)
    images = np.full((5, *hw, 3), 128, dtype=np.uint8)
    volume = bench.create_tsdf_volume(voxel_length=0.04, sdf_trunc=0.12)
    ref = bench.fuse_depth_to_tsdf(volume, depth, images, Ks, poses, max_depth=1e4)
    ours = tsdf_fuse(depth, Ks, poses, voxel_length_m=0.04, sdf_trunc_m=0.12, depth_trunc_m=1e4, images=images)
    assert isinstance(ref, o3d.geometry.TriangleMesh) and len(ours.triangles) > 100
    np.testing.assert_array_equal(ours.vertices, np.asarray(ref.vertices))
    np.testing.assert_array_equal(ours.triangles, np.asarray(ref.triangles))


@pytest.mark.parametrize("mode", ["recon_unposed", "recon_posed"])
def test_fusion_inputs_equal_da3_7scenes_preparation(da3, mode: str) -> None:
    """Resize, GT masking before scaling, intrinsics rows and Sim(3) poses as DA3's 7Scenes loader."""
    from addict import Dict
    from depth_anything_3.bench.datasets.sevenscenes import SevenScenes

    from selfgeom.eval.recon import prepare_depth, resize_depth, scale_intrinsics_rows

    rng = np.random.default_rng(3)
    n, model_hw, orig_hw = 6, (21, 28), (48, 64)
    gt_ext = _w2c(rng, n)
    pred_ext = _perturbed(rng, gt_ext, 0.01, 0.05)
    pred_ext[:, :3, 3] *= 0.4
    depth = rng.uniform(0.5, 4.0, size=(n, *model_hw)).astype(np.float32)
    depth[0, 3, 4], depth[1, 0, 0] = np.inf, np.nan
    valid = rng.random((n, *orig_hw)) > 0.2
    K_pred = np.repeat(intrinsics(*model_hw, 20.0)[None], n, 0).astype(np.float32)
    K_gt = np.repeat(intrinsics(*orig_hw, 45.0)[None], n, 0).astype(np.float32)

    class Fixture(SevenScenes):
        def _load_gt_mask(self, path: str) -> np.ndarray:
            return valid[int(path)]

    loader = object.__new__(Fixture)
    pred_data = Dict({"depth": depth, "extrinsics": pred_ext[:, :3], "intrinsics": K_pred})
    gt_data = Dict({"extrinsics": gt_ext, "intrinsics": K_gt, "aux": {"gt_depth_files": [str(i) for i in range(n)]}})
    prep = loader._prep_unposed if mode == "recon_unposed" else loader._prep_posed
    ref_depth, ref_K, ref_ext = prep(pred_data, gt_data, [orig_hw] * n, scene="fixture")

    # DA3 masks by multiplying, so a non-finite prediction becomes NaN (inf * 0); Open3D skips NaN
    # depth exactly like 0, ours writes 0.
    ref_depth = np.nan_to_num(ref_depth, nan=0.0)
    aligned, s, _, _ = align_poses_umeyama(torch.from_numpy(gt_ext), torch.from_numpy(pred_ext[:, :3]))
    ours_depth = prepare_depth(resize_depth(depth, orig_hw), valid, float(s))
    np.testing.assert_allclose(ours_depth, ref_depth, rtol=1e-6, atol=0)
    assert np.array_equal(ours_depth == 0, ref_depth == 0)
    if mode == "recon_unposed":
        np.testing.assert_allclose(scale_intrinsics_rows(K_pred, model_hw, orig_hw), ref_K, rtol=1e-6)
        np.testing.assert_allclose(aligned.numpy(), _to_h(ref_ext), rtol=0, atol=1e-5)
    else:
        np.testing.assert_array_equal(ref_K, K_gt)
        np.testing.assert_array_equal(ref_ext, gt_ext)
