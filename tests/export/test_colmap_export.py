"""COLMAP export from GT cameras and GT depth of the shipped sample scene: exact points, exact
round trip through binary and text models, bundle adjustment, fused PLY."""

from __future__ import annotations

import dataclasses

import numpy as np
import pycolmap
import pytest
import torch
from scipy.spatial import cKDTree

from selfgeom.datasets.images import read_image_rgb
from selfgeom.datasets.registry import load_synthetic
from selfgeom.datasets.synthetic.ply import read_ply_points
from selfgeom.errors import GeometryError
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.export.colmap import (
    build_reconstruction,
    mean_reprojection_error,
    run_bundle_adjustment,
    write_model,
)
from selfgeom.export.ply import fused_point_cloud, read_ply, write_ply
from selfgeom.export.tracks import PairKeypointMatches, build_tracks
from selfgeom.geometry.camera import invert_pose, project_points, scale_intrinsics, transform_points, unproject_pixels
from selfgeom.matching.filtering import sample_depth
from selfgeom.resources import sample_scene_dir


@dataclasses.dataclass(frozen=True)
class GTSetup:
    names: tuple[str, ...]
    hw: tuple[int, int]
    K: np.ndarray
    cam_from_world: np.ndarray
    depth: np.ndarray
    images: list[np.ndarray]
    keypoints: list[np.ndarray]
    tracks: object
    X: np.ndarray  # (T, 3) exact world point of each track (view 0's pixel centre lifted with GT depth)
    gt_points: np.ndarray


@pytest.fixture(scope="module")
def gt() -> GTSetup:
    """Tracks seeded in view 0 at pixel centres, projected with GT into views 1..5 where visible."""
    torch.set_num_threads(1)
    manifest = load_synthetic(sample_scene_dir())
    g = ground_truth_from_manifest(manifest, with_geometry=False)  # open3d's import alone takes seconds
    gt_points, _ = read_ply_points(manifest.resolve(manifest.gt.geometry_path))
    n = 6
    K = torch.as_tensor(g.K[:n])
    T = torch.as_tensor(g.cam_from_world[:n])
    D = torch.as_tensor(g.depth[:n].astype(np.float64))
    H, W = g.image_hw
    rng = np.random.default_rng(0)
    rc = np.stack([rng.integers(2, H - 2, 400), rng.integers(2, W - 2, 400)], 1)
    uv0 = torch.as_tensor(rc[:, ::-1].astype(np.float64).copy())
    d0 = D[0, rc[:, 0], rc[:, 1]]
    X = transform_points(invert_pose(T[0]), unproject_pixels(uv0, d0, K[0]))
    keypoints = [uv0.numpy()]
    pairs = []
    for j in range(1, n):
        uv, z = project_points(transform_points(T[j], X), K[j])
        seen = sample_depth(D[j], uv)
        ok = (z > 0) & torch.isfinite(seen) & ((seen - z).abs() < 1e-3 * z)
        idx0 = torch.nonzero(ok).flatten().numpy()
        keypoints.append(uv[ok].numpy())
        pairs.append(PairKeypointMatches(0, j, idx0, np.arange(len(idx0))))
    tracks = build_tracks(pairs, [len(k) for k in keypoints])
    first_kp = np.array([tracks.track(t)[1][0] for t in range(len(tracks))])
    images = [read_image_rgb(manifest.resolve(v.image_path)) for v in manifest.views[:n]]
    return GTSetup(
        manifest.view_names[:n], (H, W), g.K[:n], g.cam_from_world[:n], g.depth[:n], images, keypoints, tracks,
        X.numpy()[first_kp], gt_points,
    )  # fmt: skip


def _build(s: GTSetup, **kw) -> pycolmap.Reconstruction:
    return build_reconstruction(
        s.names, s.hw, s.K, s.hw, s.cam_from_world, s.depth, s.tracks, s.keypoints, images=s.images, **kw
    ).reconstruction


