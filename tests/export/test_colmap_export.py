"""COLMAP export (:func:`selfgeom.export.colmap.build_model`).

Two scenes: the shipped sample scene with exact GT keypoints (tracks seeded in view 0 and projected
with GT into views 1..5), for exact points, the pixel convention and the binary/text round trip; and
an analytic textured room rendered at 1280x960 with SIFT matches, for refinement from wrong cameras
(a weak model's focal length and poses), resolution-scaled limits and degenerate captures.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pycolmap
import pytest
import torch
from scipy.spatial import cKDTree

from selfgeom.datasets.images import read_image_rgb
from selfgeom.datasets.registry import load_synthetic
from selfgeom.datasets.synthetic.ply import read_ply_points
from selfgeom.errors import BadInputError
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.pose import evaluate_poses
from selfgeom.export import colmap as colmap_export
from selfgeom.export.colmap import (
    ColmapExportOptions,
    ExportDegenerateError,
    build_model,
    intrinsics_at_original_size,
    mean_reprojection_error,
    write_model,
)
from selfgeom.export.ply import fused_point_cloud, read_ply, write_ply
from selfgeom.export.tracks import PairKeypointMatches, Tracks, build_tracks
from selfgeom.geometry.camera import invert_pose, project_points, scale_intrinsics, transform_points, unproject_pixels
from selfgeom.matching.base import MatcherConfig, TooFewMatchesError
from selfgeom.matching.filtering import sample_depth
from selfgeom.matching.sift import SiftMatcher
from selfgeom.resources import sample_scene_dir

from tests.matching.scenes import BoxRoom, intrinsics, look_at, perturb_cameras

NO_REFINE = ColmapExportOptions(refine=False, min_points=10)
FAST = ColmapExportOptions(rounds=2)


@dataclasses.dataclass(frozen=True)
class GTSetup:
    names: tuple[str, ...]
    hw: tuple[int, int]
    K: np.ndarray
    cam_from_world: np.ndarray
    depth: np.ndarray
    images: list[np.ndarray]
    keypoints: list[np.ndarray]
    pairs: list[PairKeypointMatches]
    tracks: Tracks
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
        manifest.view_names[:n], (H, W), g.K[:n], g.cam_from_world[:n], g.depth[:n], images, keypoints, pairs,
        tracks, X.numpy()[first_kp], gt_points,
    )  # fmt: skip


def _build(s: GTSetup, options: ColmapExportOptions = NO_REFINE, **kw) -> colmap_export.ExportedModel:
    return build_model(
        s.names, [s.hw] * len(s.names), s.K, s.cam_from_world, s.keypoints, s.pairs, options, images=s.images, **kw
    )


def _observation_map(rec: pycolmap.Reconstruction) -> dict[tuple[int, int], int]:
    """``(view, keypoint) -> point3D id`` of every observation."""
    return {(el.image_id - 1, el.point2D_idx): pid for pid, p in rec.points3D.items() for el in p.track.elements}


def test_gt_cameras_triangulate_exact_points(gt: GTSetup) -> None:
    assert len(gt.tracks) > 200 and gt.tracks.lengths.max() >= 3
    model = _build(gt)
    rec = model.reconstruction
    assert not model.refined and rec is model.predicted and model.rejected is None and model.rounds == ()
    assert rec.num_points3D() >= 0.9 * len(gt.tracks)  # the rest fall under the 1.5 deg triangulation angle
    assert mean_reprojection_error(rec) < 0.02
    observed = _observation_map(rec)
    errors = []
    for t in range(len(gt.tracks)):
        views, kps = gt.tracks.track(t)
        pid = observed.get((int(views[0]), int(kps[0])))
        if pid is not None:
            distance = np.linalg.norm(gt.X[t] - rec.images[1].projection_center())
            errors.append(np.linalg.norm(rec.points3D[pid].xyz - gt.X[t]) / distance)
    assert np.median(errors) < 1e-4 and np.max(errors) < 1e-2
    # The points lie on the GT surface: as close to the GT surface samples as those are to each other.
    xyz = np.stack([p.xyz for p in rec.points3D.values()])
    d_gt, _ = cKDTree(gt.gt_points).query(xyz)
    spacing, _ = cKDTree(gt.gt_points).query(gt.gt_points, k=2)
    assert np.median(d_gt) <= 1.5 * np.median(spacing[:, 1])
    assert model.support_predicted == pytest.approx(1.0)
    # Colours are the images' pixels at the observations.
    pid, point = next(iter(rec.points3D.items()))
    el = point.track.elements[0]
    x, y = np.rint(rec.images[el.image_id].points2D[el.point2D_idx].xy - 0.5).astype(int)
    assert np.abs(point.color.astype(int) - gt.images[el.image_id - 1][y, x].astype(int)).max() <= 40


def test_cameras_images_and_pixel_convention(gt: GTSetup) -> None:
    rec = _build(gt).reconstruction
    assert rec.num_cameras() == 1 and rec.num_images() == len(gt.names)  # one capture size: one camera
    cam = rec.cameras[1]
    K = gt.K[0]
    assert cam.model.name == "SIMPLE_PINHOLE" and (cam.height, cam.width) == gt.hw
    assert list(cam.params) == [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5]
    for v, name in enumerate(gt.names):
        image = rec.find_image_with_name(name)
        assert image.image_id == v + 1 and image.camera_id == 1
        np.testing.assert_allclose(image.cam_from_world().matrix(), gt.cam_from_world[v][:3], atol=1e-12)
        xy = np.array([p.xy for p in image.points2D])
        np.testing.assert_array_equal(xy, gt.keypoints[v] + 0.5)
    per_view = build_model(
        gt.names, [gt.hw] * len(gt.names), gt.K, gt.cam_from_world, gt.keypoints, gt.pairs,
        dataclasses.replace(NO_REFINE, camera_sharing="per_view"),
    ).reconstruction  # fmt: skip
    assert per_view.num_cameras() == len(gt.names)
    assert [per_view.images[v + 1].camera_id for v in range(len(gt.names))] == list(range(1, len(gt.names) + 1))
    K_aniso = gt.K.copy()
    K_aniso[:, 1, 1] *= 1.05
    cameras, _ = colmap_export.model_cameras(K_aniso, [gt.hw] * len(gt.names), "auto")
    assert cameras[0].model.name == "PINHOLE" and list(cameras[0].params)[:2] == [K[0, 0], K[1, 1] * 1.05]
    with pytest.raises(BadInputError, match="one image size"):
        colmap_export.model_cameras(gt.K[:2], [gt.hw, (gt.hw[0], gt.hw[1] + 2)], "single")


def test_intrinsics_are_rescaled_to_the_original_size(gt: GTSetup) -> None:
    small_hw = (gt.hw[0] // 2, gt.hw[1] // 2)
    K_small = scale_intrinsics(torch.as_tensor(gt.K), gt.hw, small_hw).numpy()
    np.testing.assert_allclose(intrinsics_at_original_size(K_small, small_hw, [gt.hw] * len(gt.K)), gt.K, rtol=1e-12)


def test_binary_and_text_in_one_model_dir(gt: GTSetup, tmp_path) -> None:
    rec = _build(gt).reconstruction
    write_model(rec, tmp_path / "sparse" / "0")
    files = {p.name for p in (tmp_path / "sparse" / "0").iterdir()}
    assert files >= {f"{n}.{e}" for n in ("cameras", "images", "points3D") for e in ("bin", "txt")}
    text_only = tmp_path / "text"
    text_only.mkdir()
    for name in files:
        if name.endswith(".txt"):
            (text_only / name).write_bytes((tmp_path / "sparse" / "0" / name).read_bytes())
    for d, tol in ((tmp_path / "sparse" / "0", 0.0), (text_only, 1e-9)):
        back = pycolmap.Reconstruction(d)
        assert back.num_points3D() == rec.num_points3D() and back.num_images() == rec.num_images()
        for cid, cam in rec.cameras.items():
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
    left_only = np.where(conf > 1.5, gt.depth, 0.0)
    same, same_colours = fused_point_cloud(
        left_only, conf, gt.K, gt.cam_from_world, np.stack(gt.images), keep_fraction=1.0, voxel_fraction=0.005
    )
    np.testing.assert_array_equal(same, points)
    np.testing.assert_array_equal(same_colours, colours)


# ---- a 1280x960 capture with SIFT matches ---------------------------------------------------------

CAPTURE_HW = (960, 1280)
CAPTURE_FOCAL_PX = 1000.0


@dataclasses.dataclass(frozen=True)
class Capture:
    names: list[str]
    K: np.ndarray
    cam_from_world: np.ndarray
    images: list[np.ndarray]
    depth: list[np.ndarray]
    keypoints: list[np.ndarray]
    pairs: list[PairKeypointMatches]


def _capture_cameras(n: int) -> np.ndarray:
    """Cameras on a 1.6 m line facing the far wall of the room (4.2 m away), slightly up and down."""
    cams = [
        look_at(np.array([x, -1.2, 0.1 * (-1) ** k]), np.array([0.3 * x, 3.0, 0.0]))
        for k, x in enumerate(np.linspace(-0.8, 0.8, n))
    ]
    return np.stack(cams)


def _sift(images: list[np.ndarray], names: list[str]) -> tuple[list[np.ndarray], list[PairKeypointMatches]]:
    """SIFT on half-size images (as a matcher that resizes its input; keypoints in full-size pixels)."""
    matches = SiftMatcher(MatcherConfig(max_keypoints=1500, image_scale=0.5)).match_images(images, names)
    return list(matches.keypoints_px), [PairKeypointMatches(p.i, p.j, p.idx_i, p.idx_j) for p in matches.pairs]


@pytest.fixture(scope="module")
def capture() -> Capture:
    room = BoxRoom(seed=1, tex_px_per_m=200.0)
    T = _capture_cameras(4)
    K = intrinsics(CAPTURE_HW, CAPTURE_FOCAL_PX)
    names = [f"view_{v}" for v in range(len(T))]
    images = [room.render(K, T[v], CAPTURE_HW) for v in range(len(T))]
    depth = [room.depth(K, T[v], CAPTURE_HW) for v in range(len(T))]
    keypoints, pairs = _sift(images, names)
    return Capture(names, np.stack([K] * len(T)), T, images, depth, keypoints, pairs)


def _gt_consistent_tracks(c: Capture, tol_px: float = 2.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Tracks of the matches whose every observation is the GT projection (within ``tol_px``) of the
    point that GT depth lifts from its first observation."""
    tracks = build_tracks(c.pairs, [len(k) for k in c.keypoints])
    out = []
    for t in range(len(tracks)):
        views, kps = tracks.track(t)
        v0, uv0 = int(views[0]), torch.as_tensor(c.keypoints[views[0]][kps[0]][None], dtype=torch.float64)
        d0 = sample_depth(torch.as_tensor(c.depth[v0], dtype=torch.float64), uv0)
        X_cam = unproject_pixels(uv0, d0, torch.as_tensor(c.K[v0]))
        X = transform_points(invert_pose(torch.as_tensor(c.cam_from_world[v0])), X_cam)
        ok = True
        for v, k in zip(views, kps, strict=True):
            uv, z = project_points(transform_points(torch.as_tensor(c.cam_from_world[v]), X), torch.as_tensor(c.K[v]))
            ok &= bool(z[0] > 0) and float(np.linalg.norm(uv[0].numpy() - c.keypoints[v][k])) < tol_px
        if ok:
            out.append((views, kps))
    return out


