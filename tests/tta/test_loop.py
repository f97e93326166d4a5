"""The TTA loop: zero-init LoRA equivalence, determinism, history columns, skips and stops, best-state
bookkeeping, in-process resume, and the chunked all-view forward.

Mechanics use the few-thousand-parameter ``micro`` sg-tiny (random init) on a 4-view synthetic scene
with GT correspondences; the equivalence tests use the shipped sg-tiny weights.
"""

from __future__ import annotations

import math

import pytest
import torch

import selfgeom.tta.objectives as objectives_module
from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene
from selfgeom.datasets.synthetic.correspondences import gt_correspondences
from selfgeom.eval.pose import evaluate_poses
from selfgeom.geometry.so3 import geodesic_angle_rad
from selfgeom.models.base import ModelInput, VFMAdapter, VFMOutput
from selfgeom.models.lora import LoRAConfig, inject_lora
from selfgeom.models.registry import get_adapter
from selfgeom.models.sg_tiny.adapter import SGTinyAdapter
from selfgeom.models.sg_tiny.model import SGTinyConfig
from selfgeom.schemas.artifacts import HISTORY_SCHEMA
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.loop import LOOP_COLUMNS, FileCheckpoint, predict_all_views, run_tta
from selfgeom.tta.objectives import MatchPair, SelfGeometry, TTAScene
from tests.tta.crash import CheckpointCrash, crashing_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _scene(synth, pairs=None) -> tuple[TTAScene, list]:
    images = [v.rgb.numpy() for v in synth.views]
    if pairs is None:
        pairs = []
        for i, j in [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3), (0, 3)]:
            c = gt_correspondences(synth, i, j, max_points=300, seed=i * 10 + j)
            pairs.append(
                MatchPair(
                    i=i,
                    j=j,
                    uv_i=c.uv_i_px.float(),
                    uv_j=c.uv_j_px.float(),
                    keep=torch.ones(c.uv_i_px.shape[0], dtype=torch.bool),
                )
            )
    unit = torch.stack([v.rgb.permute(2, 0, 1).float() / 255.0 for v in synth.views])
    names = tuple(f"v{k}" for k in range(len(images)))
    return TTAScene(scene="s", view_names=names, pairs=tuple(pairs), images=unit, target=None), images


def _micro() -> SGTinyAdapter:
    return SGTinyAdapter(SGTinyConfig.preset("micro"), random_init=True, seed=3)


def _config(**over) -> TTAConfig:
    base = {
        "lora": {"r": 4, "alpha": 4.0},
        "optim": {"iterations": 4, "lr": 1e-3},
        "checkpoint_every": 2,
        "guard": {"enabled": False},
        "losses": {"min_matches": 4},
        "refilter": False,
    }
    return TTAConfig.preset("paper", **{**base, **over})


def _run(synth, config, checkpoint=None, adapter=None, scene=None):
    adapter = adapter or _micro()
    sc, images = _scene(synth) if scene is None else (scene, [v.rgb.numpy() for v in synth.views])
    inputs = adapter.preprocess(images)
    with torch.no_grad():
        base = adapter(inputs)
    return run_tta(adapter, inputs, sc, config, baseline=base, checkpoint=checkpoint), adapter


def _rows(history):
    return [{k: v for k, v in r.items() if k != "time_s"} for r in history]


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _same_rows(h1, h2) -> None:
    assert len(h1) == len(h2)
    for r1, r2 in zip(_rows(h1), _rows(h2), strict=True):
        assert r1.keys() == r2.keys()
        bad = [k for k in r1 if not _same(r1[k], r2[k])]
        assert not bad, (bad, r1, r2)


def test_zero_init_lora_reproduces_the_baseline_exactly(synth) -> None:
    adapter = get_adapter("sg-tiny")
    inputs = adapter.preprocess([v.rgb.numpy() for v in synth.views])
    with torch.no_grad():
        before = adapter(inputs)
        inject_lora(adapter.module, adapter.qkv_target_regex, LoRAConfig())
        assert all(
            float(p.detach().abs().max()) == 0.0 for n, p in adapter.module.named_parameters() if ".lora_B." in n
        )
        after_eval = adapter(inputs)
        adapter.module.train()  # LoRA dropout active: B = 0 still adds exactly nothing
        after_train = adapter(inputs)
        adapter.module.eval()
    for name in ("cam_from_world", "K", "depth", "depth_conf"):
        assert torch.equal(getattr(before, name), getattr(after_eval, name)), name
        assert torch.equal(getattr(before, name), getattr(after_train, name)), name


