"""The recipe options beyond the paper: all-pair supervision, a guard hold-out that spares the
trained pairs, re-estimated Huber deltas, best-state selection on one fixed batch, and the
free-parameter bound of the objective.

Mechanics use the ``micro`` sg-tiny (random init) on the 4-view synthetic scene of test_loop.
"""

from __future__ import annotations

import math

import pytest
import torch

from selfgeom.errors import ConfigError
from selfgeom.eval.pose import evaluate_poses
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.models.base import VFMOutput
from selfgeom.tta.bound import (
    FreeParameterConfig,
    FreeParameters,
    best_of_starts,
    match_consistency_px,
    optimise_free_parameters,
)
from selfgeom.tta.guard import reference_decision, split_holdout_pairs
from selfgeom.tta.loop import _batch, consistency_metric
from selfgeom.tta.objectives import SelfGeometry, TTAContext
from selfgeom.tta.robust import huber_delta
from tests.tta.test_loop import _config, _micro, _run, _scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _gt_output(synth) -> VFMOutput:
    n = len(synth.views)
    depth = torch.stack([v.depth_m for v in synth.views]).float()
    return VFMOutput(
        cam_from_world=synth.cam_from_world.float(),
        K=synth.K.float().expand(n, 3, 3).clone(),
        depth=depth.clamp_min(1e-3),
        depth_conf=torch.full_like(depth, 2.0),
    )


def test_all_pairs_batch_has_every_training_pair_in_both_orientations(synth) -> None:
    sc, _ = _scene(synth)
    adapter = _micro()
    inputs = adapter.preprocess([v.rgb.numpy() for v in synth.views])
    pair_map = {(p.i, p.j): p for p in sc.pairs if (p.i, p.j) != (1, 3)}
    views = [2, 0, 1, 3]
    target_only = _batch(sc, inputs, pair_map, views, 0, "target")
    assert sorted((p.tgt, p.src) for p in target_only.pairs) == [(0, 1), (0, 2), (0, 3)]
    every = _batch(sc, inputs, pair_map, views, 0, "all_pairs")
    local = {v: k for k, v in enumerate(views)}
    expected = {(local[i], local[j]) for i, j in pair_map} | {(local[j], local[i]) for i, j in pair_map}
    assert {(p.tgt, p.src) for p in every.pairs} == expected and len(every.pairs) == 2 * len(pair_map)
    for p in every.pairs:  # each orientation carries the pair's matches with its own target first
        pair = pair_map[(min(views[p.tgt], views[p.src]), max(views[p.tgt], views[p.src]))]
        first = pair.uv_i if views[p.tgt] == pair.i else pair.uv_j
        assert torch.equal(p.uv_tgt, first)


def test_holdout_never_takes_a_pair_of_the_protected_view(synth) -> None:
    sc, _ = _scene(synth)
    for seed in range(8):
        train, hold = split_holdout_pairs(list(sc.pairs), 0.4, seed, protected_view=1)
        assert hold and all(1 not in (p.i, p.j) for p in hold)
        assert {(p.i, p.j) for p in train} | {(p.i, p.j) for p in hold} == {(p.i, p.j) for p in sc.pairs}
    # unprotected: the seeded split of all pairs is unchanged by the new argument
    a = split_holdout_pairs(list(sc.pairs), 0.2, 3)
    b = split_holdout_pairs(list(sc.pairs), 0.2, 3, protected_view=None)
    assert [(p.i, p.j) for p in a[1]] == [(p.i, p.j) for p in b[1]]


def test_target_supervision_protects_the_target_in_the_loop(synth) -> None:
    res, _ = _run(synth, _config(guard={"enabled": True, "holdout_fraction": 0.3}))
    assert res.holdout_pairs and all(res.target not in p for p in res.holdout_pairs)


