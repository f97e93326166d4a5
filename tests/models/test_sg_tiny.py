"""sg-tiny: forward conventions, LoRA targets, determinism, strict loading, shipped quality, training."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shlex
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, safe_open, save_file

from selfgeom.datasets.gt_depth import read_gt_depth
from selfgeom.datasets.images import read_image_rgb
from selfgeom.datasets.registry import load_scene
from selfgeom.errors import ArtifactError, BadInputError, ConfigError
from selfgeom.eval.scene import GroundTruthScene, PredictedScene, evaluate_scene
from selfgeom.geometry.epipolar import reproject_pixels
from selfgeom.models.base import ModelInput, VFMAdapter, resolve_target_modules
from selfgeom.models.sg_tiny.adapter import SGTinyAdapter, default_weights_path, save_weights
from selfgeom.models.sg_tiny.data import (
    HELDOUT_SEEDS,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    load_pool_scene,
    make_batch,
    make_clip,
    pair_cell_labels,
    scene_config,
)
from selfgeom.cli import build_parser
from selfgeom.cli.configargs import config_from_args
from selfgeom.models.sg_tiny.model import SGTiny, SGTinyConfig, cell_grid
from selfgeom.models.sg_tiny.train import (
    CHECKPOINT_FILE,
    TrainTinyConfig,
    _init_record,
    _matching_memory_note,
    _warm_start,
    param_groups,
    sg_tiny_losses,
    train_tiny,
)

REPO = Path(__file__).resolve().parents[2]
SAMPLE_SCENE = REPO / "data" / "sample_scene"
SHIPPED = default_weights_path()
MICRO = SGTinyConfig.preset("micro")


def _images(n: int, h: int, w: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randint(0, 256, (h, w, 3), generator=g, dtype=torch.uint8) for _ in range(n)]


def _micro_adapter(seed: int = 0) -> SGTinyAdapter:
    return SGTinyAdapter(MICRO, random_init=True, seed=seed)


# ------------------------------------------------------------------------------ forward contract


def test_forward_shapes_and_conventions() -> None:
    adapter = _micro_adapter()
    assert isinstance(adapter, VFMAdapter) and adapter.name == "sg-tiny" and adapter.reference_view_is_first
    inputs = adapter.preprocess(_images(3, 120, 160))
    assert inputs.input_hw == (96, 128) and tuple(inputs.images.shape) == (1, 3, 3, 96, 128)
    assert 0.0 <= float(inputs.images.min()) and float(inputs.images.max()) <= 1.0
    out = adapter(inputs)
    assert tuple(out.cam_from_world.shape) == (3, 4, 4) and tuple(out.K.shape) == (3, 3, 3)
    assert tuple(out.depth.shape) == (3, 96, 128) and tuple(out.depth_conf.shape) == (3, 96, 128)
    assert torch.equal(out.cam_from_world[0], torch.eye(4))
    R = out.cam_from_world[:, :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(3, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3), atol=1e-5)
    assert torch.equal(out.cam_from_world[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(3, 4))
    assert bool((out.K[:, 0, 0] > 0).all()) and torch.allclose(out.K[:, 1, 1], out.K[:, 0, 0])
    assert torch.allclose(out.K[:, 0, 2], torch.full((3,), 63.5)) and torch.allclose(
        out.K[:, 1, 2], torch.full((3,), 47.5)
    )
    assert bool((out.depth > 0).all()) and bool((out.depth_conf > 0).all())


def test_input_rule_and_anisotropic_resize_focal() -> None:
    adapter = _micro_adapter()
    assert adapter.preprocess(_images(1, 2048 // 16, 3072 // 16)).input_hw == (80, 128)  # 85.3 -> 80
    assert adapter.preprocess(_images(1, 160, 120)).input_hw == (128, 96)
    inputs = adapter.preprocess(_images(2, 2048 // 16, 3072 // 16))
    out = adapter(inputs)
    # square pixels in the original image: fy / fx = (80 / 128) / (128 / 192)
    ratio = (80 / 128) / (128 / 192)
    assert torch.allclose(out.K[:, 1, 1] / out.K[:, 0, 0], torch.full((2,), ratio), rtol=1e-6)
    assert torch.allclose(out.K[:, 0, 2], torch.full((2,), 63.5)) and torch.allclose(
        out.K[:, 1, 2], torch.full((2,), 39.5)
    )


def test_qkv_targets_and_gradients_reach_them() -> None:
    adapter = _micro_adapter()
    names = resolve_target_modules(adapter.module, adapter.qkv_target_regex)
    depth = MICRO.depth
    assert sorted(names) == sorted(
        [f"frame_blocks.{i}.attn.qkv" for i in range(depth)] + [f"global_blocks.{i}.attn.qkv" for i in range(depth)]
    )
    for name in names:
        m = adapter.module.get_submodule(name)
        assert isinstance(m, torch.nn.Linear) and m.out_features == 3 * m.in_features
    out = adapter(adapter.preprocess(_images(3, 96, 128)))
    (out.depth.log().mean() + out.cam_from_world[1:, :3, 3].sum() + out.K[:, 0, 0].mean()).backward()
    for name in names:
        g = adapter.module.get_submodule(name).weight.grad
        assert g is not None and torch.isfinite(g).all() and float(g.abs().sum()) > 0


def test_peft_lora_injects_only_qkv() -> None:
    peft = pytest.importorskip("peft")
    model = SGTiny(MICRO)
    rank = 4
    peft.inject_adapter_in_model(
        peft.LoraConfig(r=rank, lora_alpha=rank, target_modules=SGTinyAdapter.qkv_target_regex), model
    )
    lora = {n: p.numel() for n, p in model.named_parameters() if "lora_" in n}
    assert sum(lora.values()) == 2 * MICRO.depth * 4 * rank * MICRO.dim
    assert all(".attn.qkv." in n for n in lora)


def test_determinism_same_seed_same_outputs() -> None:
    images = _images(4, 96, 128, seed=3)
    outs = []
    for _ in range(2):
        adapter = _micro_adapter(seed=11)
        outs.append(adapter(adapter.preprocess(images)))
    for name in ("cam_from_world", "K", "depth", "depth_conf"):
        assert torch.equal(getattr(outs[0], name), getattr(outs[1], name)), name
    other = _micro_adapter(seed=12)
    assert not torch.equal(other(other.preprocess(images)).depth, outs[0].depth)
    before = torch.get_rng_state()
    _micro_adapter(seed=13)
    assert torch.equal(before, torch.get_rng_state())  # seeding the network leaves the global RNG alone


# ------------------------------------------------------------------------------------- bad input


def test_bad_images_are_refused() -> None:
    adapter = _micro_adapter()
    with pytest.raises(BadInputError, match="grayscale"):
        adapter.preprocess([torch.zeros(96, 128, dtype=torch.uint8)])
    with pytest.raises(BadInputError, match="RGBA"):
        adapter.preprocess([torch.zeros(96, 128, 4, dtype=torch.uint8)])
    with pytest.raises(BadInputError, match="uint8"):
        adapter.preprocess([torch.zeros(96, 128, 3)])
    with pytest.raises(BadInputError, match="different model input sizes"):
        adapter.preprocess(_images(1, 96, 128) + _images(1, 120, 200))
    odd = ModelInput(images=torch.rand(1, 2, 3, 90, 128), original_hw=((90, 128), (90, 128)), input_hw=(90, 128))
    with pytest.raises(BadInputError, match="multiples of 16"):
        adapter(odd)


def test_non_finite_outputs_are_reported() -> None:
    adapter = _micro_adapter()
    with torch.no_grad():
        # the last 16 channels are the confidence's 4x4 sub-pixels (the camera head never reads them)
        adapter.model.depth_out[-2].bias[16:].fill_(float("nan"))
    with pytest.raises(BadInputError, match="depth_conf"):
        adapter(adapter.preprocess(_images(2, 96, 128)))


def test_strict_loading_errors(tmp_path: Path) -> None:
    model = SGTiny(MICRO)
    good = tmp_path / "good.safetensors"
    save_weights(model, good)
    adapter = SGTinyAdapter(weights=good)
    assert adapter.model.config == MICRO
    for k, v in adapter.model.state_dict().items():
        assert torch.equal(v, model.state_dict()[k])

    state = load_file(str(good))
    meta = {"model": "sg-tiny", "config": MICRO.to_json()}
    missing = dict(state)
    missing.pop("norm.weight")
    save_file(missing, str(tmp_path / "missing.safetensors"), metadata=meta)
    with pytest.raises(BadInputError, match=r"missing 1: norm\.weight"):
        SGTinyAdapter(weights=tmp_path / "missing.safetensors")
    extra = {**state, "bogus.weight": torch.zeros(2)}
    save_file(extra, str(tmp_path / "extra.safetensors"), metadata=meta)
    with pytest.raises(BadInputError, match=r"unexpected 1: bogus\.weight"):
        _micro_adapter().load_weights(tmp_path / "extra.safetensors")
    save_file(state, str(tmp_path / "vggt.safetensors"), metadata={**meta, "model": "vggt"})
    with pytest.raises(BadInputError, match="for model 'vggt'"):
        _micro_adapter().load_weights(tmp_path / "vggt.safetensors")
    with pytest.raises(BadInputError, match="another sg-tiny architecture"):
        SGTinyAdapter(SGTinyConfig.preset("micro", dim=48, heads=2), random_init=True).load_weights(good)
    torch.save(model.state_dict(), tmp_path / "model.pt")
    with pytest.raises(BadInputError, match="safetensors"):
        SGTinyAdapter(weights=tmp_path / "model.pt")
    with pytest.raises(BadInputError, match="not found"):
        _micro_adapter().load_weights(tmp_path / "absent.safetensors")
    with pytest.raises(ConfigError, match="not both"):
        SGTinyAdapter(weights=good, random_init=True)
    meta_adapter = SGTinyAdapter(device="meta", random_init=True)
    assert sum(p.numel() for p in meta_adapter.module.parameters()) == sum(
        p.numel() for p in SGTiny(SGTinyConfig()).parameters()
    )


# ------------------------------------------------------------------------------------------ data


def test_seed_ranges_are_disjoint_and_configs_deterministic() -> None:
    assert set(TRAIN_SEEDS).isdisjoint(HELDOUT_SEEDS)
    assert set(VAL_SEEDS).isdisjoint(TEST_SEEDS) and set(VAL_SEEDS) | set(TEST_SEEDS) <= set(HELDOUT_SEEDS)
    full = TrainTinyConfig.preset("full")
    assert full.n_train_scenes <= len(TRAIN_SEEDS)
    a = scene_config(5, width=128, height=96, n_views=8)
    assert a == scene_config(5, width=128, height=96, n_views=8) and a != scene_config(
        6, width=128, height=96, n_views=8
    )


@pytest.fixture(scope="module")
def pool_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sg_tiny_pool")


def test_clip_targets_are_geometrically_consistent(pool_dir: Path) -> None:
    scene = load_pool_scene(3, pool_dir, width=128, height=96, n_views=8)
    clip = make_clip(scene, torch.tensor([2, 5, 3]), 16)
    assert torch.allclose(clip.cam_from_world[0, 0], torch.eye(4), atol=1e-6)
    assert math.isclose(float(clip.depth[0, 0][clip.valid[0, 0]].median()), 1.0, rel_tol=1e-6)
    # unproject view 0 with the normalised depth, reproject into view 2 (the next trajectory view):
    # its normalised depth agrees
    K = scene.K.to(torch.float32)
    v, u = torch.meshgrid(torch.arange(2, 96, 4), torch.arange(2, 128, 4), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2).to(torch.float32)
    z0 = clip.depth[0, 0][v.reshape(-1), u.reshape(-1)]
    keep = z0 > 0
    uv_t, z_t = reproject_pixels(uv[keep], z0[keep], K, clip.cam_from_world[0, 0], K, clip.cam_from_world[0, 2])
    col, row = uv_t[:, 0].round().long(), uv_t[:, 1].round().long()
    inside = (col >= 0) & (col < 128) & (row >= 0) & (row < 96) & (z_t > 0)
    assert int(inside.sum()) > 100
    d_t = clip.depth[0, 2][row[inside], col[inside]]
    rel = ((d_t - z_t[inside]).abs() / z_t[inside])[d_t > 0]
    assert float(rel.median()) < 0.02  # occlusions and pixel rounding aside, depths agree


def test_pair_cell_labels(pool_dir: Path) -> None:
    scene = load_pool_scene(3, pool_dir, width=128, height=96, n_views=8)
    same = make_clip(scene, torch.tensor([4, 4, 5]), 16)
    labels, uv = same.match_cell[0], same.match_uv[0]
    assert tuple(labels.shape) == (3, 3, 192) and tuple(uv.shape) == (3, 3, 192, 2)
    own = torch.arange(192)
    valid = same.depth[0, 0][4::8, 4::8].reshape(-1) > 0
    for i, j in ((0, 1), (1, 0)):  # identical views match every cell to itself, at its own pixel
        assert torch.equal(labels[i, j][valid], own[valid]) and bool((labels[i, j][~valid] == -1).all())
        v, u = torch.meshgrid(torch.arange(12) * 8 + 4, torch.arange(16) * 8 + 4, indexing="ij")
        pix = torch.stack([u.reshape(-1), v.reshape(-1)], -1).float()
        assert torch.allclose(uv[i, j][valid], pix[valid], atol=1e-3)
    # the labels refer to exactly the pixels the model lifts and matches for its cells
    _, cell_uv = cell_grid(12, 16, 8, dtype=torch.float32, device=torch.device("cpu"))
    assert torch.equal(cell_uv, pix)
    assert bool((labels.diagonal(dim1=0, dim2=1) == -1).all())  # no view matches itself
    moved = labels[2, 0]
    assert 0 < int((moved >= 0).sum()) < 192 and int(moved.max()) < 192
    assert not torch.equal(moved[moved >= 0], own[moved >= 0])
    # the label is the cell that contains the exact matched pixel
    ok = moved >= 0
    cell = torch.div(uv[2, 0][ok, 1] + 0.5, 8, rounding_mode="floor") * 16 + torch.div(
        uv[2, 0][ok, 0] + 0.5, 8, rounding_mode="floor"
    )
    assert float((cell.long() == moved[ok]).float().mean()) > 0.98


def test_clip_labels_agree_with_metric_geometry(pool_dir: Path) -> None:
    # the clip normalises depth and translations together: its labels are those of the metric scene
    scene = load_pool_scene(3, pool_dir, width=128, height=96, n_views=8)
    indices = torch.tensor([2, 4, 3, 6])
    clip = make_clip(scene, indices, 16)
    T = scene.cam_from_world[indices]
    metric, _ = pair_cell_labels(scene.depth_m[indices], scene.K, T @ torch.linalg.inv(T[0]), 8)
    scale = float(scene.depth_m[2][scene.depth_m[2] > 0].median())
    assert abs(scale - 1.0) > 0.5  # a scene whose unit change matters
    assert torch.equal(clip.match_cell[0], metric) and int((metric >= 0).sum()) > 200


# ----------------------------------------------------------------------------------- shipped model


def _sample_scene_eval(adapter: SGTinyAdapter) -> dict[str, float]:
    manifest = load_scene("synthetic", SAMPLE_SCENE, max_frames=None)
    images = [read_image_rgb(manifest.resolve(v.image_path)) for v in manifest.views]
    gt_depth, gt_valid = zip(*(read_gt_depth(manifest, v) for v in manifest.views), strict=True)
    with torch.no_grad():
        out = adapter(adapter.preprocess(images))  # the call raises on non-finite outputs
    v0 = manifest.views[0]
    result = evaluate_scene(
        PredictedScene(
            cam_from_world=out.cam_from_world.double().numpy(),
            K=out.K.double().numpy(),
            depth=out.depth.double().numpy(),
        ),
        GroundTruthScene(
            cam_from_world=np.stack([np.array(v.gt.cam_from_world) for v in manifest.views]),
            K=np.stack([np.array(v.gt.K) for v in manifest.views]),
            image_hw=(v0.height, v0.width),
            depth=np.stack(gt_depth),
            valid=np.stack(gt_valid),
        ),
        "synthetic",
        modes=("pose", "depth"),
    )
    errors = result.pose_errors
    return {
        "auc30": result.metrics["pose"]["auc30"],
        "rot_deg": float(np.mean(errors.rotation_deg)),
        "max_deg": float(np.mean(errors.max_deg)),
        "abs_rel": result.metrics["depth"]["abs_rel_median_scaled"],
    }


def test_shipped_weights_load_and_beat_random_init() -> None:
    assert SHIPPED.is_file(), f"shipped weights missing: {SHIPPED}"
    assert SHIPPED.stat().st_size <= 20 * 2**20
    if not (SAMPLE_SCENE / "manifest.json").is_file():
        pytest.skip("data/sample_scene is not generated yet")
    trained = SGTinyAdapter(weights=SHIPPED)
    assert trained.model.config == SGTinyConfig()
    random_init = SGTinyAdapter(random_init=True, seed=0)
    ours, base = _sample_scene_eval(trained), _sample_scene_eval(random_init)
    # median-scaled AbsRel on this one scene: fourth release 0.340 (0.68x random init's 0.498), fifth
    # 0.412 (0.83x); on the 32 held-out scenes of the card both releases have 0.179
    assert ours["abs_rel"] < 0.9 * base["abs_rel"], (ours, base)
    assert ours["rot_deg"] < base["rot_deg"] and ours["max_deg"] < base["max_deg"], (ours, base)
    assert ours["auc30"] > base["auc30"], (ours, base)


def test_shipped_model_card_matches_weights() -> None:
    card_path = SHIPPED.parent / "model_card.json"
    card = json.loads(card_path.read_text(encoding="utf-8"))
    assert card["model"] == "sg-tiny" and card["weights_bytes"] == SHIPPED.stat().st_size
    assert card["n_params"] == sum(p.numel() for p in SGTiny(SGTinyConfig()).parameters())
    assert SGTinyConfig.from_dict(card["architecture"]) == SGTinyConfig()
    trained = TrainTinyConfig.from_dict(card["training"]["config"])
    # the recorded command line rebuilds the training trajectory (the warm start by file name)
    argv = shlex.split(card["training"]["command"])
    assert argv[:4] == ["selfgeom", "train-tiny", "--preset", "full"]
    args = build_parser().parse_args(argv[1:])
    del args.verbose
    rebuilt = config_from_args(args, TrainTinyConfig)
    assert isinstance(rebuilt, TrainTinyConfig)
    named = dataclasses.replace(trained, init_from=Path(trained.init_from).name) if trained.init_from else trained
    assert rebuilt.trajectory_key() == named.trajectory_key()
    if trained.init_from:  # a warm start is recorded by its digest (the file itself is not shipped)
        init = card["training"]["init_from"]
        assert init["file"] == Path(trained.init_from).name and len(init["sha256"]) == 64
        assert 0 < init["loaded"] <= init["total"]
    assert (SHIPPED.parent / "curves.png").stat().st_size > 0 and (SHIPPED.parent / "model_card.md").is_file()
    seeds = [s["seed"] for s in card["heldout_synthetic"]["per_scene"]]
    assert set(seeds) <= set(TEST_SEEDS) and set(seeds).isdisjoint(TRAIN_SEEDS)


# -------------------------------------------------------------------------------------- training


def _smoke(tmp: Path, pool_dir: Path, **overrides: object) -> TrainTinyConfig:
    return TrainTinyConfig.preset(
        "smoke", run_dir=str(tmp / "run"), out_dir=str(tmp / "out"), pool_dir=str(pool_dir), **overrides
    )


def test_smoke_training_lowers_the_loss_and_writes_a_card(tmp_path: Path, pool_dir: Path) -> None:
    cfg = _smoke(tmp_path, pool_dir)
    weights = train_tiny(cfg)
    assert weights == tmp_path / "out" / "sg_tiny.safetensors"
    card = json.loads((tmp_path / "out" / "model_card.json").read_text(encoding="utf-8"))
    assert card["training"]["steps_done"] == cfg.steps and "auc30" in card["heldout_synthetic"]["mean"]
    assert (tmp_path / "out" / "curves.png").is_file() and SGTinyAdapter(weights=weights).model.config == cfg.model
    # the trained network (last checkpoint) fits a fixed batch better than its initialisation
    torch.manual_seed(cfg.seed)
    initial = SGTiny(cfg.model)
    trained = SGTiny(cfg.model)
    ckpt = load_file(str(tmp_path / "run" / CHECKPOINT_FILE))
    trained.load_state_dict({k[6:]: v for k, v in ckpt.items() if k.startswith("model.")})
    pool = [
        load_pool_scene(s, pool_dir, width=128, height=96, n_views=cfg.scene_views) for s in range(cfg.n_train_scenes)
    ]
    batch = make_batch(
        pool,
        torch.Generator().manual_seed(99),
        batch_size=4,
        n_views=3,
        max_stride=2,
        photometric=0.0,
        patch_size=cfg.model.patch_size,
    )
    with torch.no_grad():
        before = sg_tiny_losses(initial(batch.images), batch, cfg)["total"]
        after = sg_tiny_losses(trained(batch.images), batch, cfg)["total"]
    assert float(after) < float(before)


def test_warm_start_records_the_file_and_its_lineage(tmp_path: Path, pool_dir: Path) -> None:
    first = train_tiny(_smoke(tmp_path / "a", pool_dir))
    cfg = _smoke(tmp_path / "b", pool_dir, init_from=str(first), steps=4, warmup_steps=1)
    train_tiny(cfg)
    card = json.loads((tmp_path / "b" / "out" / "model_card.json").read_text(encoding="utf-8"))
    init = card["training"]["init_from"]
    assert init["file"] == "sg_tiny.safetensors" and init["loaded"] == init["total"] > 0
    assert init["sha256"] == hashlib.sha256(first.read_bytes()).hexdigest()
    # the warm-start file's own recipe, read from its metadata, and this run's command line
    assert init["trained_with"].startswith("selfgeom train-tiny --preset full ") and init["trained_step"] > 0
    assert "--init-from" not in init["trained_with"] and "--steps 8" in init["trained_with"]
    assert "--init-from sg_tiny.safetensors" in card["training"]["command"]
    assert "--steps 4" in card["training"]["command"] and "--run-dir" not in card["training"]["command"]
    assert "trained with `selfgeom train-tiny" in (tmp_path / "b" / "out" / "model_card.md").read_text(encoding="utf-8")


def test_warm_start_into_a_new_module_trains_it_at_its_own_rate(tmp_path: Path, pool_dir: Path) -> None:
    # weights of an architecture without the match refinement, warm-started into one with it
    smoke_model = TrainTinyConfig.preset("smoke").model
    old = tmp_path / "old.safetensors"
    torch.manual_seed(0)
    save_weights(SGTiny(dataclasses.replace(smoke_model, fine_dim=0)), old)
    model = SGTiny(smoke_model)
    loaded = _warm_start(model, old)
    fresh = {k for k, _ in model.named_parameters()} - loaded
    assert fresh == {"fine_log_scale", *(f"fine_head.{i}.{k}" for i in (0, 2) for k in ("weight", "bias"))}
    groups = param_groups(model, loaded, 10.0)
    assert [g["lr_scale"] for g in groups] == [1.0, 10.0]
    by_id = {id(p): k for k, p in model.named_parameters()}
    assert {by_id[id(p)] for p in groups[1]["params"]} == fresh and len(groups[0]["params"]) == len(loaded)
    assert [g["lr_scale"] for g in param_groups(model, None, 10.0)] == [1.0]
    assert len(param_groups(model, {k for k, _ in model.named_parameters()}, 10.0)) == 1

    cfg = _smoke(tmp_path / "run", pool_dir, init_from=str(old), steps=3, warmup_steps=1, fresh_lr_scale=10.0)
    train_tiny(cfg)
    card = json.loads((tmp_path / "run" / "out" / "model_card.json").read_text(encoding="utf-8"))
    init = card["training"]["init_from"]
    assert init["loaded"] == init["total"] - len(fresh) and "--fresh-lr-scale 10.0" in card["training"]["command"]


def test_card_states_the_matching_memory_of_the_architecture() -> None:
    # 24^2 pairs x 192 cells x (192 coarse + 768 refinement candidates) float32 logits
    assert _matching_memory_note(SGTinyConfig()).endswith("Q = 768 positions): about 85 + 340 MB at 24 views")
    coarse_only = _matching_memory_note(SGTinyConfig(fine_dim=0))
    assert coarse_only.endswith("(P = 192 cells at 128x96): about 85 MB at 24 views")


def test_warm_start_lineage_of_an_older_trainer_is_kept_verbatim(tmp_path: Path) -> None:
    # weights whose recorded training config has a field this trainer no longer knows
    path = tmp_path / "old.safetensors"
    micro = SGTinyConfig.preset("micro")
    save_weights(SGTiny(micro), path, extra_metadata={"train_config": '{"gone": 1}', "train_step": "7"})
    record = _init_record(TrainTinyConfig.preset("smoke", model=micro.to_dict(), init_from=str(path)))
    assert record is not None and record["trained_with"] == 'train_tiny({"gone": 1})' and record["trained_step"] == 7


def _checkpoint_meta(path: Path) -> dict:
    with safe_open(str(path), framework="pt") as f:
        return json.loads(f.metadata()["meta"])


def test_resume_is_bit_identical(tmp_path: Path, pool_dir: Path) -> None:
    straight = _smoke(tmp_path / "a", pool_dir, stop_at_step=6)
    assert train_tiny(straight) == tmp_path / "a" / "run" / CHECKPOINT_FILE
    train_tiny(_smoke(tmp_path / "b", pool_dir, stop_at_step=3))
    train_tiny(_smoke(tmp_path / "b", pool_dir, stop_at_step=6))
    a = load_file(str(tmp_path / "a" / "run" / CHECKPOINT_FILE))
    b = load_file(str(tmp_path / "b" / "run" / CHECKPOINT_FILE))
    assert a.keys() == b.keys() and any(k.startswith("optim.") for k in a)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    hist_a, hist_b = (_checkpoint_meta(tmp_path / x / "run" / CHECKPOINT_FILE) for x in ("a", "b"))
    assert hist_a["step"] == hist_b["step"] == 6
    assert hist_a["history"] == hist_b["history"] and hist_a["val"] == hist_b["val"]
    with pytest.raises(ArtifactError, match="another training config"):
        train_tiny(_smoke(tmp_path / "b", pool_dir, stop_at_step=7, lr=1e-3))


# ------------------------------------------------------------------------------------ camera head


def test_a_fresh_camera_head_keeps_the_solved_cameras() -> None:
    torch.manual_seed(0)
    plain = SGTiny(MICRO).eval()
    headed = SGTiny(dataclasses.replace(MICRO, camera_head_depth=1)).eval()
    missing = headed.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("camera_head.") for k in missing)
    images = torch.rand(1, 3, 3, 96, 128, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = plain(images), headed(images)
    for f in dataclasses.fields(a):
        assert torch.equal(getattr(a, f.name), getattr(b, f.name)), f.name


def test_camera_correction_moves_every_view_but_the_reference() -> None:
    from selfgeom.geometry.so3 import axis_angle_to_rotmat
    from selfgeom.models.sg_tiny.model import apply_camera_correction

    gen = torch.Generator().manual_seed(2)
    cam = torch.eye(4, dtype=torch.float64).repeat(2, 3, 1, 1)
    cam[:, 1:, :3, 3] = torch.randn(2, 2, 3, generator=gen, dtype=torch.float64)
    corr = torch.randn(2, 3, 7, generator=gen, dtype=torch.float64) * 0.2
    out = apply_camera_correction(cam, corr)
    assert torch.equal(out[:, 0], cam[:, 0])
    R = axis_angle_to_rotmat(corr[:, 1:, :3])
    assert torch.allclose(out[:, 1:, :3, :3], R @ cam[:, 1:, :3, :3])
    assert torch.allclose(out[:, 1:, :3, 3], (R @ cam[:, 1:, :3, 3, None])[..., 0] + corr[:, 1:, 3:6])


def test_camera_head_attention_is_a_lora_target_that_reaches_the_poses() -> None:
    adapter = SGTinyAdapter(dataclasses.replace(MICRO, camera_head_depth=1), random_init=True, seed=0)
    names = resolve_target_modules(adapter.module, adapter.qkv_target_regex)
    assert "camera_head.blocks.0.attn.qkv" in names and len(names) == 3
    with torch.no_grad():  # a trained head: its last layer is no longer zero
        adapter.model.camera_head.out[-1].weight.normal_(std=0.05)
    from selfgeom.models.lora import LoRAConfig, inject_lora

    inject_lora(adapter.module, adapter.qkv_target_regex, LoRAConfig(r=2, alpha=2.0, dropout=0.0))
    inputs = adapter.preprocess(_images(3, 96, 128))
    out = adapter(inputs)
    out.cam_from_world[1:, :3, 3].sum().backward()
    grads = {n: p.grad for n, p in adapter.module.named_parameters() if "camera_head" in n and "lora_B" in n}
    assert grads and all(g is not None and float(g.abs().sum()) > 0 for g in grads.values())


def test_camera_head_trains_alone_on_cached_features(tmp_path: Path, pool_dir: Path) -> None:
    base_cfg = TrainTinyConfig.preset("smoke").model
    init = tmp_path / "init.safetensors"
    torch.manual_seed(0)
    save_weights(SGTiny(base_cfg), init)
    cfg = _smoke(
        tmp_path, pool_dir, init_from=str(init), model={**base_cfg.to_dict(), "camera_head_depth": 1},
        head_feature_clips=6, steps=6, val_every=3, checkpoint_every=3,
    )  # fmt: skip
    weights = train_tiny(cfg)
    trained = load_file(str(weights))
    start = load_file(str(init))
    assert all(torch.equal(trained[k], v) for k, v in start.items())  # the network stays frozen
    assert any(k.startswith("camera_head.") for k in trained)
    assert (tmp_path / "run" / "head_features.safetensors").is_file()
    card = json.loads((tmp_path / "out" / "model_card.json").read_text(encoding="utf-8"))
    assert card["training"]["steps_done"] == 6 and "--head-feature-clips 6" in card["training"]["command"]
    assert card["training"]["losses"].startswith("the camera head alone") and card["training"]["features_s"] > 0
    assert "computing the cached features" in (tmp_path / "out" / "model_card.md").read_text(encoding="utf-8")
    # the last checkpoint moved the head's output layer off zero
    ckpt = load_file(str(tmp_path / "run" / CHECKPOINT_FILE))
    assert float(ckpt["model.camera_head.out.2.weight"].abs().sum()) > 0
    with pytest.raises(ConfigError, match="head_feature_clips"):
        _smoke(tmp_path / "x", pool_dir, head_feature_clips=4)


def test_a_rewritten_model_card_keeps_its_release_history(tmp_path) -> None:
    from selfgeom.models.sg_tiny import train

    md = tmp_path / "model_card.md"
    assert train._kept_sections(md) == ""
    md.write_text("# sg-tiny\n\nold numbers\n\n## Releases\n\n1. first\n2. second\n", encoding="utf-8")
    assert train._kept_sections(md) == "## Releases\n\n1. first\n2. second\n"
    md.write_text("# sg-tiny\n\nno history\n", encoding="utf-8")
    assert train._kept_sections(md) == ""
    shipped = train._kept_sections(Path(train.__file__).parents[3] / "data" / "sg_tiny" / "model_card.md")
    assert shipped.startswith(train.KEPT_SECTION) and "fifth release" in shipped
