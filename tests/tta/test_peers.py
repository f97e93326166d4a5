"""The peer objectives (Free-Geometry, TCO) in the shared TTA loop: their losses vanish where they
must, gradients reach exactly the intended LoRA layers, runs are deterministic, and a smoke run on
the shipped sample scene completes for each.

Mechanics use the ``micro`` sg-tiny (random init) on a 4-view synthetic scene; the end-to-end runs
use the shipped weights on 6 views of ``data/sample_scene``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from selfgeom.datasets.gt_depth import read_gt_depth
from selfgeom.datasets.images import read_image_rgb
from selfgeom.datasets.registry import load_scene
from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene
from selfgeom.datasets.synthetic.correspondences import gt_correspondences
from selfgeom.errors import ConfigError
from selfgeom.geometry.conventions import original_to_model_px
from selfgeom.geometry.epipolar import reproject_pixels
from selfgeom.geometry.so3 import rotation_6d_to_rotmat
from selfgeom.models.base import VFMOutput, resolve_target_modules
from selfgeom.models.inputs import subset_inputs
from selfgeom.models.lora import LoRAConfig, inject_lora, lora_parameters
from selfgeom.models.sg_tiny.adapter import SGTinyAdapter, default_weights_path
from selfgeom.models.sg_tiny.model import SGTiny, SGTinyConfig
from selfgeom.schemas.artifacts import HISTORY_SCHEMA
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.loop import FileCheckpoint, run_tta
from selfgeom.tta.objectives import Batch, MatchPair, Objective, TTAContext, TTAScene
from selfgeom.tta.peers.free_geometry import config as free_geometry_config
from selfgeom.tta.peers.free_geometry.config import FreeGeometryConfig
from selfgeom.tta.peers.free_geometry.objective import (
    FreeGeometry,
    cross_frame_losses,
    patch_token_losses,
    sample_views,
)
from selfgeom.tta.peers.tco import config as tco_config
from selfgeom.tta.peers.tco.config import TCOConfig
from selfgeom.tta.peers.tco.objective import TCO, depth_prior, intrinsics_prior, pose_priors, tco_photometric
from tests.tta.crash import CheckpointCrash, crashing_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SAMPLE_SCENE = Path(__file__).resolve().parents[2] / "data" / "sample_scene"


@pytest.fixture(scope="module")
def synth():
    cfg = SyntheticSceneConfig(trajectory="orbit", n_views=4, width=128, height=96, seed=200011, n_objects=6)
    return generate_scene(cfg)


def _synth_scene(synth) -> tuple[TTAScene, list[np.ndarray]]:
    pairs = []
    for i, j in [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3), (0, 3)]:
        c = gt_correspondences(synth, i, j, max_points=200, seed=i * 10 + j)
        pairs.append(MatchPair(i=i, j=j, uv_i=c.uv_i_px.float(), uv_j=c.uv_j_px.float(),
                               keep=torch.ones(c.uv_i_px.shape[0], dtype=torch.bool)))  # fmt: skip
    unit = torch.stack([v.rgb.permute(2, 0, 1).float() / 255.0 for v in synth.views])
    names = tuple(f"v{k}" for k in range(len(synth.views)))
    return TTAScene(scene="s", view_names=names, pairs=tuple(pairs), images=unit), [v.rgb.numpy() for v in synth.views]


PEER_TTA_PRESETS = {**free_geometry_config.TTA_PRESETS, **tco_config.TTA_PRESETS}


def _config(preset: str, **over) -> TTAConfig:
    """A peer preset as a TTAConfig (the ``objective`` field is set by the caller's objective)."""
    base = {k: v for k, v in PEER_TTA_PRESETS[preset].items() if k != "objective"}
    cfg = TTAConfig.preset("paper", **base)
    return cfg.replace(**over) if over else cfg


def _objective(kind: str, config: TTAConfig, **settings) -> Objective:
    if kind == "free-geometry":
        return FreeGeometry(config, FreeGeometryConfig(**settings))
    return TCO(config, TCOConfig(**settings))


def _micro() -> SGTinyAdapter:
    return SGTinyAdapter(SGTinyConfig.preset("micro"), random_init=True, seed=5)


def _run(synth, kind: str, iterations: int, adapter=None, checkpoint=None, **settings):
    adapter = adapter or _micro()
    scene, images = _synth_scene(synth)
    inputs = adapter.preprocess(images)
    with torch.no_grad():
        base = adapter(inputs)
    cfg = _config(f"{kind}-smoke", optim={"iterations": iterations}, guard={"enabled": False})
    obj = _objective(kind, cfg, **settings)
    return run_tta(adapter, inputs, scene, cfg, baseline=base, objective=obj, checkpoint=checkpoint), adapter


def _plain(history) -> str:
    """NaN-safe comparable form of history rows, wall time left out."""
    return json.dumps([{k: v for k, v in r.items() if k != "time_s"} for r in history], sort_keys=True)


# ---- Free-Geometry --------------------------------------------------------------------------------


def test_sample_views_masks_every_other_view_and_keeps_the_reference():
    cfg = FreeGeometryConfig()
    teacher, pos = sample_views(12, cfg, seed=3, iteration=5)
    assert pos == [0, 2, 4, 6] and len(set(teacher)) == 8 and all(0 <= v < 12 for v in teacher)
    assert teacher[1:] == sorted(teacher[1:])
    assert sample_views(12, cfg, seed=3, iteration=5) == (teacher, pos)
    assert sample_views(12, cfg, seed=3, iteration=6)[0] != teacher
    small, pos4 = sample_views(4, cfg, seed=0, iteration=0)
    assert sorted(small) == [0, 1, 2, 3] and pos4 == [0, 2]
    assert sample_views(4, FreeGeometryConfig(mask_rate=0.0), seed=0, iteration=0)[1] == [0, 1, 2, 3]


def test_token_losses_vanish_exactly_for_identical_tokens():
    g = torch.Generator().manual_seed(0)
    tok = torch.randn(4, 20, 16, generator=g)
    extra = torch.randn(30, 16, generator=g)
    idx = torch.arange(20)
    huber, cos = patch_token_losses(tok, tok.clone(), delta=1.0)
    angle, dist = cross_frame_losses(tok, tok.clone(), extra, ref_idx=idx, shared_idx=idx.flip(0), topk=4,
                                     temperature=1.0, huber_beta=0.5)  # fmt: skip
    assert float(huber) == 0.0 and float(cos) == 0.0 and float(angle) == 0.0 and float(dist) == 0.0
    moved = tok + 0.3 * torch.randn(tok.shape, generator=g)
    huber, cos = patch_token_losses(moved, tok, delta=1.0)
    angle, dist = cross_frame_losses(
        moved, tok, extra, ref_idx=idx, shared_idx=idx, topk=4, temperature=1.0, huber_beta=0.5
    )
    assert min(float(huber), float(cos), float(angle), float(dist)) > 0.0
    # 1 - cos as half the squared distance of unit vectors
    expect = 1.0 - torch.nn.functional.cosine_similarity(moved, tok, dim=-1).mean()
    assert math.isclose(float(cos), float(expect), rel_tol=1e-5)


def test_free_geometry_student_equals_teacher_at_zero_lora(synth):
    """mask_rate 0: the student sees the teacher's views, so at the zero LoRA the token losses are 0."""
    res, _ = _run(synth, "free-geometry", 1, mask_rate=0.0)
    terms = json.loads(res.history[0]["terms"])
    assert terms["patch_huber"] == 0.0 and terms["patch_cos"] == 0.0
    assert "cf_angle" not in terms  # no teacher-only view to relate to
    assert json.loads(res.history[0]["views"]) == terms["teacher_views"]
    masked, _ = _run(synth, "free-geometry", 1)
    terms = json.loads(masked.history[0]["terms"])
    assert terms["patch_huber"] > 0.0 and terms["cf_angle"] > 0.0 and terms["cf_distance"] > 0.0
    assert len(json.loads(masked.history[0]["views"])) == 2 and len(terms["teacher_views"]) == 4


# ---- TCO ----------------------------------------------------------------------------------------


def test_tco_priors_vanish_at_the_prior_and_grow_away_from_it():
    g = torch.Generator().manual_seed(1)
    n = 4
    R = rotation_6d_to_rotmat(torch.randn(n, 6, generator=g, dtype=torch.float64))
    cam = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    cam[:, :3, :3], cam[:, :3, 3] = R, torch.randn(n, 3, generator=g, dtype=torch.float64)
    K = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]], dtype=torch.float64).repeat(n, 1, 1)
    depth = 1.0 + torch.rand(n, 12, 16, generator=g, dtype=torch.float64)
    conf = 1.0 + torch.rand(n, 12, 16, generator=g, dtype=torch.float64)
    rot, trans = pose_priors(cam, cam.clone())
    assert float(rot) == 0.0 and float(trans) == 0.0
    assert float(intrinsics_prior(K, K.clone())) == 0.0
    assert float(depth_prior(depth, depth.clone(), conf, quantile=0.5)) == 0.0
    # invariances of the prior: a global rigid motion + scale of the poses, an affine depth map
    world = torch.eye(4, dtype=torch.float64)
    world[:3, :3] = rotation_6d_to_rotmat(torch.randn(6, generator=g, dtype=torch.float64))
    moved = cam @ world
    moved[:, :3, 3] *= 3.0
    rot, trans = pose_priors(moved, cam)
    assert float(rot) < 1e-6 and float(trans) < 1e-6
    assert float(depth_prior(2.0 * depth + 0.5, depth, conf, quantile=0.5)) < 1e-6
    other = cam.clone()
    other[1:, :3, 3] += 0.2
    assert float(pose_priors(other, cam)[1]) > 1e-3 and float(depth_prior(depth**2, depth, conf, quantile=0.5)) > 1e-3


