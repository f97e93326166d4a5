"""Pair selection: all pairs, sequential and retrieval pairs for long captures (and the ``auto`` rule),
frustum-overlap covisibility pruning, recall measurement."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.matching.base import MatcherConfig
from selfgeom.matching.pairs import (
    PairSelectionConfig,
    all_pairs,
    covisible_pairs,
    frustum_overlap,
    pair_selection_recall,
    retrieval_pairs,
    select_pairs,
    sequential_pairs,
    vlad_descriptors,
)
from selfgeom.matching.sift import SiftMatcher

from .scenes import BoxRoom, intrinsics, look_at, orbit_cameras, perturb_cameras, t64

HW = (96, 128)
N = 24


@pytest.fixture(scope="module")
def trajectory():
    K = intrinsics(HW, 100.0)
    room = BoxRoom(seed=2)
    T = orbit_cameras(N, seed=2)
    D = np.stack([room.depth(K, T[k], HW) for k in range(N)])
    Ks = t64(np.repeat(K[None], N, 0))
    truth = covisible_pairs(t64(T), Ks, HW, depth_maps=t64(D), min_overlap=0.1, grid=(32, 24), occlusion_rel_tol=0.03)
    return T, Ks, D, truth


def test_all_pairs():
    assert all_pairs(4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    assert len(all_pairs(40)) == 780 and all_pairs(1) == []


def test_truth_is_a_real_subset(trajectory):
    _, _, _, truth = trajectory
    n_true = truth.pairs.shape[0]
    assert 2 * N <= n_true <= 4 * N  # each view overlaps its nearest orbit neighbours only
    assert torch.all(truth.pairs[:, 0] < truth.pairs[:, 1])


@pytest.mark.parametrize("mode", ["depth_range", "depth_maps"])
def test_covisibility_from_predicted_cameras_keeps_overlapping_pairs(trajectory, mode):
    """'Predicted' cameras: GT + 2 deg / 5 cm noise; depth: a range, or GT maps with 10 % noise at half resolution."""
    T, Ks, D, truth = trajectory
    T_pred = t64(perturb_cameras(T, rot_deg=2.0, trans_m=0.05, seed=3))
    if mode == "depth_range":
        sel = covisible_pairs(T_pred, Ks, HW, depth_range=(0.5, 8.0), min_overlap=0.02)
    else:
        rng = np.random.default_rng(0)
        D_pred = D * np.clip(1 + 0.1 * rng.standard_normal(D.shape), 0.5, 1.5)
        sel = covisible_pairs(T_pred, Ks, HW, depth_maps=t64(D_pred[:, ::2, ::2]), min_overlap=0.05)
    r = pair_selection_recall(sel.pairs, truth.pairs, N)
    assert r["recall"] >= 0.95
    assert r["fraction"] <= 0.3  # from 276 pairs to at most 83
    assert sel.overlap.shape == (sel.pairs.shape[0],) and torch.all(sel.overlap >= 0.02)


def test_overlap_of_identical_and_opposite_cameras():
    K = t64(intrinsics(HW, 100.0))
    a = look_at(np.zeros(3), np.array([1.0, 0, 0]))
    b = look_at(np.zeros(3), np.array([-1.0, 0, 0]))
    T = t64(np.stack([a, a, b]))
    ov = frustum_overlap(T, K.expand(3, 3, 3), HW, depth_range=(1.0, 5.0))
    torch.testing.assert_close(ov[0, 1], torch.tensor(1.0, dtype=torch.float64))
    assert ov[0, 2] == 0 and ov[2, 0] == 0
    torch.testing.assert_close(torch.diagonal(ov), torch.ones(3, dtype=torch.float64))


def test_overlap_of_a_close_up_is_asymmetric_and_the_pair_is_kept():
    K = t64(intrinsics(HW, 100.0))
    wide = look_at(np.zeros(3), np.array([1.0, 0, 0]))
    zoom = wide.copy()
    Kz = K.clone()
    Kz[0, 0] = Kz[1, 1] = 400.0  # 4x focal: sees the central quarter of the wide view
    T = t64(np.stack([wide, zoom]))
    ov = frustum_overlap(T, torch.stack([K, Kz]), HW, depth_range=(1.0, 5.0))
    assert ov[1, 0] == 1.0 and 0.03 < ov[0, 1] < 0.1
    assert covisible_pairs(T, torch.stack([K, Kz]), HW, depth_range=(1.0, 5.0), min_overlap=0.5).as_list() == [(0, 1)]


def test_max_angle_and_occlusion():
    K = t64(intrinsics(HW, 100.0))
    T = [
        look_at(np.zeros(3), np.array([math.cos(a), math.sin(a), 0.0]))
        for a in (0.0, math.radians(20), math.radians(40))
    ]
    T = t64(np.stack(T))
    Ks = K.expand(3, 3, 3)
    sel = covisible_pairs(T, Ks, HW, depth_range=(1.0, 5.0), min_overlap=0.01)
    assert sel.as_list() == [(0, 1), (0, 2), (1, 2)]
    torch.testing.assert_close(sel.axis_angle_deg, torch.tensor([20.0, 40.0, 20.0], dtype=torch.float64))
    assert covisible_pairs(T, Ks, HW, depth_range=(1.0, 5.0), min_overlap=0.01, max_angle_deg=30).as_list() == [
        (0, 1),
        (1, 2),
    ]
    # occlusion: view 1's depth says a wall 0.2 m away hides everything view 0 sees at 3 m
    depth = torch.full((3, *HW), 3.0, dtype=torch.float64)
    depth[1] = 0.2
    o_plain = frustum_overlap(T, Ks, HW, depth_maps=depth)
    o_occ = frustum_overlap(T, Ks, HW, depth_maps=depth, occlusion_rel_tol=0.05)
    assert o_plain[0, 1] > 0.2 and o_occ[0, 1] == 0.0


def test_invalid_depth_is_ignored_and_bad_arguments_raise():
    K = t64(intrinsics(HW, 100.0))
    T = t64(np.stack([look_at(np.zeros(3), np.array([1.0, 0, 0]))] * 2))
    depth = torch.full((2, *HW), 2.0, dtype=torch.float64)
    depth[0, :, : HW[1] // 2] = float("nan")
    ov = frustum_overlap(T, K.expand(2, 3, 3), HW, depth_maps=depth)
    assert ov[0, 1] == 1.0  # the valid half is all seen; NaN samples do not count
    with pytest.raises(BadInputError):
        frustum_overlap(T, K.expand(2, 3, 3), HW, depth_range=(1.0, 2.0), depth_maps=depth)
    with pytest.raises(BadInputError):
        frustum_overlap(T, K.expand(2, 3, 3), HW, depth_range=(2.0, 1.0))
    with pytest.raises(ShapeError):
        frustum_overlap(T, K.expand(3, 3, 3), HW, depth_range=(1.0, 2.0))
    with pytest.raises(ShapeError):
        frustum_overlap(T, K.expand(2, 3, 3), [HW], depth_range=(1.0, 2.0))


def test_pair_selection_recall_arithmetic():
    r = pair_selection_recall([(0, 1), (2, 1)], torch.tensor([[0, 1], [1, 2], [0, 3]]), 4)
    assert r["recall"] == pytest.approx(2 / 3) and r["precision"] == 1.0 and r["fraction"] == pytest.approx(2 / 6)
    assert pair_selection_recall([], [], 3)["recall"] == 1.0


def test_sequential_pairs():
    assert sequential_pairs(5, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
    assert sequential_pairs(3, 10) == all_pairs(3) and sequential_pairs(4, 0) == []


def test_auto_mode_matches_all_pairs_up_to_the_view_count_and_selects_above(trajectory):
    cfg = PairSelectionConfig(all_pairs_max_views=24, window=2, retrieval_k=0)
    small = select_pairs(cfg, 24)
    assert small.mode == "all" and small.pairs == all_pairs(24) and "24 views <= all_pairs_max_views=24" in small.reason
    large = select_pairs(cfg.replace(all_pairs_max_views=23), 24)
    assert large.mode == "sequential+retrieval" and large.pairs == sequential_pairs(24, 2)
    assert large.record(24) == {
        "mode": "sequential+retrieval",
        "reason": "24 views > all_pairs_max_views=23",
        "n_views": 24,
        "n_pairs": 45,
        "n_pairs_all": 276,
    }
    assert select_pairs(cfg.replace(mode="all"), 40).pairs == all_pairs(40)
    with pytest.raises(BadInputError, match="descriptors"):
        select_pairs(PairSelectionConfig(mode="retrieval"), 24)


def test_pair_selection_config_rules():
    with pytest.raises(ConfigError):
        PairSelectionConfig(mode="sequential", window=0)
    with pytest.raises(ConfigError):
        PairSelectionConfig(mode="retrieval", retrieval_k=0)
    with pytest.raises(ConfigError):
        PairSelectionConfig(window=0, retrieval_k=0)
    with pytest.raises(ConfigError):
        PairSelectionConfig(all_pairs_max_views=1)
    assert MatcherConfig.from_dict({"pairs": {"mode": "sequential"}}).pairs.mode == "sequential"


def test_retrieval_finds_overlapping_views_and_closes_the_loop(trajectory):
    """SIFT descriptors of 24 rendered orbit views (96x128): with 2 neighbours per view, retrieval
    kept 28 pairs, all of them truly overlapping (recall 0.58 of the 48), including the loop closures
    (0, 22) and (0, 23) that a sequential window misses; picking 28 pairs at random has precision 0.17."""
    T, Ks, _D, truth = trajectory
    room = BoxRoom(seed=2)
    images = [room.render(Ks[0].numpy(), T[k], HW) for k in range(N)]
    feats = SiftMatcher(MatcherConfig(backend="sift")).extract(images)
    glob = vlad_descriptors([f.descriptors for f in feats])
    assert glob.shape == (N, 32 * 128)
    torch.testing.assert_close(glob.norm(dim=1), torch.ones(N))
    assert torch.equal(glob, vlad_descriptors([f.descriptors for f in feats]))  # seeded vocabulary
    sel = retrieval_pairs(glob, 2)
    r = pair_selection_recall(sel, truth.pairs, N)
    assert r["precision"] >= 0.8 and r["recall"] >= 0.4
    assert {(0, 22), (0, 23), (1, 23)} & set(sel)
    cfg = PairSelectionConfig(mode="sequential+retrieval", window=2, retrieval_k=2)
    both = select_pairs(cfg, N, [f.descriptors for f in feats])
    far = retrieval_pairs(glob, 2, min_gap=3)  # retrieval beside the window ranks only the views outside it
    assert far and all(j - i >= 3 for i, j in far) and set(sequential_pairs(N, 2)) | set(far) == set(both.pairs)


def test_retrieval_edge_cases():
    g = torch.eye(3)
    assert retrieval_pairs(g, 5) == [(0, 1), (0, 2), (1, 2)]  # k is capped at N - 1
    assert retrieval_pairs(g[:1], 3) == []
    assert retrieval_pairs(g, 5, min_gap=2) == [(0, 2)] and retrieval_pairs(g, 1, min_gap=3) == []
    out = vlad_descriptors([torch.zeros(0, 8), torch.randn(5, 8)], n_clusters=4)
    assert out.shape == (2, 32) and torch.all(out[0] == 0)