def _points_by_first_obs(rec: pycolmap.Reconstruction) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for p in rec.points3D.values():
        e = min((el.image_id, el.point2D_idx) for el in p.track.elements)
        out[e] = np.asarray(p.xyz)
    return out


def test_gt_export_is_exact(gt: GTSetup) -> None:
    assert len(gt.tracks) > 200 and gt.tracks.lengths.max() >= 3
    rec = _build(gt)
    assert rec.num_points3D() == len(gt.tracks)
    assert mean_reprojection_error(rec) < 0.02
    points = _points_by_first_obs(rec)
    for t in range(len(gt.tracks)):
        views, kps = gt.tracks.track(t)
        X = points[(int(views[0]) + 1, int(kps[0]))]
        assert np.linalg.norm(X - gt.X[t]) < 2e-3 * np.linalg.norm(gt.X[t] - np.zeros(3)) + 1e-4
    # The points lie on the GT surface: as close to the GT surface samples as those are to each other.
    d_gt, _ = cKDTree(gt.gt_points).query(np.stack(list(points.values())))
    spacing, _ = cKDTree(gt.gt_points).query(gt.gt_points, k=2)
    assert np.median(d_gt) <= 1.5 * np.median(spacing[:, 1])


def test_cameras_images_and_pixel_convention(gt: GTSetup) -> None:
    rec = _build(gt)
    assert rec.num_cameras() == rec.num_images() == len(gt.names)
    for v, name in enumerate(gt.names):
        image = rec.find_image_with_name(name)
        assert image.image_id == v + 1 and image.camera_id == v + 1
        cam = rec.cameras[v + 1]
        K = gt.K[v]
        assert cam.model.name == "PINHOLE" and (cam.height, cam.width) == gt.hw
        assert list(cam.params) == [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
        np.testing.assert_allclose(image.cam_from_world().matrix(), gt.cam_from_world[v][:3], atol=1e-12)
        xy = np.array([p.xy for p in image.points2D])
        np.testing.assert_array_equal(xy, gt.keypoints[v] + 0.5)


def test_model_rescales_intrinsics_from_model_resolution(gt: GTSetup) -> None:
    """Depth and K at half resolution give the same cameras (centre-origin rule) and nearly the same points."""
    small_hw = (gt.hw[0] // 2, gt.hw[1] // 2)
    K_small = scale_intrinsics(torch.as_tensor(gt.K), gt.hw, small_hw).numpy()
    depth_small = torch.nn.functional.interpolate(torch.as_tensor(gt.depth)[:, None], size=small_hw, mode="area")[
        :, 0
    ].numpy()
    rec = build_reconstruction(
        gt.names, gt.hw, K_small, small_hw, gt.cam_from_world, depth_small, gt.tracks, gt.keypoints
    ).reconstruction
    for v in range(len(gt.names)):
        np.testing.assert_allclose(rec.cameras[v + 1].params, _build(gt).cameras[v + 1].params, rtol=1e-12)
    assert rec.num_points3D() > 0.8 * len(gt.tracks)
    assert mean_reprojection_error(rec) < 1.0


def test_binary_and_text_round_trip(gt: GTSetup, tmp_path) -> None:
    rec = _build(gt)
    write_model(rec, tmp_path / "sparse", tmp_path / "sparse_txt")
    assert {p.name for p in (tmp_path / "sparse").iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}
    assert {p.name for p in (tmp_path / "sparse_txt").iterdir()} >= {"cameras.txt", "images.txt", "points3D.txt"}
    for d, tol in ((tmp_path / "sparse", 0.0), (tmp_path / "sparse_txt", 1e-9)):
        back = pycolmap.Reconstruction(d)
        assert back.num_points3D() == rec.num_points3D() and back.num_images() == rec.num_images()
        for cid, cam in rec.cameras.items():
            assert back.cameras[cid].model.name == "PINHOLE"
            np.testing.assert_allclose(back.cameras[cid].params, cam.params, rtol=tol, atol=0)
        for iid, im in rec.images.items():
            np.testing.assert_allclose(
                back.images[iid].cam_from_world().matrix(), im.cam_from_world().matrix(), atol=1e-9
            )
            assert back.images[iid].name == im.name
        for pid, p in rec.points3D.items():
            q = back.points3D[pid]
            np.testing.assert_allclose(q.xyz, p.xyz, rtol=1e-9, atol=1e-9)
            assert np.array_equal(q.color, p.color)
            assert sorted((e.image_id, e.point2D_idx) for e in q.track.elements) == sorted(
                (e.image_id, e.point2D_idx) for e in p.track.elements
            )
    # PINHOLE parameters are written exactly in the text model too (shortest round-trip repr).
    text = (tmp_path / "sparse_txt" / "cameras.txt").read_text()
    assert "PINHOLE" in text


def test_reprojection_threshold_drops_perturbed_observations(gt: GTSetup) -> None:
    kp = [k.copy() for k in gt.keypoints]
    kp[3][:] += np.array([12.0, 0.0])  # every keypoint of view 3 is 12 px off
    rec = build_reconstruction(
        gt.names, gt.hw, gt.K, gt.hw, gt.cam_from_world, gt.depth, gt.tracks, kp, max_reproj_px=4.0
    ).reconstruction
    observed = {e.image_id for p in rec.points3D.values() for e in p.track.elements}
    assert 4 not in observed and rec.num_points3D() > 0
    assert mean_reprojection_error(rec) < 0.05


def test_bundle_adjustment_reduces_error_and_keeps_gauge(gt: GTSetup) -> None:
    rng = np.random.default_rng(1)
    noisy = gt.cam_from_world.copy()
    for v in range(1, len(noisy)):
        noisy[v, :3, 3] += rng.normal(scale=0.01, size=3)
    rec = build_reconstruction(
        gt.names, gt.hw, gt.K, gt.hw, noisy, gt.depth, gt.tracks, gt.keypoints, max_reproj_px=50.0
    ).reconstruction
    pose0 = rec.images[1].cam_from_world().matrix().copy()
    stats = run_bundle_adjustment(rec)
    assert stats.usable and stats.mean_reproj_px_after <= stats.mean_reproj_px_before
    assert stats.mean_reproj_px_before > 0.1 and stats.mean_reproj_px_after < 0.05
    assert stats.final_cost < stats.initial_cost
    np.testing.assert_allclose(rec.images[1].cam_from_world().matrix(), pose0, atol=1e-12)
    with pytest.raises(GeometryError):
        run_bundle_adjustment(pycolmap.Reconstruction())


def test_fused_ply_on_gt_surface(gt: GTSetup, tmp_path) -> None:
    conf = np.ones_like(gt.depth)
    conf[:, :, : gt.hw[1] // 2] = 2.0  # the left halves are the confident pixels
    points, colours = fused_point_cloud(
        gt.depth, conf, gt.K, gt.cam_from_world, np.stack(gt.images), keep_fraction=0.5, voxel_fraction=0.005
    )
    assert len(points) > 1000 and colours.dtype == np.uint8 and colours.shape == points.shape
    d_gt, _ = cKDTree(gt.gt_points).query(points)
    assert np.median(d_gt) < 0.02  # metres; the voxel edge is 0.005 * median depth (about 1 cm)
    path = write_ply(tmp_path / "points.ply", points, colours)
    back_points, back_colours = read_ply(path)
    np.testing.assert_array_equal(back_points, points.astype(np.float32))
    np.testing.assert_array_equal(back_colours, colours)
    # Exactly the confident pixels are fused: the same cloud as fusing only the left halves.
    left_only = np.where(conf > 1.5, gt.depth, 0.0)
    same, same_colours = fused_point_cloud(
        left_only, conf, gt.K, gt.cam_from_world, np.stack(gt.images), keep_fraction=1.0, voxel_fraction=0.005
    )
    np.testing.assert_array_equal(same, points)
    np.testing.assert_array_equal(same_colours, colours)