def test_tco_photometric_is_near_zero_at_synthetic_gt(synth):
    """Not exactly 0 at GT: bilinear resampling of fine textures at 128 x 96 and depth edges
    (measured 0.035 mean RGB L1 on this scene, vs 0.16 with one camera moved by 0.15 m)."""
    n = len(synth.views)
    images = torch.stack([v.rgb.permute(2, 0, 1).double() / 255.0 for v in synth.views])
    depth = torch.stack([v.depth_m.double() for v in synth.views])
    gt = VFMOutput(cam_from_world=synth.cam_from_world.clone(), K=synth.K.expand(n, 3, 3).clone(), depth=depth,
                   depth_conf=torch.ones_like(depth))  # fmt: skip
    at_gt = float(tco_photometric(images, gt, 0, alpha=0.0, occlusion_tol=0.02))
    off = synth.cam_from_world.clone()
    off[0, :3, 3] += torch.tensor([0.15, 0.0, 0.0], dtype=off.dtype)
    perturbed = float(
        tco_photometric(images, VFMOutput(off, gt.K, depth, gt.depth_conf), 0, alpha=0.0, occlusion_tol=0.02)
    )
    assert at_gt < 0.05 and perturbed > 3.0 * at_gt, (at_gt, perturbed)


def test_tco_priors_are_zero_at_the_frozen_prediction_in_the_loop(synth):
    res, _ = _run(synth, "tco", 2)
    first, second = (json.loads(r["terms"]) for r in res.history)
    assert all(first[k] == 0.0 for k in ("rot", "trans", "intrinsics", "depth")) and first["photometric"] > 0.0
    assert res.history[0]["loss_pc"] == first["photometric"] and res.history[0]["loss_bdc"] == 0.0
    assert any(second[k] > 0.0 for k in ("rot", "trans", "intrinsics", "depth"))  # the step moved the model
    views = json.loads(res.history[0]["views"])  # every view, the target first
    assert views[0] == res.target and sorted(views) == [0, 1, 2, 3]


