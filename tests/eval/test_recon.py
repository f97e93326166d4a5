"""Reconstruction pieces (selfgeom.eval.recon): down-sampling, sampling, metrics, depth preparation, TSDF."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from selfgeom.errors import ShapeError
from selfgeom.eval.recon import (
    TriangleMesh,
    crop_to_aabb,
    prepare_depth,
    reconstruction_metrics,
    resize_depth,
    sample_mesh_points,
    scale_intrinsics_rows,
    tsdf_fuse,
    voxel_down_sample,
)

from .deps import require_open3d
from .plane_scenes import corner_room, intrinsics, orbit_cameras, render_depth


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def test_voxel_down_sample_known_answer() -> None:
    # min bound (0,0,0) -> origin (-0.5,-0.5,-0.5) for d = 1: voxels [-0.5, 0.5), [0.5, 1.5), ...
    pts = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.5, 0.0, 0.0], [1.4, 0.2, 0.0], [3.0, 3.0, 3.0]])
    out = voxel_down_sample(pts, 1.0)
    expected = np.array([[0.2, 0.0, 0.0], [0.95, 0.1, 0.0], [3.0, 3.0, 3.0]])
    np.testing.assert_allclose(_sorted_rows(out), expected, atol=1e-15)
    assert voxel_down_sample(np.zeros((0, 3)), 0.1).shape == (0, 3)
    with pytest.raises(ValueError):
        voxel_down_sample(pts, 0.0)
    with pytest.raises(ShapeError):
        voxel_down_sample(np.zeros((3, 2)), 0.1)


@pytest.mark.parametrize("voxel", [0.05, 4.0 / 512.0])
def test_voxel_down_sample_equals_open3d(voxel: float) -> None:
    o3d = require_open3d()
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50_000, 3)) * [0.5, 1.0, 0.2] + [3.0, -1.0, 10.0]
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts)
    ref = np.asarray(pcd.voxel_down_sample(voxel).points)
    ours = voxel_down_sample(pts, voxel)
    assert ours.shape == ref.shape
    np.testing.assert_array_equal(_sorted_rows(ours), _sorted_rows(ref))


def _two_triangles() -> TriangleMesh:
    # triangle A area 0.5 in z = 0, triangle B area 1.5 in z = 1
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 1, 1]], dtype=float)
    return TriangleMesh(v, np.array([[0, 1, 2], [3, 4, 5]]))


def test_sample_mesh_points_seeded_uniform_and_order_free() -> None:
    mesh = _two_triangles()
    a = sample_mesh_points(mesh, 40_000, 7)
    assert a.shape == (40_000, 3)
    np.testing.assert_array_equal(a, sample_mesh_points(mesh, 40_000, 7))
    assert not np.array_equal(a, sample_mesh_points(mesh, 40_000, 8))
    # Area weighting: 1:3
    share_b = float(np.mean(a[:, 2] > 0.5))
    assert share_b == pytest.approx(0.75, abs=0.01)
    # Points lie inside their triangle.
    low, high = a[a[:, 2] < 0.5], a[a[:, 2] > 0.5]
    np.testing.assert_allclose(high[:, 2], 1.0, atol=1e-15)
    assert np.all(low[:, 0] + low[:, 1] <= 1 + 1e-12) and np.all(low[:, :2] >= -1e-12)
    assert np.all(high[:, 0] / 3 + high[:, 1] <= 1 + 1e-12)
    # Uniform inside: the centroid of the samples is the triangle centroid.
    np.testing.assert_allclose(low[:, :2].mean(axis=0), [1 / 3, 1 / 3], atol=0.01)
    # Triangle order does not matter.
    flipped = TriangleMesh(mesh.vertices, mesh.triangles[::-1])
    np.testing.assert_array_equal(a, sample_mesh_points(flipped, 40_000, 7))


def test_sample_mesh_points_empty_mesh() -> None:
    empty = TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    degenerate = TriangleMesh(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float), np.array([[0, 1, 2]]))
    for mesh in (empty, degenerate):
        assert mesh.is_empty
        assert sample_mesh_points(mesh, 10, 0).shape == (0, 3)
    with pytest.raises(ShapeError):
        TriangleMesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))


def test_metrics_strict_threshold() -> None:
    pred = np.array([[0.0, 0.0, 0.0]])
    gt = np.array([[0.5, 0.0, 0.0]])  # distance exactly 0.5 in binary
    at = reconstruction_metrics(pred, gt, threshold_m=0.5, voxel_m=None)
    assert at["precision"] == 0.0 and at["recall"] == 0.0 and at["fscore"] == 0.0
    assert at["acc"] == at["comp"] == at["overall"] == 0.5
    above = reconstruction_metrics(pred, gt, threshold_m=np.nextafter(0.5, 1.0), voxel_m=None)
    assert above["precision"] == 1.0 and above["recall"] == 1.0 and above["fscore"] == 1.0


def test_metrics_known_values_and_empty_clouds() -> None:
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    pred = np.array([[0.0, 0.01, 0], [1.0, 0.01, 0], [10.0, 0, 0]])
    m = reconstruction_metrics(pred, gt, threshold_m=0.05, voxel_m=None)
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(2 / 4)  # GT points 2 and 3 are far from any prediction
    assert m["fscore"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert m["acc"] == pytest.approx((0.01 + 0.01 + 7.0) / 3)
    assert m["comp"] == pytest.approx((0.01 + 0.01 + np.hypot(1, 0.01) + np.hypot(2, 0.01)) / 4)
    assert m["overall"] == pytest.approx((m["acc"] + m["comp"]) / 2)
    for p, g in ((np.zeros((0, 3)), gt), (pred, np.zeros((0, 3)))):
        e = reconstruction_metrics(p, g, threshold_m=0.05, voxel_m=0.01)
        assert e["acc"] == e["comp"] == e["overall"] == float("inf")
        assert e["precision"] == e["recall"] == e["fscore"] == 0.0


def test_crop_to_aabb_inclusive_margin() -> None:
    ref = np.array([[0.0, 0, 0], [1.0, 2.0, 3.0]])
    pts = np.array([[-0.1, 0, 0], [-0.1000001, 0, 0], [1.1, 2.1, 3.1], [0.5, 2.2, 1.0]])
    np.testing.assert_array_equal(crop_to_aabb(pts, ref, 0.1), pts[[0, 2]])
    m = reconstruction_metrics(pts, ref, threshold_m=0.5, voxel_m=None, crop_margin_m=0.1)
    assert m["num_pred_points"] == 2.0


def test_resize_depth_nearest_and_two_step() -> None:
    rng = np.random.default_rng(1)
    d = rng.uniform(1, 5, size=(2, 6, 8)).astype(np.float32)
    out = resize_depth(d, (12, 16))
    np.testing.assert_array_equal(out[1], cv2.resize(d[1], (16, 12), interpolation=cv2.INTER_NEAREST))
    two = resize_depth(d, (9, 12), raw_hw=(18, 24))
    raw = cv2.resize(d[0], (24, 18), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(two[0], cv2.resize(raw, (12, 9), interpolation=cv2.INTER_LINEAR))
    assert two.dtype == np.float32 and two.shape == (2, 9, 12)


def test_prepare_depth_masks_before_scaling() -> None:
    d = np.array([[[1.0, np.nan, 3.0, -1.0, np.inf, 2.0]]], dtype=np.float32)
    valid = np.array([[[True, True, False, True, True, True]]])
    out = prepare_depth(d, valid, 2.0)
    np.testing.assert_array_equal(out, [[[2.0, 0.0, 0.0, -2.0, 0.0, 4.0]]])
    # Without a GT mask, non-positive values are dropped too.
    np.testing.assert_array_equal(prepare_depth(d, None, 2.0), [[[2.0, 0.0, 6.0, 0.0, 0.0, 4.0]]])
    with pytest.raises(ShapeError):
        prepare_depth(d, valid[..., :3], 1.0)


def test_scale_intrinsics_rows_is_da3s_rule() -> None:
    K = np.array([[[100.0, 0.5, 40.0], [0.0, 110.0, 30.0], [0.0, 0.0, 1.0]]])
    out = scale_intrinsics_rows(K, (60, 80), (120, 320))
    np.testing.assert_array_equal(out, [[[400.0, 2.0, 160.0], [0.0, 220.0, 60.0], [0.0, 0.0, 1.0]]])


def test_tsdf_fuse_surface_lies_on_the_planes() -> None:
    require_open3d()
    hw = (48, 64)
    K = intrinsics(*hw, 40.0)
    poses = orbit_cameras(4)
    rects = corner_room()
    depth = np.stack([render_depth(rects, K, T, hw) for T in poses])
    mesh = tsdf_fuse(depth, np.repeat(K[None], 4, 0), poses, voxel_length_m=0.04, sdf_trunc_m=0.12, depth_trunc_m=1e4)
    assert not mesh.is_empty
    v = mesh.vertices
    dist_to_corner_planes = np.min(np.abs(v), axis=1)  # planes x = 0, y = 0, z = 0
    assert float(np.max(dist_to_corner_planes)) < 0.04
    # NaN depth is skipped exactly like 0 (why zeroing non-finite predictions matches DA3's NaN).
    holes, nan_holes = depth.copy(), depth.copy()
    holes[:, 8:40, 10:50], nan_holes[:, 8:40, 10:50] = 0.0, np.nan
    a = tsdf_fuse(holes, np.repeat(K[None], 4, 0), poses, voxel_length_m=0.04, sdf_trunc_m=0.12, depth_trunc_m=1e4)
    b = tsdf_fuse(nan_holes, np.repeat(K[None], 4, 0), poses, voxel_length_m=0.04, sdf_trunc_m=0.12, depth_trunc_m=1e4)
    assert len(a.triangles) < len(mesh.triangles)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    # Depth truncation below every depth, or no valid pixel: nothing is fused.
    assert tsdf_fuse(
        depth, np.repeat(K[None], 4, 0), poses, voxel_length_m=0.04, sdf_trunc_m=0.12, depth_trunc_m=0.5
    ).is_empty
    assert tsdf_fuse(
        np.zeros_like(depth), np.repeat(K[None], 4, 0), poses, voxel_length_m=0.04, sdf_trunc_m=0.12, depth_trunc_m=1e4
    ).is_empty
    with pytest.raises(ShapeError):
        tsdf_fuse(depth, K, poses, voxel_length_m=0.04, sdf_trunc_m=0.12, depth_trunc_m=1e4)