def test_history_columns_determinism_and_best_state(synth) -> None:
    r1, a1 = _run(synth, _config())
    r2, _ = _run(synth, _config())
    cols = set(LOOP_COLUMNS) | set(SelfGeometry(_config()).history_columns())
    assert cols | {"terms"} == set(HISTORY_SCHEMA.names)  # terms: peer objectives' own loss terms
    assert all(set(r) == cols for r in r1.history) and len(r1.history) == 4
    _same_rows(r1.history, r2.history)
    assert r1.lora_state.keys() == r2.lora_state.keys()
    assert all(torch.equal(r1.lora_state[k], r2.lora_state[k]) for k in r1.lora_state)
    # the module holds the best state; the best row is the argmin of the metric of unskipped rows
    named = dict(a1.module.named_parameters())
    assert all(torch.equal(named[k], v) for k, v in r1.lora_state.items())
    ok = [r for r in r1.history if r["skipped"] is None]
    assert ok, [r["skipped"] for r in r1.history]
    best = min(ok, key=lambda r: r["metric"])
    assert r1.best_iteration == best["iteration"] and best["is_best"]
    assert r1.best_metric == best["metric"]
    assert all(r["target_view"] == r1.target for r in r1.history)
    assert r1.stop_reason is None and r1.holdout_pairs == [] and "disabled" in r1.guard_note
    # the best state is the one *before* that iteration's step: iteration 0 measures the zero LoRA
    if r1.best_iteration == 0:
        assert all(float(v.abs().max()) == 0.0 for k, v in r1.lora_state.items() if ".lora_B." in k)
    else:
        assert any(float(v.abs().max()) > 0.0 for k, v in r1.lora_state.items() if ".lora_B." in k)
    # the learning rate follows the schedule and DWA weights are 1 for the first two rows
    assert [r["w_mvc"] for r in r1.history[:2]] == [1.0, 1.0]
    assert r1.history[0]["lr"] == pytest.approx(1e-3 / math.ceil(0.05 * 4))


def test_different_seed_changes_the_run(synth) -> None:
    r1, _ = _run(synth, _config())
    r2, _ = _run(synth, _config(seed=1))
    assert any(not torch.equal(r1.lora_state[k], r2.lora_state[k]) for k in r1.lora_state) or [
        r["metric"] for r in r1.history
    ] != [r["metric"] for r in r2.history]


def test_nan_loss_skips_every_step_and_keeps_the_baseline(synth, monkeypatch) -> None:
    real = objectives_module.edge_aware_smoothness
    monkeypatch.setattr(objectives_module, "edge_aware_smoothness", lambda d, i: real(d, i) * float("nan"))
    res, adapter = _run(synth, _config())
    assert [r["skipped"] for r in res.history] == ["non-finite loss eds"] * 4
    assert res.stop_reason is not None and "all 4 iterations skipped" in res.stop_reason
    assert res.best_iteration is None
    assert all(float(v.abs().max()) == 0.0 for k, v in res.lora_state.items() if ".lora_B." in k)
    assert all(float(p.detach().abs().max()) == 0.0 for n, p in adapter.module.named_parameters() if ".lora_B." in n)


def test_no_pairs_stops_and_too_few_matches_skips(synth) -> None:
    sc, _ = _scene(synth, pairs=[])
    res, _ = _run(synth, _config(), scene=sc)
    assert res.stop_reason == "no usable training pairs" and res.history == [] and res.best_iteration is None
    assert all(float(v.abs().max()) == 0.0 for k, v in res.lora_state.items() if ".lora_B." in k)
    res, _ = _run(synth, _config(losses={"min_matches": 10**6}))
    assert all(r["skipped"].startswith("too few matches") for r in res.history)
    assert res.stop_reason is not None


def test_guard_split_never_trains_on_holdout(synth) -> None:
    import json

    sc, _ = _scene(synth)
    res, _ = _run(synth, _config(guard={"enabled": True, "holdout_fraction": 0.2}))
    assert len(res.holdout_pairs) == 1 and len(res.train_pairs) == 5
    held = set(res.holdout_pairs)
    assert not held & set(res.train_pairs)
    kept = {(p.i, p.j): int(p.keep.sum()) for p in sc.pairs}
    for r in res.history:  # without re-filtering a row uses exactly the kept matches of its training pairs
        views = json.loads(r["views"])
        pairs = [(min(views[0], v), max(views[0], v)) for v in views[1:]]
        assert r["n_matches"] == sum(kept[p] for p in pairs if p not in held)