# ---- both -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "leaves"),
    [("free-geometry", {"attn.qkv", "attn.proj"}), ("tco", {"attn.qkv", "attn.proj", "mlp.0", "mlp.2"})],
)
def test_gradients_reach_exactly_the_objectives_lora_layers(synth, kind, leaves):
    adapter = _micro()
    scene, images = _synth_scene(synth)
    inputs = adapter.preprocess(images)
    with torch.no_grad():
        base = adapter(inputs)
    cfg = _config(f"{kind}-smoke")
    obj = _objective(kind, cfg)
    inject_lora(adapter.module, obj.lora_target_regex(adapter), LoRAConfig(r=2, alpha=2.0, dropout=0.0))
    params = lora_parameters(adapter.module)
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():  # non-zero B so that every A gets a gradient too
        for name, p in adapter.module.named_parameters():
            if ".lora_B." in name:
                p.copy_(1e-2 * torch.randn(p.shape, generator=g))
    ctx = TTAContext(adapter=adapter, inputs=inputs, scene=scene, config=cfg, baseline=base, params=params,
                     train_pairs=scene.pairs, target=0)  # fmt: skip
    obj.setup(ctx)
    views = (0, 1, 2, 3)
    batch = Batch(iteration=0, views=views, inputs=subset_inputs(inputs, views), images=scene.images, pairs=())
    out = adapter(batch.inputs)
    terms = obj.losses(ctx, batch, out)
    total = obj.gradient_losses(terms, {k: 1.0 for k in obj.loss_names()})["total"]
    total.backward()
    lora = {n for n, _ in adapter.module.named_parameters() if ".lora_" in n}
    modules = {n.split(".lora_")[0] for n in lora}
    depth = adapter.module.config.depth
    assert modules == {
        f"{b}.{i}.{leaf}" for b in ("frame_blocks", "global_blocks") for i in range(depth) for leaf in leaves
    }
    for n, p in adapter.module.named_parameters():
        if n in lora:
            assert p.grad is not None and float(p.grad.abs().sum()) > 0.0, n
        else:
            assert not p.requires_grad and p.grad is None, n