def _weak_model_cameras(c: Capture) -> tuple[np.ndarray, np.ndarray]:
    """A feed-forward model's kind of error: focal length 30 % long, poses 2 deg and 5 cm off."""
    K = c.K.copy()
    K[:, 0, 0] *= 1.3
    K[:, 1, 1] *= 1.3
    T = perturb_cameras(c.cam_from_world, rot_deg=2.0, trans_m=0.05, seed=0)
    return K, T


def test_export_at_1280px_refines_wrong_cameras_and_keeps_tracks(capture: Capture) -> None:
    """From cameras a feed-forward model could give, the refined model keeps at least half of the GT-consistent
    tracks (measured: all of them; the old fixed 8 px limit with points from depth kept a few percent), the
    focal length comes back within 2 % (measured 0.1 %) and every pose improves."""
    K, T = _weak_model_cameras(capture)
    model = build_model(capture.names, [CAPTURE_HW] * 4, K, T, capture.keypoints, capture.pairs, images=capture.images)
    rec = model.reconstruction
    assert model.refined and model.rejected is None and model.warnings == ()
    assert model.scale == pytest.approx(1.28) and model.reproj_limit_px == pytest.approx(4.0 * 1.28)
    assert [r.reproj_limit_px for r in model.rounds][0] == pytest.approx(100.0 * 1.28)
    assert 4.0 <= model.rounds[-1].reproj_limit_px <= 4.0 * 1.28  # noise-adaptive, within the limit as given and scaled
    consistent = _gt_consistent_tracks(capture)
    assert len(consistent) > 500
    observed = _observation_map(rec)
    kept = 0
    for views, kps in consistent:
        ids = [observed.get((int(v), int(k))) for v, k in zip(views, kps, strict=True)]
        ids = [i for i in ids if i is not None]
        kept += bool(ids) and max(ids.count(i) for i in ids) >= 2
    assert kept >= 0.5 * len(consistent), (kept, len(consistent))
    assert abs(rec.cameras[1].mean_focal_length() / CAPTURE_FOCAL_PX - 1.0) < 0.02
    assert mean_reprojection_error(rec) < 1.0
    assert model.support_refined > 0.9 > model.support_predicted
    refined = np.stack([np.vstack([rec.images[v + 1].cam_from_world().matrix(), [0, 0, 0, 1]]) for v in range(4)])
    before = evaluate_poses(T, capture.cam_from_world).errors.max_deg
    after = evaluate_poses(refined, capture.cam_from_world).errors.max_deg
    assert np.all(after < before) and after.max() < 0.5
    poses, adjusted = model.adjusted_poses()  # what the guard's consensus signal compares with
    assert adjusted.all() and np.allclose(poses, refined)
    summary = model.summary()
    assert summary["num_images_with_points"] == 4 and summary["num_points"] == rec.num_points3D()
    assert summary["predicted_cameras"]["cameras"][0]["params"][0] == pytest.approx(1.3 * CAPTURE_FOCAL_PX)