def test_guard_split_keeps_views_supervised_when_asked(synth) -> None:
    # the synthetic scene: 4 views, all 6 pairs usable (3 per view); the paper preset protects the target's
    # pairs, so the hold-out draws from the 3 among the other views: at 0.9 all 3 without the rule, which
    # leaves those views one (target) pair each; with the rule only one
    plain, _ = _run(synth, _config(guard={"enabled": True, "holdout_fraction": 0.9}))
    res, _ = _run(synth, _config(guard={"enabled": True, "holdout_fraction": 0.9, "min_train_pairs_per_view": 2}))
    assert len(plain.holdout_pairs) == 3 and min(sum(v in p for p in plain.train_pairs) for v in range(4)) == 1
    assert len(res.holdout_pairs) == 1 and len(res.holdout_pairs) + len(res.train_pairs) == 6
    assert all(sum(v in p for p in res.train_pairs) >= 2 for v in range(4))
    none, _ = _run(synth, _config(guard={"enabled": True, "min_train_pairs_per_view": 3}))
    assert none.holdout_pairs == [] and len(none.train_pairs) == 6 and "guard disabled" in none.guard_note


def test_in_process_resume_equals_uninterrupted(synth, tmp_path, monkeypatch) -> None:
    full, _ = _run(synth, _config())

    with pytest.raises(CheckpointCrash):
        _run(synth, _config(), checkpoint=crashing_checkpoint(tmp_path, monkeypatch))
    assert (tmp_path / "checkpoint.json").is_file() and len(list(tmp_path.glob("checkpoint-*.safetensors"))) == 1
    resumed, _ = _run(synth, _config(), checkpoint=FileCheckpoint(tmp_path))
    _same_rows(full.history, resumed.history)
    assert all(torch.equal(full.lora_state[k], resumed.lora_state[k]) for k in full.lora_state)


def test_gd_modes_change_the_update(synth) -> None:
    g = torch.Generator().manual_seed(0)
    g_mvc, g_ec = torch.randn(50, generator=g), torch.randn(50, generator=g)
    w = dict.fromkeys(("mvc", "ec", "pc", "eds", "bdc"), 1.0)
    paper = SelfGeometry(_config())
    total, logs = paper.combine({"mvc": g_mvc, "ec": g_ec, "aux": torch.zeros(50)}, w)
    assert float(torch.dot(total - g_ec, g_ec)) == pytest.approx(0.0, abs=1e-4)  # MVC part orthogonal to EC
    assert logs["grad_cos"] == pytest.approx(float(torch.nn.functional.cosine_similarity(g_mvc, g_ec, dim=0)))
    plain, _ = SelfGeometry(_config(gd="none")).combine({"mvc": g_mvc, "ec": g_ec, "aux": torch.ones(50)}, w)
    assert torch.allclose(plain, g_mvc + g_ec + 1.0)
    # gd_scope="mvc_aux": the auxiliary gradient is projected together with MVC
    joint = SelfGeometry(_config(gd_scope="mvc_aux"))
    total, _ = joint.combine({"mvc_aux": g_mvc + 1.0, "ec": g_ec}, w)
    assert float(torch.dot(total - g_ec, g_ec)) == pytest.approx(0.0, abs=1e-4)
    one = torch.ones((), requires_grad=True)
    terms = objectives_module.LossTerms(values={k: one * (i + 1) for i, k in enumerate(w)}, logs={}, n_matches=1)
    assert set(joint.gradient_losses(terms, w)) == {"ec", "mvc_aux"}
    assert float(joint.gradient_losses(terms, w)["mvc_aux"].detach()) == 1 + 3 + 4 + 5
    assert set(paper.gradient_losses(terms, w)) == {"mvc", "ec", "aux"}