def test_lora_targets_on_the_shipped_architecture_and_unknown_models():
    net = SGTiny(SGTinyConfig())
    adapter = _micro()
    fg = FreeGeometry(_config("free-geometry"), FreeGeometryConfig()).lora_target_regex(adapter)
    tco = TCO(_config("tco"), TCOConfig()).lora_target_regex(adapter)
    assert len(resolve_target_modules(net, fg)) == 2 * 2 * net.config.depth
    assert len(resolve_target_modules(net, tco)) == 2 * 4 * net.config.depth

    class Other:
        name = "other"
        qkv_target_regex = r"^blocks\.\d+\.attn\.qkv_fused$"

    with pytest.raises(ConfigError):
        TCO(_config("tco"), TCOConfig()).lora_target_regex(Other())  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        FreeGeometry(_config("free-geometry"), FreeGeometryConfig()).lora_target_regex(Other())  # type: ignore[arg-type]


def test_presets_and_settings_validate():
    for name, preset in PEER_TTA_PRESETS.items():
        assert preset["objective"] == name.removesuffix("-smoke"), name  # each peer presets only itself
        assert TTAConfig.PRESETS[name] == preset  # and TTAConfig offers every one
        _config(name)
    assert _config("tco").optim.final_lr == _config("tco").optim.lr  # constant rate, as TCO's Adam
    for bad in ({"mask_rate": 1.0}, {"num_views": 1}, {"topk": 0}, {"angle_weight": -1.0}):
        with pytest.raises(ConfigError):
            FreeGeometryConfig(**bad)
    for bad in ({"lambda_depth": -1.0}, {"photometric_alpha": 2.0},
                {"lambda_pose": 0.0, "lambda_intrinsics": 0.0, "lambda_depth": 0.0, "lambda_photometric": 0.0}):  # fmt: skip
        with pytest.raises(ConfigError):
            TCOConfig(**bad)


@pytest.mark.parametrize("kind", ["free-geometry", "tco"])
def test_runs_are_deterministic(synth, kind):
    a, _ = _run(synth, kind, 2)
    b, _ = _run(synth, kind, 2)
    assert _plain(a.history) == _plain(b.history)
    assert a.lora_state.keys() == b.lora_state.keys()
    assert all(torch.equal(a.lora_state[k], b.lora_state[k]) for k in a.lora_state)