def test_refinement_that_lowers_epipolar_support_is_rejected(capture: Capture, monkeypatch) -> None:
    """The GT-free check: a BA that moves a camera away from what the matches say is not kept."""
    real = colmap_export._bundle_adjust

    def harmful(rec, options, loss_scale_px):
        out = real(rec, options, loss_scale_px)
        frame = rec.frames[rec.images[3].frame_id]
        pose = frame.rig_from_world
        frame.rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.array([0.0, 0.0, math.sin(0.1), math.cos(0.1)])) * pose.rotation, pose.translation
        )
        return out

    monkeypatch.setattr(colmap_export, "_bundle_adjust", harmful)
    K = capture.K.copy()
    model = build_model(capture.names, [CAPTURE_HW] * 4, K, capture.cam_from_world, capture.keypoints, capture.pairs)
    assert not model.refined and "epipolar support" in model.rejected
    assert not model.adjusted_poses()[1].any()  # no kept refinement: no view counts as adjusted
    assert model.reconstruction is model.predicted and model.support_refined < model.support_predicted
    assert any("bundle adjustment rejected" in w for w in model.warnings)
    assert model.reconstruction.num_points3D() >= 50  # the GT cameras alone triangulate a model


def test_identical_images_fail_with_zero_baseline(capture: Capture) -> None:
    """Whatever cameras a model gives identical images (here: three distinct ones), no model is built."""
    image = capture.images[1]
    names = ["a", "b", "c"]
    keypoints, pairs = _sift([image, image, image], names)
    assert sum(len(p.idx_i) for p in pairs) > 1000
    for T in (np.stack([capture.cam_from_world[1]] * 3), capture.cam_from_world[:3]):
        with pytest.raises(ExportDegenerateError, match="zero baseline") as info:
            build_model(names, [CAPTURE_HW] * 3, capture.K[:3], T, keypoints, pairs, scene="same")
        assert info.value.scene == "same" and "identical images" in info.value.fix


