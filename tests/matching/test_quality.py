"""Match quality: GT reprojection with occlusion test, precision/recall, epipolar error (also on real data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from selfgeom.matching import MatcherConfig, create_matcher
from selfgeom.matching.base import load_image_rgb
from selfgeom.matching.quality import (
    MatchQuality,
    epipolar_errors,
    error_summary,
    filter_quality,
    gt_reprojection,
    pair_match_quality,
)

from .scenes import BoxRoom, intrinsics, orbit_cameras, t64

HW = (90, 120)
SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


@pytest.fixture(scope="module")
def room_views():
    K = intrinsics(HW, 90.0)
    T = orbit_cameras(12, seed=5)
    room = BoxRoom(seed=5)
    D = [room.depth(K, T[k], HW) for k in (0, 1)]
    return t64(K), t64(T[0]), t64(T[1]), t64(D[0]), t64(D[1])


def test_gt_reprojection_identity_and_validity(room_views):
    K, T0, _T1, D0, _D1 = room_views
    uv = torch.tensor([[0.0, 0.0], [60.0, 45.0], [119.0, 89.0], [200.0, 10.0]], dtype=torch.float64)
    same, visible, known = gt_reprojection(uv, D0, K, T0, K, T0, HW, depth_j=D0)
    torch.testing.assert_close(same[:3], uv[:3])
    assert visible.tolist() == [True, True, True, False]  # the last pixel is outside view 0: no GT depth
    assert torch.equal(known, visible)


def test_occlusion_test(room_views):
    K, T0, T1, D0, D1 = room_views
    v, u = torch.meshgrid(torch.arange(0, 90, 7.0), torch.arange(0, 120, 7.0), indexing="ij")
    uv = torch.stack([u.flatten(), v.flatten()], 1).double()
    gt, valid, known = gt_reprojection(uv, D0, K, T0, K, T1, HW, depth_j=D1)
    _, valid_no_occ, _ = gt_reprojection(uv, D0, K, T0, K, T1, HW)
    assert valid.sum() > 20 and torch.equal(valid, valid_no_occ)  # a convex room hides nothing
    assert known.all() and not valid.all()  # every pixel has depth; some leave view 1
    occluded = D1.clone()
    occluded[:, :60] = 0.3  # an occluder in front of view 1's left half
    _, valid_occ, _ = gt_reprojection(uv, D0, K, T0, K, T1, HW, depth_j=occluded)
    left = gt[:, 0] < 59.5
    assert not valid_occ[left].any() and torch.equal(valid_occ[~left], valid[~left])


def test_pair_match_quality_counts():
    kp_i = torch.tensor([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    kp_j = torch.tensor([[0.5, 0.0], [10.0, 5.0], [20.0, 1.0], [90.0, 9.0]])
    gt = kp_i.clone()
    valid = torch.tensor([True, True, True, False])
    # matches: 0->0 correct (0.5 px), 1->1 wrong (5 px), 2->2 correct (1 px), 3->3 not evaluable
    q, correct, evaluable = pair_match_quality(kp_i, kp_j, torch.arange(4), torch.arange(4), gt, valid, 2.0)
    assert (q.n_matches, q.n_evaluable, q.n_correct, q.n_matchable) == (4, 3, 2, 2)
    assert q.precision == pytest.approx(2 / 3) and q.recall == 1.0
    assert correct.tolist() == [True, False, True, False] and evaluable.tolist() == [True, True, True, False]
    # with known GT for keypoint 3 (it is just not visible in j), its match counts as wrong
    q_known, correct_k, evaluable_k = pair_match_quality(
        kp_i, kp_j, torch.arange(4), torch.arange(4), gt, valid, 2.0, gt_known=torch.ones(4, dtype=torch.bool)
    )
    assert (q_known.n_evaluable, q_known.n_correct) == (4, 2) and torch.equal(correct_k, correct)
    assert evaluable_k.all()
    pooled = q + q
    assert pooled.n_correct == 4 and pooled.precision == q.precision
    with pytest.raises(ValueError):
        q + MatchQuality(1.0, 0, 0, 0, 0)


def test_filter_quality():
    correct = torch.tensor([True, True, True, False, False])
    keep = torch.tensor([True, True, False, True, False])
    q = filter_quality(correct, keep)
    assert q["precision"] == pytest.approx(2 / 3) and q["recall"] == pytest.approx(2 / 3)
    assert q["f1"] == pytest.approx(2 / 3)
    assert filter_quality(correct, torch.zeros(5, dtype=torch.bool))["f1"] == 0.0


def test_epipolar_errors_zero_for_true_matches_and_kinds(room_views):
    K, T0, T1, D0, _ = room_views
    uv0 = torch.tensor([[30.0, 20.0], [70.0, 50.0], [100.0, 80.0]], dtype=torch.float64)
    uv1, valid, _ = gt_reprojection(uv0, D0, K, T0, K, T1, HW)
    uv0, uv1 = uv0[valid], uv1[valid]
    assert epipolar_errors(uv0, uv1, K, T0, K, T1).max() < 1e-6
    shifted = uv1 + torch.tensor([0.0, 3.0], dtype=torch.float64)
    e_s = epipolar_errors(uv0, shifted, K, T0, K, T1, "sampson")
    e_y = epipolar_errors(uv0, shifted, K, T0, K, T1, "symmetric")
    assert torch.all(e_s > 0.1) and torch.all(e_s <= 3.0 + 1e-9) and torch.all(e_y > 0.1)
    s = error_summary(torch.tensor([0.5, 1.5, 3.0, float("nan")]))
    assert s["n"] == 3 and s["median"] == 1.5 and s["below_2px"] == pytest.approx(2 / 3)


def _temple(k: int):
    rows = [line.split() for line in (SHARED / "templeSparseRing" / "templeSR_par.txt").read_text().splitlines()[1:]]
    v = np.array(rows[k][1:], float)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = v[9:18].reshape(3, 3), v[18:]
    return rows[k][0], torch.tensor(v[:9].reshape(3, 3)), torch.tensor(T)


def _fountain(k: int):
    v = np.array((SHARED / "fountain-P11" / "gt_dense_cameras" / f"{k:04d}.jpg.camera").read_text().split(), float)
    R_wc, C = v[12:21].reshape(3, 3), v[21:24]  # camera-to-world rotation and centre (see README)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_wc.T, -R_wc.T @ C
    return torch.tensor(v[:9].reshape(3, 3)), torch.tensor(T)


def test_real_temple_epipolar_error_under_gt_cameras():
    if not (SHARED / "templeSparseRing").is_dir():
        pytest.skip("../shared/data/real/templeSparseRing is not present")
    (na, Ka, Ta), (nb, Kb, Tb) = _temple(0), _temple(1)
    images = [load_image_rgb(SHARED / "templeSparseRing" / n) for n in (na, nb)]
    sm = create_matcher(MatcherConfig(backend="sift", max_keypoints=2000)).match_images(images, [na, nb])
    uv_a, uv_b = (torch.from_numpy(x).double() for x in sm.uv(sm.pairs[0]))
    s = error_summary(epipolar_errors(uv_a, uv_b, Ka, Ta, Kb, Tb))
    assert s["n"] > 100 and s["median"] < 0.5 and s["below_2px"] > 0.85


def test_real_fountain_epipolar_error_at_quarter_scale():
    if not (SHARED / "fountain-P11").is_dir():
        pytest.skip("../shared/data/real/fountain-P11 is not present")
    images = [load_image_rgb(SHARED / "fountain-P11" / "images" / f"{k:04d}.jpg") for k in (4, 5)]
    cfg = MatcherConfig(backend="sift", max_keypoints=3000, image_scale=0.25)
    sm = create_matcher(cfg).match_images(images, ["4", "5"])
    assert sm.image_hw == ((2048, 3072), (2048, 3072))
    uv_a, uv_b = (torch.from_numpy(x).double() for x in sm.uv(sm.pairs[0]))
    (Ka, Ta), (Kb, Tb) = _fountain(4), _fountain(5)
    s = error_summary(epipolar_errors(uv_a, uv_b, Ka, Ta, Kb, Tb))  # full-resolution pixels
    assert s["n"] > 300 and s["median"] < 0.6 and s["below_4px"] > 0.9


def test_gt_reprojection_agrees_with_the_synthetic_generators_ray_casting():
    """Depth-map reprojection (any dataset) vs exact ray casting (selfgeom.datasets.synthetic)."""
    from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene, reproject_to_view

    sc = generate_scene(SyntheticSceneConfig.preset("demo", n_views=3, width=96, height=72, gt_points=200))
    uv = torch.rand(500, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    uv = uv * torch.tensor([95.0, 71.0], dtype=torch.float64)
    depth = [torch.where(v.depth_m > 0, v.depth_m, torch.nan).double() for v in sc.views]
    for j in (1, 2):
        exact, vis_exact = reproject_to_view(sc, 0, j, uv)
        ours, vis, _ = gt_reprojection(
            uv, depth[0], sc.K, sc.cam_from_world[0], sc.K, sc.cam_from_world[j], (72, 96), depth_j=depth[j]
        )
        both = vis & vis_exact
        assert both.sum() > 0.8 * vis_exact.sum()
        err = (exact - ours).norm(dim=1)[both]
        assert err.median() < 0.02 and (err < 0.5).double().mean() > 0.95