@pytest.mark.parametrize("kind", ["free-geometry", "tco"])
def test_resume_after_a_crash_equals_the_uninterrupted_run(synth, kind, tmp_path, monkeypatch):
    full, _ = _run(synth, kind, 4)

    with pytest.raises(CheckpointCrash):
        _run(synth, kind, 4, checkpoint=crashing_checkpoint(tmp_path, monkeypatch))
    resumed, _ = _run(synth, kind, 4, checkpoint=FileCheckpoint(tmp_path))
    assert _plain(full.history) == _plain(resumed.history)
    assert all(torch.equal(full.lora_state[k], resumed.lora_state[k]) for k in full.lora_state)


def _sample_scene_inputs(adapter: SGTinyAdapter, n_views: int):
    manifest = load_scene("synthetic", SAMPLE_SCENE, max_frames=n_views)
    views = manifest.views
    images = [read_image_rgb(manifest.resolve(v.image_path)) for v in views]
    inputs = adapter.preprocess(images)
    pairs = []
    for i in range(len(views)):
        depth, valid = read_gt_depth(manifest, views[i])
        h, w = depth.shape
        ys, xs = np.mgrid[4:h:16, 4:w:16].reshape(2, -1)
        ok = valid[ys, xs]
        uv = torch.tensor(np.stack([xs[ok], ys[ok]], -1), dtype=torch.float64)
        d = torch.tensor(depth[ys[ok], xs[ok]], dtype=torch.float64)
        Ki, Ti = (torch.tensor(np.array(a)) for a in (views[i].gt.K, views[i].gt.cam_from_world))
        for j in range(i + 1, len(views)):
            Kj, Tj = (torch.tensor(np.array(a)) for a in (views[j].gt.K, views[j].gt.cam_from_world))
            uv_j, _ = reproject_pixels(uv, d, Ki, Ti, Kj, Tj)
            inside = ((uv_j >= 0) & (uv_j <= torch.tensor([w - 1.0, h - 1.0], dtype=torch.float64))).all(-1).numpy()
            if inside.sum() >= 16:
                a = original_to_model_px(uv.numpy()[inside], (h, w), inputs.input_hw)
                b = original_to_model_px(uv_j.numpy()[inside], (h, w), inputs.input_hw)
                pairs.append(MatchPair(i=i, j=j, uv_i=torch.from_numpy(a).float(), uv_j=torch.from_numpy(b).float(),
                                       keep=torch.ones(len(a), dtype=torch.bool)))  # fmt: skip
    unit = inputs.images[0].clamp(0.0, 1.0)
    return inputs, TTAScene(scene="sample", view_names=tuple(manifest.view_names), pairs=tuple(pairs), images=unit)


@pytest.mark.parametrize("kind", ["free-geometry", "tco"])
def test_smoke_run_on_the_shipped_sample_scene(kind):
    if not (SAMPLE_SCENE / "manifest.json").is_file():
        pytest.skip("data/sample_scene is not generated yet")
    adapter = SGTinyAdapter(weights=default_weights_path())
    inputs, scene = _sample_scene_inputs(adapter, 6)
    with torch.no_grad():
        base = adapter(inputs)
    cfg = _config(f"{kind}-smoke")
    res = run_tta(adapter, inputs, scene, cfg, baseline=base, objective=_objective(kind, cfg))
    assert res.stop_reason is None and len(res.history) == cfg.optim.iterations
    assert all(r["skipped"] is None and math.isfinite(r["metric"]) for r in res.history)
    assert {f.name for f in HISTORY_SCHEMA} <= set(res.history[0])
    assert res.holdout_pairs and res.lora_targets
    terms = json.loads(res.history[-1]["terms"])
    names = _objective(kind, cfg).loss_names()
    assert set(names) <= set(terms) and all(math.isfinite(terms[k]) for k in names)
    with torch.no_grad():  # the module holds the best state; the zero LoRA reproduces the baseline
        adapted = adapter(inputs)
    moved = res.best_iteration not in (None, 0)
    assert moved == (not torch.equal(adapted.depth, base.depth))