def test_rotation_only_capture_fails_with_zero_baseline(capture: Capture) -> None:
    """A camera that only turns: matched keypoints move, but the rays of a match meet at no finite point."""
    room = BoxRoom(seed=1, tex_px_per_m=200.0)
    centre = np.array([0.0, -1.2, 0.0])
    T = np.stack([look_at(centre, centre + np.array([np.sin(a), np.cos(a), 0.0])) for a in (-0.12, 0.0, 0.12)])
    images = [room.render(capture.K[0], t, CAPTURE_HW) for t in T]
    keypoints, pairs = _sift(images, ["l", "c", "r"])
    with pytest.raises(ExportDegenerateError, match="zero baseline"):
        build_model(["l", "c", "r"], [CAPTURE_HW] * 3, capture.K[:3], T, keypoints, pairs, FAST)


def test_one_textured_view_fails_clearly(capture: Capture) -> None:
    blank = np.full_like(capture.images[0], 128)
    with pytest.raises(TooFewMatchesError, match="no_keypoints"):
        _sift([capture.images[0], blank, blank], ["tex", "blank1", "blank2"])
    # The export itself, handed no matches, fails with the reason.
    with pytest.raises(ExportDegenerateError, match="kept no matches"):
        build_model(
            ["tex", "blank"], [CAPTURE_HW] * 2, capture.K[:2], capture.cam_from_world[:2],
            [capture.keypoints[0], np.zeros((0, 2))], [],
        )  # fmt: skip