def test_reestimated_deltas_follow_the_current_residuals(synth) -> None:
    sc, _ = _scene(synth)
    adapter = _micro()
    inputs = adapter.preprocess([v.rgb.numpy() for v in synth.views])
    with torch.no_grad():
        out = adapter(inputs)
    cfg = _config(losses={"min_matches": 4, "delta_mode": "reestimate"})
    obj = SelfGeometry(cfg)
    ctx = TTAContext(
        adapter=adapter, inputs=inputs, scene=sc, config=cfg, baseline=out, params=[], train_pairs=sc.pairs, target=0
    )
    obj.setup(ctx)
    assert obj.delta_mvc is None and obj.delta_ec is None  # nothing fixed from the baseline
    batch = _batch(sc, inputs, {(p.i, p.j): p for p in sc.pairs}, [0, 1, 2, 3], 0, "target")
    terms = obj.losses(ctx, batch, out)
    from selfgeom.tta.losses import ec_residuals_px

    pairs = batch.pairs
    r = torch.cat(
        [
            ec_residuals_px(
                p.uv_tgt[None], p.uv_src[None], out.K[0][None], out.cam_from_world[0][None],
                out.K[p.src][None], out.cam_from_world[p.src][None],
            )[0][0]
            for p in pairs
        ]
    )  # fmt: skip
    assert terms.logs["delta_ec"] == pytest.approx(float(huber_delta(r, drop_top=0.1)), rel=1e-5)
    # the fixed mode keeps the baseline's delta whatever the prediction
    fixed = SelfGeometry(_config())
    fixed.setup(ctx)
    assert fixed.losses(ctx, batch, out).logs["delta_ec"] == pytest.approx(float(fixed.delta_ec))


def test_fixed_batch_selection_keeps_the_best_scored_state(synth) -> None:
    cfg = _config(select="fixed_batch", select_every=2, optim={"iterations": 5, "lr": 3e-3})
    res, adapter = _run(synth, cfg)
    scored = [r["select_metric"] for r in res.history]
    assert all(math.isfinite(m) for m in scored[::2]) and all(math.isnan(m) for m in scored[1::2])
    assert res.best_metric <= min(scored[::2])
    # the module holds the best state, and scoring it on the fixed batch again gives its metric
    sc, images = _scene(synth)
    inputs = adapter.preprocess(images)
    views = [res.target, *(v for v in range(4) if v != res.target)]
    fixed = _batch(sc, inputs, {(p.i, p.j): p for p in sc.pairs}, views, -1, "all_pairs")
    assert consistency_metric(adapter, fixed) == pytest.approx(res.best_metric, rel=1e-6)


def test_free_parameter_bound_recovers_perturbed_cameras(synth) -> None:
    """Exact GT matches, GT depth and perturbed poses / focals: L-BFGS on the objective brings the
    poses back (relative rotation errors shrink several-fold)."""
    sc, _ = _scene(synth)
    gt = _gt_output(synth)
    gen = torch.Generator().manual_seed(0)
    n = gt.n_views
    omega = 0.05 * torch.randn(n, 3, generator=gen)
    omega[0] = 0
    noisy = gt.cam_from_world.clone()
    noisy[:, :3, :3] = axis_angle_to_rotmat(omega) @ noisy[:, :3, :3]
    K = gt.K.clone()
    K[:, :2, :2] *= 1.0 + 0.1 * torch.rand(n, 1, 1, generator=gen)
    start = VFMOutput(cam_from_world=noisy, K=K, depth=gt.depth, depth_conf=gt.depth_conf)
    adapter = _micro()
    inputs = adapter.preprocess([v.rgb.numpy() for v in synth.views])
    tta = _config(losses={"use_pc": False, "use_eds": False, "use_bdc": False, "min_matches": 4})
    res = optimise_free_parameters(inputs, sc, start, tta, FreeParameterConfig(steps=60, optimise_depth=False))
    before = evaluate_poses(start.cam_from_world.double(), gt.cam_from_world.double()).errors.rotation_deg
    after = evaluate_poses(res.prediction.cam_from_world.double(), gt.cam_from_world.double()).errors.rotation_deg
    assert float(after.mean()) < 0.3 * float(before.mean())
    assert res.metric_end < res.metric_start
    focal_err = (res.prediction.K[:, 0, 0] / gt.K[:, 0, 0] - 1).abs().max()
    assert float(focal_err) < 0.03


