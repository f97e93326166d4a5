"""SIFT backend: quality on exact-GT pairs, pixel convention under resizing, budget, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.matching import MatcherConfig, TooFewMatchesError, create_matcher
from selfgeom.matching.base import resize_for_extraction, to_original_px
from selfgeom.matching.quality import gt_reprojection, pair_match_quality
from selfgeom.matching.sift import SiftMatcher, detect_sift, match_descriptors, rootsift
from selfgeom.schemas.manifest import SceneManifest, ViewRecord

from .scenes import BoxRoom, apply_h, homography_pair, intrinsics, noise_texture, orbit_cameras, t64


def _homography_quality(sm, H, thr):
    p = sm.pairs[0]
    kp_i = torch.from_numpy(sm.keypoints_px[0]).double()
    kp_j = torch.from_numpy(sm.keypoints_px[1]).double()
    gt = torch.from_numpy(apply_h(H, sm.keypoints_px[0].astype(np.float64)))
    h, w = sm.image_hw[1]
    valid = (gt[:, 0] >= -0.5) & (gt[:, 0] <= w - 0.5) & (gt[:, 1] >= -0.5) & (gt[:, 1] <= h - 0.5)
    q, _, _ = pair_match_quality(kp_i, kp_j, torch.from_numpy(p.idx_i), torch.from_numpy(p.idx_j), gt, valid, thr)
    return q


@pytest.fixture(scope="module")
def hpair():
    return homography_pair(240, 320, seed=3)


def test_sift_precision_on_textured_homography_pair(hpair):
    a, b, H = hpair
    sm = create_matcher(MatcherConfig(backend="sift", max_keypoints=800)).match_images([a, b], ["a", "b"])
    q = _homography_quality(sm, H, 2.0)
    assert q.n_matches > 200
    assert q.precision > 0.9
    assert q.recall > 0.5


def test_image_scale_keeps_original_pixel_coordinates(hpair):
    a, b, H = hpair
    full = create_matcher(MatcherConfig(backend="sift", max_keypoints=800)).match_images([a, b], ["a", "b"])
    half_cfg = MatcherConfig(backend="sift", max_keypoints=800, image_scale=0.5)
    half = create_matcher(half_cfg).match_images([a, b], ["a", "b"])
    # same frame: half-resolution matches obey the same homography in original pixels
    assert _homography_quality(half, H, 3.0).precision > 0.9
    kp_full, kp_half = full.keypoints_px[0], half.keypoints_px[0]
    assert kp_half[:, 0].max() > 0.8 * 320 and kp_half[:, 1].max() > 0.8 * 240
    # the same points found at both scales coincide (no 0.5 / s offset)
    dist = np.linalg.norm(kp_half[:, None] - kp_full[None], axis=-1)
    nn = dist.argmin(axis=1)
    close = dist[np.arange(len(nn)), nn] < 1.5
    assert close.sum() > 0.3 * kp_half.shape[0]
    offset = (kp_half - kp_full[nn])[close]
    assert np.all(np.abs(np.median(offset, axis=0)) < 0.15)


def _blob_image(cx: float, cy: float, sigma: float = 4.0) -> np.ndarray:
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float64)
    return (30 + 200 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma**2))).astype(np.uint8)


@pytest.mark.parametrize("scale", [1.0, 0.5, 2.0])
def test_convention_blob_centre_is_found_at_its_centre_origin_position(scale):
    """A Gaussian blob centred on pixel (70, 50) is detected there at every scale; a corner-origin
    slip or the 0.5/s rescale error would move it by >= 0.25 px."""
    xy, _, _, sigma, _ = detect_sift(_blob_image(70.0, 50.0), 10, scale)
    k = np.argmin(np.linalg.norm(xy - [70.0, 50.0], axis=1))
    assert np.linalg.norm(xy[k] - [70.0, 50.0]) < 0.1
    assert 3.0 < sigma[k] < 4.5  # sigma in original pixels at every scale


def test_convention_resize_maps_pixel_edges_to_pixel_edges():
    img = np.zeros((100, 200), np.uint8)
    small, s = resize_for_extraction(img, 0.3)
    assert small.shape == (30, 60) and s == (0.3, 0.3)
    edges = np.array([[-0.5, -0.5], [59.5, 29.5]], np.float32)
    np.testing.assert_allclose(to_original_px(edges, s), [[-0.5, -0.5], [199.5, 99.5]], atol=1e-4)


def test_rootsift_is_unit_norm_and_hellinger():
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 50, (20, 128)).astype(np.float32)
    r = rootsift(d)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-5)
    p = d / d.sum(1, keepdims=True)
    np.testing.assert_allclose(r @ r.T, np.sqrt(p) @ np.sqrt(p).T, atol=1e-5)


def test_match_descriptors_ratio_and_mutual():
    e = torch.eye(4)
    desc_j = torch.stack([e[0], e[1], e[2], (e[2] + 0.05 * e[3]) / (1 + 0.05**2) ** 0.5])
    desc_i = torch.stack([e[0], (e[1] + 0.5 * e[0]) / 1.25**0.5, (e[2] + 0.3 * e[3]) / 1.09**0.5])
    a, b, s = match_descriptors(desc_i, desc_j, ratio=0.8, mutual=True)
    # i0 -> j0 exact; i1 -> j1 (d1/d2 ~ 0.75); i2 lies between j3 and j2 (d1/d2 ~ 0.83): ratio test fails
    assert a.tolist() == [0, 1] and b.tolist() == [0, 1]
    assert torch.all((s >= 0) & (s <= 1)) and s[0] == 1.0
    a, b, _ = match_descriptors(desc_i, desc_j, ratio=1.0, mutual=True)
    assert a.tolist() == [0, 1, 2]
    # mutual check: two rows share a nearest column; only the closer one survives
    desc_i2 = torch.stack([e[0], (e[0] + 0.3 * e[1]) / 1.09**0.5])
    a, b, _ = match_descriptors(desc_i2, torch.stack([e[0], e[3]]), ratio=1.0, mutual=True)
    assert a.tolist() == [0] and b.tolist() == [0]
    a, _, _ = match_descriptors(desc_i2, torch.stack([e[0], e[3]]), ratio=1.0, mutual=False)
    assert a.tolist() == [0, 1]


def test_keypoint_budget_keeps_strongest_and_is_deterministic():
    img = noise_texture(200, 260, seed=5)
    xy_all, r_all, *_ = detect_sift(img, 100000, 1.0)
    xy, r, *_ = detect_sift(img, 50, 1.0)
    assert xy.shape == (50, 2) and xy_all.shape[0] > 50
    assert r.min() >= np.sort(r_all)[-50] - 1e-9
    xy2, r2, _d2, *_ = detect_sift(img, 50, 1.0)
    np.testing.assert_array_equal(xy, xy2)
    np.testing.assert_array_equal(r, r2)


def test_match_images_is_deterministic(hpair):
    a, b, _ = hpair
    m = create_matcher(MatcherConfig(backend="sift", max_keypoints=300))
    r1, r2 = m.match_images([a, b], ["a", "b"]), m.match_images([a, b], ["a", "b"])
    np.testing.assert_array_equal(r1.pairs[0].idx_i, r2.pairs[0].idx_i)
    np.testing.assert_array_equal(r1.pairs[0].scores, r2.pairs[0].scores)


def test_sift_on_rendered_room_against_depth_gt():
    hw = (240, 320)
    K = intrinsics(hw, 260.0)
    room = BoxRoom(seed=1)
    T = orbit_cameras(16, seed=1)
    views = [0, 1]
    images = [room.render(K, T[k], hw) for k in views]
    sm = create_matcher(MatcherConfig(backend="sift", max_keypoints=1000)).match_images(images, ["v0", "v1"])
    p = sm.pairs[0]
    kp_i, kp_j = (torch.from_numpy(sm.keypoints_px[k]).double() for k in (0, 1))
    depth = [t64(room.depth(K, T[k], hw)) for k in views]
    gt, visible, known = gt_reprojection(kp_i, depth[0], t64(K), t64(T[0]), t64(K), t64(T[1]), hw, depth_j=depth[1])
    q, _, _ = pair_match_quality(
        kp_i, kp_j, torch.from_numpy(p.idx_i), torch.from_numpy(p.idx_j), gt, visible, 2.0, gt_known=known
    )
    assert q.n_evaluable > 50
    assert q.precision > 0.9


def test_bad_input_is_recorded_not_raised(hpair):
    a, b, _ = hpair
    blank = np.full_like(a, 128)
    other = noise_texture(240, 320, seed=99)
    m = create_matcher(MatcherConfig(backend="sift", max_keypoints=500, min_matches=15))
    sm = m.match_images([a, blank, b, other], ["a", "blank", "b", "other"])
    assert sm.view_status == ("ok", "no_keypoints", "ok", "ok")
    st = {(p.i, p.j): p.status for p in sm.pairs}
    assert st[(0, 1)] == st[(1, 2)] == st[(1, 3)] == "no_keypoints"
    assert st[(0, 2)] == "ok"
    assert st[(0, 3)] in ("no_matches", "too_few_matches") and st[(2, 3)] in ("no_matches", "too_few_matches")
    summary = sm.summary()
    assert summary["views_not_ok"] == {"blank": "no_keypoints"}
    assert summary["num_usable_pairs"] == 1
    assert "blank" in next(p for p in sm.pairs if (p.i, p.j) == (0, 1)).reason


def test_scene_without_usable_pairs_raises_typed_error():
    blank = np.full((120, 160, 3), 90, np.uint8)
    m = create_matcher(MatcherConfig(backend="sift"))
    with pytest.raises(TooFewMatchesError) as exc:
        m.match_images([blank, blank.copy(), blank.copy()], ["x", "y", "z"], scene="flat")
    assert exc.value.scene == "flat"
    assert exc.value.summary["pair_status"] == {"no_keypoints": 3}
    assert "0 of 3 pairs" in str(exc.value)
    assert isinstance(exc.value, BadInputError)


def test_pairs_subset_and_validation(hpair):
    a, b, _ = hpair
    m = SiftMatcher(MatcherConfig(backend="sift", max_keypoints=200, min_pairs=0))
    sm = m.match_images([a, b, a], ["a", "b", "c"], pairs=[(0, 2)])
    assert [(p.i, p.j) for p in sm.pairs] == [(0, 2)]
    assert sm.pair(2, 0).num_matches == 200  # identical images: every keypoint matches itself
    uv_i, uv_j = sm.uv(sm.pairs[0])
    np.testing.assert_allclose(uv_i, uv_j)
    with pytest.raises(BadInputError):
        m.match_images([a, b], ["a", "b"], pairs=[(1, 0)])
    with pytest.raises(BadInputError):
        m.match_images([a], ["a"])
    with pytest.raises(BadInputError):
        m.match_images([a, b.astype(np.float32)], ["a", "b"])


def test_config_validation():
    with pytest.raises(ConfigError):
        MatcherConfig(backend="sift", features="disk")
    with pytest.raises(ConfigError):
        MatcherConfig(backend="sift", ratio=1.5)
    with pytest.raises(ConfigError):
        MatcherConfig.from_dict({"backend": "sift", "typo": 1})
    assert MatcherConfig.preset("lightglue_disk").features == "disk"
    assert MatcherConfig(backend="sift").key() != MatcherConfig(backend="sift", max_keypoints=100).key()


def test_match_manifest_reads_images(tmp_path, hpair):
    import cv2

    a, b, _ = hpair
    for name, img in (("a.png", a), ("b.png", b)):
        cv2.imwrite(str(tmp_path / name), img)
    views = tuple(ViewRecord(name=n, image_path=n, width=320, height=240) for n in ("a.png", "b.png"))
    man = SceneManifest(scene_id="hp", root=str(tmp_path), views=views)
    sm = create_matcher(MatcherConfig(backend="sift", max_keypoints=300)).match_manifest(man)
    assert sm.scene == "hp" and sm.view_names == ("a.png", "b.png") and sm.pairs[0].status == "ok"
    bad = SceneManifest(
        scene_id="hp",
        root=str(tmp_path),
        views=(views[0], ViewRecord(name="b", image_path="b.png", width=10, height=10)),
    )
    with pytest.raises(BadInputError, match="manifest says"):
        create_matcher(MatcherConfig(backend="sift")).match_manifest(bad)