class _SetIndependent(VFMAdapter):
    """Each view's output depends on its own image only; world = view 0, scale = view 0's median depth."""

    name = "fake"
    reference_view_is_first = True
    qkv_target_regex = "^lin$"

    def __init__(self) -> None:
        self._m = torch.nn.Module()
        self._m.lin = torch.nn.Linear(1, 1)

    @property
    def module(self):
        return self._m

    def load_weights(self, path):  # pragma: no cover - never loaded
        raise NotImplementedError

    def forward(self, inputs: ModelInput) -> VFMOutput:
        im = inputs.images[0]
        n, _, h, w = im.shape
        depth_abs = 1.0 + im.mean(1)  # (N, h, w) "metric" depth
        a = im.mean((1, 2, 3)) * 3.0  # per-view yaw
        T = torch.eye(4).repeat(n, 1, 1)
        T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = a.cos(), a.sin(), -a.sin(), a.cos()
        T[:, :3, 3] = torch.stack([a, a * 0.5, -a], -1)
        rel = T @ torch.linalg.inv(T[0])  # world = view 0
        s = 1.0 / depth_abs[0].median()
        rel[:, :3, 3] *= s
        K = torch.tensor([[50.0, 0, (w - 1) / 2], [0, 50.0, (h - 1) / 2], [0, 0, 1]]).expand(n, 3, 3)
        return VFMOutput(cam_from_world=rel, K=K.clone(), depth=depth_abs * s, depth_conf=torch.ones_like(depth_abs))


def test_chunked_forward_is_exact_for_a_set_independent_model(synth) -> None:
    fake = _SetIndependent()
    images = torch.rand(1, 7, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    inputs = ModelInput(images=images, original_hw=((16, 16),) * 7, input_hw=(16, 16))
    full = predict_all_views(fake, inputs, chunk_size=8)
    for chunk in (2, 3, 4):
        part = predict_all_views(fake, inputs, chunk_size=chunk)
        for name in ("cam_from_world", "K", "depth", "depth_conf"):
            assert torch.allclose(getattr(full, name), getattr(part, name), atol=1e-5), (chunk, name)


def test_chunked_forward_for_sg_tiny_agrees_where_the_chunks_share_views() -> None:
    """sg-tiny solves its cameras over a spanning tree of the views it is given, so a chunk
    ``[0] + group`` can only place its views through view 0 and each other: a set-dependent model.
    Measured with the shipped weights (fifth release) on the first 5 views of a 24-view orbit:
    one forward gives AUC@30 0.54; with chunks of 3 the first chunk ``[0, 1, 2]`` agrees with it
    within 2.0 deg and 0.8 % in depth, while the views of the later chunk, cut off from their
    neighbours, move by 7-10 deg (AUC@30 0.47). Chunks of 2 place every view straight from view 0
    (0.36 with this release; with the fourth, 0.44 beat the tree's 0.34), so the test makes no
    claim about which is better. The bounds are 2x (rotation) and 3x (depth) the measured first-chunk agreement (the
    fourth release: 1.0 deg, 1.0 %); the default ``chunk_size`` (64) keeps every benchmark and demo
    scene in one forward."""
    cfg = SyntheticSceneConfig(trajectory="orbit", n_views=24, width=128, height=96, seed=200010, n_objects=6)
    scene = generate_scene(cfg)
    adapter = get_adapter("sg-tiny")
    inputs = adapter.preprocess([v.rgb.numpy() for v in scene.views[:5]])
    gt = scene.cam_from_world[:5].double().numpy()
    full = predict_all_views(adapter, inputs, chunk_size=5)
    assert torch.equal(full.depth, predict_all_views(adapter, inputs, chunk_size=64).depth)
    assert evaluate_poses(full.cam_from_world.double().numpy(), gt).auc["auc30"] > 0.25
    part = predict_all_views(adapter, inputs, chunk_size=3)
    rot = torch.rad2deg(
        geodesic_angle_rad(part.cam_from_world[:, :3, :3].double(), full.cam_from_world[:, :3, :3].double())
    )
    ratio = (part.depth / full.depth).flatten(1).median(dim=1).values
    assert float(rot[:3].max()) < 4.0, rot
    assert float((ratio[:3] - 1).abs().max()) < 0.025, ratio
    assert float(rot[3:].min()) > 2 * float(rot[:3].max()), rot  # the later chunk sees other views


@pytest.mark.parametrize(
    "over",
    [
        {"fan": {"target": "dynamic"}},
        {"fan": {"order": "asc_matches"}},
        {"losses": {"use_mvc": False}},
        {"gd": "bidirectional", "refilter": True},
    ],
)
def test_ablation_settings_run(synth, over) -> None:
    res, _ = _run(synth, _config(optim={"iterations": 2, "lr": 1e-3}, **over))
    assert len(res.history) == 2
    assert res.history[0]["skipped"] is None or "too few" in res.history[0]["skipped"]
    if over.get("losses"):
        assert all(math.isnan(r["loss_mvc"]) and math.isnan(r["w_mvc"]) for r in res.history)
        assert all(math.isnan(r["grad_cos"]) for r in res.history)