def test_free_parameter_bound_reestimates_deltas_per_round(synth) -> None:
    """With ``delta_mode="reestimate"`` L-BFGS holds the Huber deltas fixed within a round and takes
    them from the current prediction at each round's start: they shrink as the poses recover."""
    sc, _ = _scene(synth)
    gt = _gt_output(synth)
    noisy = gt.cam_from_world.clone()
    noisy[1:, :3, :3] = axis_angle_to_rotmat(torch.tensor([0.0, 0.08, 0.0])) @ noisy[1:, :3, :3]
    start = VFMOutput(cam_from_world=noisy, K=gt.K, depth=gt.depth, depth_conf=gt.depth_conf)
    inputs = _micro().preprocess([v.rgb.numpy() for v in synth.views])
    tta = _config(
        losses={"use_pc": False, "use_eds": False, "use_bdc": False, "min_matches": 4, "delta_mode": "reestimate"}
    )
    res = optimise_free_parameters(
        inputs, sc, start, tta, FreeParameterConfig(steps=60, rounds=3, optimise_depth=False)
    )
    per_round: dict[int, set[float]] = {}
    for h in res.history:
        per_round.setdefault(h["round"], set()).add(h["delta_ec"])
    assert sorted(per_round) == [0, 1, 2] and all(len(d) == 1 for d in per_round.values())  # fixed within a round
    deltas = [next(iter(per_round[r])) for r in range(3)]
    assert deltas[-1] < 0.5 * deltas[0]
    assert res.metric_end < res.metric_start
    err = evaluate_poses(res.prediction.cam_from_world.double(), gt.cam_from_world.double()).errors.rotation_deg
    assert float(err.max()) < 1.0
    with pytest.raises(ConfigError):
        FreeParameterConfig(steps=2, rounds=3)


def test_best_of_starts_keeps_the_start_the_matches_prefer(synth) -> None:
    """A baseline far off (rotations of ~35 deg) and a start near GT: the refined near-GT start is
    kept by the matches' consistency, without GT, and stays near GT; the terms' baseline is the far one."""
    sc, _ = _scene(synth)
    gt = _gt_output(synth)
    far = gt.cam_from_world.clone()
    far[1:, :3, :3] = axis_angle_to_rotmat(torch.tensor([0.0, 0.6, 0.0])) @ far[1:, :3, :3]
    baseline = VFMOutput(cam_from_world=far, K=gt.K, depth=gt.depth, depth_conf=gt.depth_conf)
    near = gt.cam_from_world.clone()
    near[1:, :3, :3] = axis_angle_to_rotmat(torch.tensor([0.02, 0.0, 0.0])) @ near[1:, :3, :3]
    adapted = VFMOutput(cam_from_world=near, K=gt.K, depth=gt.depth, depth_conf=gt.depth_conf)
    pairs = [p for p in sc.pairs if bool(p.keep.any())]
    assert match_consistency_px(pairs, adapted) < match_consistency_px(pairs, baseline)
    inputs = _micro().preprocess([v.rgb.numpy() for v in synth.views])
    tta = _config(losses={"use_pc": False, "use_eds": False, "use_bdc": False, "min_matches": 4})
    cfg = FreeParameterConfig(steps=20, optimise_depth=False)
    res = best_of_starts(inputs, sc, baseline, tta, cfg, {"baseline": baseline, "adapted": adapted})
    assert res.chosen == "adapted" and set(res.results) == {"baseline", "adapted"}
    assert res.consistency_px["adapted"] < res.consistency_px["baseline"]
    err = evaluate_poses(res.best.prediction.cam_from_world.double(), gt.cam_from_world.double()).errors.rotation_deg
    assert float(err.max()) < 2.0


def test_free_parameters_start_at_the_baseline(synth) -> None:
    gt = _gt_output(synth)
    out = FreeParameters(gt)()
    for name in ("cam_from_world", "K", "depth", "depth_conf"):
        assert torch.allclose(getattr(out, name), getattr(gt, name), atol=1e-6), name


def test_reference_decision_prefers_the_poses_closer_to_the_reference(synth) -> None:
    gt = _gt_output(synth)
    ref = gt.cam_from_world.double().numpy()
    idx = torch.arange(gt.n_views).numpy()
    bad = gt.cam_from_world.clone()
    bad[1:, :3, :3] = axis_angle_to_rotmat(torch.tensor([0.0, 0.6, 0.0])) @ bad[1:, :3, :3]
    worse = VFMOutput(cam_from_world=bad, K=gt.K, depth=gt.depth, depth_conf=gt.depth_conf)
    take = reference_decision(ref, idx, worse, gt)
    assert take.accepted and take.signal == "reference" and take.ref_auc_adapted > take.ref_auc_base
    keep = reference_decision(ref, idx, gt, worse)
    assert not keep.accepted and "COLMAP reference" in keep.reason
    assert not reference_decision(ref, idx, gt, gt).accepted  # a tie keeps the baseline
