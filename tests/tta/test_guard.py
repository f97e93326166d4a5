"""No-regression guard: deterministic whole-pair hold-out and accept/reject on constructed cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfgeom.geometry.camera import invert_pose, pixel_grid, project_points, transform_points, unproject_pixels
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.models.base import VFMOutput
from selfgeom.tta.guard import (
    GuardDecision,
    consensus_decision,
    guard_decision,
    holdout_residuals,
    split_holdout_pairs,
    support_decision,
)
from selfgeom.tta.objectives import MatchPair


def _pairs(n_views: int) -> list[MatchPair]:
    z = torch.zeros(3, 2)
    return [
        MatchPair(i=i, j=j, uv_i=z, uv_j=z, keep=torch.ones(3, dtype=torch.bool))
        for i in range(n_views)
        for j in range(i + 1, n_views)
    ]


def test_split_is_deterministic_whole_pairs_and_sized() -> None:
    pairs = _pairs(5)  # 10 pairs
    train, hold = split_holdout_pairs(pairs[::-1], 0.2, seed=3)
    again = split_holdout_pairs(pairs, 0.2, seed=3)
    key = lambda ps: [(p.i, p.j) for p in ps]
    assert (key(train), key(hold)) == (key(again[0]), key(again[1]))
    assert len(hold) == 2 and len(train) == 8
    assert not set(key(train)) & set(key(hold))
    assert any(key(split_holdout_pairs(pairs, 0.2, seed=s)[1]) != key(hold) for s in range(4, 14))
    assert len(split_holdout_pairs(pairs[:3], 0.2, seed=0)[1]) == 1  # at least one pair
    train2, hold2 = split_holdout_pairs(pairs[:2], 0.5, seed=0)  # below min_pairs=3: nothing held out
    assert hold2 == [] and len(train2) == 2
    assert len(split_holdout_pairs(pairs[:3], 0.9, seed=0)[0]) == 1  # one pair always stays for training


def test_split_can_keep_every_view_supervised() -> None:
    # a chain 0-1-2-3-4 plus a dense block among 5..8: every chain view has one or two pairs
    z = torch.zeros(3, 2)
    links = [(0, 1), (1, 2), (2, 3), (3, 4)] + [(i, j) for i in range(5, 9) for j in range(i + 1, 9)] + [(4, 5)]
    pairs = [MatchPair(i=i, j=j, uv_i=z, uv_j=z, keep=torch.ones(3, dtype=torch.bool)) for i, j in links]
    key = lambda ps: [(p.i, p.j) for p in ps]
    starved_any = False
    for seed in range(40):
        train0, hold0 = split_holdout_pairs(pairs, 0.3, seed=seed)
        train, hold = split_holdout_pairs(pairs, 0.3, seed=seed, min_train_per_view=1)
        degree = {v: sum(v in (p.i, p.j) for p in train) for v in range(9)}
        assert min(degree.values()) >= 1  # no view loses all its training pairs
        assert 1 <= len(hold) <= len(hold0) and not set(key(train)) & set(key(hold))
        assert (0, 1) not in key(hold)  # view 0's only pair
        starved0 = min(sum(v in (p.i, p.j) for p in train0) for v in range(9)) == 0
        starved_any |= starved0
        if not starved0 and len(hold) == len(hold0):  # nothing to protect: the same split as without the rule
            assert key(hold) == key(hold0)
    assert starved_any  # the plain split does starve a view on some seeds (what the option prevents)
    # 0 (the default) is the plain split
    assert key(split_holdout_pairs(pairs, 0.3, seed=5, min_train_per_view=0)[1]) == key(
        split_holdout_pairs(pairs, 0.3, seed=5)[1]
    )


def _scene(seed: int = 0) -> tuple[VFMOutput, list[MatchPair]]:
    """Three cameras looking at a plane 4 m away; exact matches from depth."""
    g = torch.Generator().manual_seed(seed)
    h, w, n = 24, 32, 3
    K = torch.tensor([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3)
    cams = []
    for v in range(n):
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = axis_angle_to_rotmat(torch.tensor([0.0, 0.08 * v, 0.0], dtype=torch.float64))
        T[:3, 3] = torch.tensor([-0.3 * v, 0.02 * v, 0.0], dtype=torch.float64)
        cams.append(T)
    cam = torch.stack(cams)
    # depth of a fronto-parallel (world) plane z = 4
    uv = pixel_grid(h, w, dtype=torch.float64).reshape(-1, 2)
    depth = []
    for v in range(n):
        ray = unproject_pixels(uv, torch.ones(uv.shape[0], dtype=torch.float64), K[v])
        R, t = invert_pose(cam[v])[:3, :3], invert_pose(cam[v])[:3, 3]
        d = (4.0 - t[2]) / (ray @ R.T)[:, 2]
        depth.append(d.reshape(h, w))
    depth = torch.stack(depth)
    pred = VFMOutput(cam_from_world=cam, K=K.clone(), depth=depth, depth_conf=torch.ones_like(depth))
    pairs = []
    for i in range(n):
        for j in range(i + 1, n):
            idx = torch.randperm(h * w, generator=g)[:40]
            uv_j = uv[idx] + 0.0
            pts = unproject_pixels(uv_j, depth[j].reshape(-1)[idx], K[j])
            uv_i, _ = project_points(transform_points(cam[i] @ invert_pose(cam[j]), pts), K[i])
            inside = (uv_i[:, 0] > 0) & (uv_i[:, 0] < w - 1) & (uv_i[:, 1] > 0) & (uv_i[:, 1] < h - 1)
            pairs.append(
                MatchPair(
                    i=i, j=j, uv_i=uv_i[inside], uv_j=uv_j[inside], keep=torch.ones(int(inside.sum()), dtype=torch.bool)
                )
            )
    return pred, pairs


def _perturbed(pred: VFMOutput, angle_rad: float, depth_scale: float) -> VFMOutput:
    cam = pred.cam_from_world.clone()
    dR = axis_angle_to_rotmat(torch.tensor([angle_rad, 0.0, 0.0], dtype=torch.float64))
    cam[1:, :3, :3] = dR @ cam[1:, :3, :3]
    depth = pred.depth.clone()
    depth[1:] = depth[1:] * depth_scale
    return VFMOutput(cam_from_world=cam, K=pred.K, depth=depth, depth_conf=pred.depth_conf)


def test_residuals_vanish_at_exact_cameras() -> None:
    pred, pairs = _scene()
    mvc, ec = holdout_residuals(pairs, pred)
    assert mvc.numel() > 50 and float(mvc.max()) < 1e-6 and float(ec.max()) < 1e-4


def test_guard_accepts_better_rejects_worse_and_equal() -> None:
    exact, pairs = _scene()
    bad = _perturbed(exact, 0.02, 1.1)
    better = guard_decision(pairs, baseline=bad, adapted=exact)
    assert better.accepted and better.mvc_adapted < better.mvc_base and better.ec_adapted < better.ec_base
    assert better.n_pairs == 3 and better.n_matches > 50
    worse = guard_decision(pairs, baseline=exact, adapted=bad)
    assert not worse.accepted and "worse" in worse.reason
    same = guard_decision(pairs, baseline=bad, adapted=bad)
    assert not same.accepted and "did not improve" in same.reason and same.rule == "combined"
    assert "no held-out median improved" in guard_decision(pairs, baseline=bad, adapted=bad, rule="both").reason
    # depth-only regression: EC (depth-free) is unchanged, MVC worse -> reject under both rules
    for rule in ("combined", "both"):
        depth_only = guard_decision(pairs, baseline=exact, adapted=_perturbed(exact, 0.0, 1.2), rule=rule)
        assert not depth_only.accepted and depth_only.ec_adapted == pytest.approx(depth_only.ec_base)
        assert "MVC" in depth_only.reason
        # depth-only improvement with EC equal: accepted (strictly better on one, not worse on the other)
        assert guard_decision(pairs, baseline=_perturbed(exact, 0.0, 1.2), adapted=exact, rule=rule).accepted


def test_combined_rule_trades_a_large_gain_against_a_small_loss() -> None:
    """Depth much better, cameras slightly worse: ``combined`` accepts (its sqrt(MVC * EC) drops),
    ``both`` rejects (EC rose); the reverse trade (depth much worse) is rejected by both."""
    exact, pairs = _scene()
    base = _perturbed(exact, 0.004, 1.3)
    adapted = _perturbed(exact, 0.005, 1.0)
    combined = guard_decision(pairs, baseline=base, adapted=adapted)
    assert combined.ec_adapted > combined.ec_base and combined.mvc_adapted < combined.mvc_base
    c = (combined.mvc_base * combined.ec_base) ** 0.5, (combined.mvc_adapted * combined.ec_adapted) ** 0.5
    assert combined.accepted == (c[1] < c[0]) and combined.accepted, c
    assert not guard_decision(pairs, baseline=base, adapted=adapted, rule="both").accepted
    assert not guard_decision(pairs, baseline=adapted, adapted=base).accepted


def test_guard_without_matches_rejects() -> None:
    exact, _ = _scene()
    d = guard_decision([], baseline=exact, adapted=exact)
    assert not d.accepted and d.n_matches == 0


def _rotated(cam: torch.Tensor, angles_rad: torch.Tensor) -> torch.Tensor:
    """``cam`` with view ``v`` rotated by ``angles_rad[v]`` about its y axis (view 0 unchanged)."""
    out = cam.clone()
    for v, a in enumerate(angles_rad.tolist()):
        out[v, :3, :3] = axis_angle_to_rotmat(torch.tensor([0.0, a, 0.0], dtype=torch.float64)) @ out[v, :3, :3]
    return out


def _far_and_near(seed: int) -> tuple[VFMOutput, VFMOutput, VFMOutput]:
    """The exact scene and two models of it: views turned by up to 0.5 rad (far) and 0.05 rad (near)."""
    exact, _ = _scene()
    n = exact.cam_from_world.shape[0]
    g = torch.Generator().manual_seed(seed)
    models = []
    for scale in (0.5, 0.05):
        cam = _rotated(exact.cam_from_world, torch.rand(n, generator=g, dtype=torch.float64) * scale)
        models.append(VFMOutput(cam_from_world=cam, K=exact.K, depth=exact.depth, depth_conf=exact.depth_conf))
    return exact, models[0], models[1]


def test_consensus_keeps_the_model_closer_to_agreeing_adjustments_and_abstains_otherwise() -> None:
    """Both adjustments at the exact cameras: the model nearer to them is kept, in either order, and
    an equal one is rejected; adjustments that disagree (one wrong by tens of degrees) decide nothing."""
    exact, far, near = _far_and_near(0)
    n = exact.cam_from_world.shape[0]
    ref = exact.cam_from_world.numpy()
    idx = np.arange(n)
    better = consensus_decision(ref, ref, idx, far, near, min_consensus=0.9)
    assert better is not None and better.accepted and better.signal == "consensus"
    assert better.consensus_auc == pytest.approx(1.0) and better.ref_auc_adapted > better.ref_auc_base
    assert better.ref_registered == n and "bundle adjustments" in better.reason
    worse = consensus_decision(ref, ref, idx, near, far, min_consensus=0.9)
    assert worse is not None and not worse.accepted
    assert not consensus_decision(ref, ref, idx, near, near, min_consensus=0.9).accepted  # tie
    disagree = _rotated(exact.cam_from_world, torch.linspace(0.0, 1.2, n, dtype=torch.float64)).numpy()
    assert consensus_decision(ref, disagree, idx, far, near, min_consensus=0.9) is None
    # a subset of the views: the models are compared on those views only
    sub = np.array([0, 2])
    part = consensus_decision(ref[sub], ref[sub], sub, far, near, min_consensus=0.9)
    assert part is not None and part.ref_registered == 2


def test_support_keeps_the_model_nearer_the_better_supported_adjustment() -> None:
    """The reference is the adjustment that kept more observations, whichever start it came from: an
    adjustment from the baseline's cameras can still end nearer the adapted model (measured on the
    sample scene with a camera-head sg-tiny), so the verdict compares poses, not counts."""
    exact, far, near = _far_and_near(1)
    n = exact.cam_from_world.shape[0]
    held = GuardDecision(False, 2.0, 3.0, 1.0, 1.5, "held-out", 2, 40)
    ref, idx = exact.cam_from_world.numpy(), np.arange(n)
    counts = {"observations_base": 916, "observations_adapted": 776}
    kept = support_decision(ref, idx, far, near, holdout=held, **counts)
    assert kept.accepted and kept.signal == "support" and kept.ref_auc_adapted > kept.ref_auc_base
    assert "from the baseline cameras" in kept.reason and "916 from the baseline's, 776" in kept.reason
    assert (kept.ba_observations_base, kept.ba_observations_adapted, kept.ref_registered) == (916, 776, n)
    assert (kept.mvc_base, kept.n_matches) == (2.0, 40)  # the held-out medians stay on the record
    assert not support_decision(ref, idx, near, far, **counts).accepted
    assert not support_decision(ref, idx, near, near, **counts).accepted  # tie
    sub = np.array([0, 2])  # the views that adjustment refined only
    assert support_decision(ref[sub], sub, far, near, **counts).ref_registered == 2
    more_adapted = {"observations_base": 776, "observations_adapted": 916}
    assert "from the adapted cameras" in support_decision(ref, idx, far, near, **more_adapted).reason