def test_small_images_keep_the_limits_as_given(gt: GTSetup) -> None:
    model = _build(gt, ColmapExportOptions(rounds=2, min_points=10))
    assert model.scale == 1.0 and model.reproj_limit_px == 4.0
    assert model.refined and mean_reprojection_error(model.reconstruction) < 0.05


@pytest.mark.parametrize(
    "field, value",
    [("min_tri_angle_deg", 0.0), ("max_angle_error_deg", 30.0), ("min_points", 0), ("max_reproj_px", 200.0)],
)
def test_option_limits_are_config_errors(field: str, value: float) -> None:
    """A zero triangulation angle (COLMAP's triangulator refuses it), a final limit looser than the
    first round's, no minimum point count: each a typed ConfigError before any triangulation."""
    from selfgeom.errors import ConfigError

    with pytest.raises(ConfigError, match=field.split("_deg")[0].split("_px")[0]):
        ColmapExportOptions(**{field: value})


def test_the_extreme_accepted_options_satisfy_colmaps_triangulator() -> None:
    o = ColmapExportOptions(min_tri_angle_deg=1e-3, max_angle_error_deg=20.0, start_angle_error_deg=89.0)
    for angle in (o.start_angle_error_deg, o.max_angle_error_deg):
        assert colmap_export.triangulator_options(angle, o.max_reproj_px, o.min_tri_angle_deg).check()
