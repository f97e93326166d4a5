"""DA3 adapter on a randomly initialised da3-small at a small resolution (CPU, single thread)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file, save_model

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.geometry.camera import camera_centers, invert_pose, relative_pose
from selfgeom.geometry.conventions import da3_extrinsics_to_cam_from_world, in_first_camera_frame
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.models.base import ModelInput
from selfgeom.models.da3 import (
    DA3_ALLOWED_MISSING,
    DA3_QKV_REGEX,
    DA3Adapter,
    normalise_da3_input_cameras,
)
from selfgeom.models.lora import LoRAConfig, inject_lora, set_train_mode

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.skipif(
        importlib.util.find_spec("depth_anything_3") is None,
        reason="depth-anything-3 is not installed; see selfgeom.models.da3 for the install command",
    ),
]

LONG_SIDE = 140
N_VIEWS = 3  # >= 3 exercises DA3's reference-view reordering with strategy "first"


@pytest.fixture(scope="module")
def adapter() -> DA3Adapter:
    return DA3Adapter("da3-small", random_init=True, long_side=LONG_SIDE, seed=0)


@pytest.fixture(scope="module")
def inputs(adapter: DA3Adapter) -> ModelInput:
    rng = np.random.default_rng(0)
    return adapter.preprocess([rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(N_VIEWS)])


@pytest.fixture(scope="module")
def base_output(adapter: DA3Adapter, inputs: ModelInput) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        out = adapter(inputs)
    return {k: getattr(out, k) for k in ("cam_from_world", "K", "depth", "depth_conf")}


def test_forward_shapes_and_conventions(
    adapter: DA3Adapter, inputs: ModelInput, base_output: dict[str, torch.Tensor]
) -> None:
    h, w = inputs.input_hw
    assert (h, w) == (112, 140)
    assert adapter.name == "da3-small" and adapter.ref_view_strategy == "saddle_balanced"  # the official default
    assert not adapter.reference_view_is_first
    T, K, depth, conf = (base_output[k] for k in ("cam_from_world", "K", "depth", "depth_conf"))
    assert T.shape == (N_VIEWS, 4, 4) and K.shape == (N_VIEWS, 3, 3)
    assert depth.shape == (N_VIEWS, h, w) and conf.shape == (N_VIEWS, h, w)
    assert torch.equal(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(N_VIEWS, 4))
    R = T[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand(N_VIEWS, 3, 3), atol=1e-5, rtol=0)
    assert torch.equal(K[:, 0, 2], torch.full((N_VIEWS,), w / 2))
    assert torch.equal(K[:, 1, 2], torch.full((N_VIEWS,), h / 2))
    assert bool((depth > 0).all()) and bool((conf >= 1).all())
    # the adapter's output is DA3's own prediction (official reference-view strategy), w2c
    # extrinsics used as cam_from_world, re-expressed in camera 0's frame
    with torch.no_grad():
        raw = adapter.module(inputs.images, None, None, export_feat_layers=[], ref_view_strategy="saddle_balanced")
    assert torch.equal(T[0], torch.eye(4))
    assert torch.equal(T, in_first_camera_frame(da3_extrinsics_to_cam_from_world(raw["extrinsics"][0])))
    assert torch.equal(depth, raw["depth"][0]) and torch.equal(K, raw["intrinsics"][0])


def test_reference_view_strategy_reaches_the_network(inputs: ModelInput) -> None:
    first = DA3Adapter("da3-small", random_init=True, long_side=LONG_SIDE, seed=0, ref_view_strategy="first")
    assert first.reference_view_is_first
    seen: list[str] = []
    hook = first.module.register_forward_pre_hook(
        lambda _m, _a, kw: seen.append(kw["ref_view_strategy"]), with_kwargs=True
    )
    with torch.no_grad():
        out = first(inputs)
        raw = first.module(inputs.images, None, None, export_feat_layers=[], ref_view_strategy="first")
    hook.remove()
    assert seen[0] == "first"
    assert torch.equal(out.depth, raw["depth"][0])
    with pytest.raises(ConfigError, match="ref_view_strategy"):
        DA3Adapter("da3-small", device="meta", ref_view_strategy="last")


def test_forward_is_deterministic(
    adapter: DA3Adapter, inputs: ModelInput, base_output: dict[str, torch.Tensor]
) -> None:
    with torch.no_grad():
        again = adapter(inputs)
    assert torch.equal(again.depth, base_output["depth"])
    assert torch.equal(again.cam_from_world, base_output["cam_from_world"])


def test_input_cameras_are_normalised_like_the_da3_api() -> None:
    torch.manual_seed(0)
    R = axis_angle_to_rotmat(torch.randn(4, 3, dtype=torch.float64) * 0.3)
    centres = torch.tensor([[1.0, 2.0, 3.0], [2.0, 2.0, 3.0], [1.0, 5.0, 3.0], [1.0, 2.0, 9.0]], dtype=torch.float64)
    world_from_cam = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
    world_from_cam[:, :3, :3] = R.transpose(-1, -2)
    world_from_cam[:, :3, 3] = centres
    cam_from_world = invert_pose(world_from_cam)
    out = normalise_da3_input_cameras(cam_from_world)
    torch.testing.assert_close(out[0], torch.eye(4, dtype=torch.float64))
    # distances from camera 0: 0, 1, 3, 6 -> lower median 1 (torch.median); then 3 / 1
    dists = camera_centers(out).norm(dim=-1)
    torch.testing.assert_close(dists, torch.tensor([0.0, 1.0, 3.0, 6.0], dtype=torch.float64))
    rel_in = relative_pose(cam_from_world[2], cam_from_world[1])
    rel_out = relative_pose(out[2], out[1])
    torch.testing.assert_close(rel_out[:3, :3], rel_in[:3, :3])
    # all cameras within 0.1 of camera 0: the scale is clamped at 0.1
    small = cam_from_world.clone()
    small[:, :3, 3] *= 0.0
    small[:, :3, 3] += torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64)
    assert bool(camera_centers(normalise_da3_input_cameras(small)).norm(dim=-1).max() < 0.1 + 1e-9)
    with pytest.raises(ShapeError):
        normalise_da3_input_cameras(torch.eye(4))


def test_camera_conditioning_changes_the_prediction(
    adapter: DA3Adapter, inputs: ModelInput, base_output: dict[str, torch.Tensor]
) -> None:
    h, w = inputs.input_hw
    T = torch.eye(4).repeat(N_VIEWS, 1, 1)
    T[:, 0, 3] = torch.arange(N_VIEWS, dtype=torch.float32)
    K = torch.tensor([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]]).repeat(N_VIEWS, 1, 1)
    with torch.no_grad():
        out = adapter(inputs, cam_from_world=T, K=K)
    assert out.depth.shape == (N_VIEWS, h, w)
    assert not torch.equal(out.depth, base_output["depth"])
    with pytest.raises(ConfigError, match="both"):
        adapter(inputs, cam_from_world=T)
    with pytest.raises(ShapeError):
        adapter(inputs, cam_from_world=T[:2], K=K[:2])


def test_bad_inputs_are_refused(adapter: DA3Adapter) -> None:
    odd = ModelInput(images=torch.zeros(1, 2, 3, 100, 140), original_hw=((100, 140),) * 2, input_hw=(100, 140))
    with pytest.raises(BadInputError, match="multiples of 14"):
        adapter(odd)
    with pytest.raises(BadInputError, match="grayscale"):
        adapter.preprocess([np.zeros((48, 64), np.uint8)])


def test_non_finite_outputs_are_detected(adapter: DA3Adapter, inputs: ModelInput) -> None:
    w = adapter.module.head.scratch.output_conv2[0].weight
    saved = w.detach().clone()
    try:
        with torch.no_grad():
            w.fill_(float("nan"))
            with pytest.raises(BadInputError, match=r"model output depth has \d+ non-finite values"):
                adapter(inputs)
    finally:
        with torch.no_grad():
            w.copy_(saved)


def _save_da3_dir(adapter: DA3Adapter, d: Path, model_name: str) -> Path:
    """A hub-style DA3 directory: ``model.``-prefixed keys, shared tensors stored once."""
    d.mkdir()
    wrapper = torch.nn.Module()
    wrapper.model = adapter.module
    save_model(wrapper, str(d / "model.safetensors"))  # drops the shared LayerNorm aliases
    (d / "config.json").write_text(json.dumps({"model_name": model_name}))
    return d


def test_strict_loading_round_trip(adapter: DA3Adapter, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import selfgeom.models.loading as loading

    d = _save_da3_dir(adapter, tmp_path / "w", "da3-small")
    built_on = []
    real = loading.build_network
    monkeypatch.setattr(loading, "build_network", lambda b, *, device, seed: built_on.append(device) or real(
        b, device=device, seed=seed))  # fmt: skip
    other = DA3Adapter("da3-small", weights=d, long_side=LONG_SIDE)
    assert built_on == [torch.device("meta")]  # no random copy: the checkpoint's tensors become the weights
    assert not any(t.is_meta for t in other.module.state_dict().values())
    ref, got = adapter.module.state_dict(), other.module.state_dict()
    assert all(torch.equal(ref[k], got[k]) for k in ref)
    # the six aux LayerNorm aliases are the only keys safetensors drops, and they load through the alias
    assert set(ref) - {k[len("model.") :] for k in load_file(str(d / "model.safetensors"))} == DA3_ALLOWED_MISSING


def test_wrong_weights_are_refused(adapter: DA3Adapter, tmp_path: Path) -> None:
    state = adapter.module.state_dict()
    some = {k: state[k] for k in sorted(state)[:20]}
    large = tmp_path / "large"
    large.mkdir()
    save_file({"model." + k: v for k, v in some.items()}, str(large / "model.safetensors"))
    (large / "config.json").write_text(json.dumps({"model_name": "da3-large"}))
    with pytest.raises(BadInputError, match="weights are for 'da3-large', not 'da3-small'"):
        DA3Adapter("da3-small", weights=large, long_side=LONG_SIDE)
    nested = tmp_path / "nested"  # DA3NESTED checkpoints prefix the any-view branch with model.da3.
    nested.mkdir()
    save_file({"model.da3." + k: v for k, v in some.items()}, str(nested / "model.safetensors"))
    with pytest.raises(BadInputError, match="another model"):
        DA3Adapter("da3-small", weights=nested, long_side=LONG_SIDE)
    pk = tmp_path / "pickle"
    pk.mkdir()
    torch.save(some, pk / "model.pth")
    with pytest.raises(BadInputError, match="safetensors"):
        DA3Adapter("da3-small", weights=pk, long_side=LONG_SIDE)


def test_lora_zero_init_equality_and_gradients_reach_every_lora_parameter(
    adapter: DA3Adapter, inputs: ModelInput, base_output: dict[str, torch.Tensor]
) -> None:
    # runs last in this module: it injects LoRA into the shared adapter
    report = inject_lora(adapter.module, adapter.qkv_target_regex, LoRAConfig(r=64, alpha=64.0, dropout=0.1))
    assert report.trainable_params == 1_179_648
    assert report.target_modules == tuple(f"backbone.pretrained.blocks.{i}.attn.qkv" for i in range(12))
    assert report.total_params == 34_299_463 + 1_179_648
    with torch.no_grad():
        out = adapter(inputs)
    for k, v in base_output.items():
        assert torch.equal(getattr(out, k), v), k
    adapter.module.train()
    try:
        out = adapter(inputs)
        loss = out.depth.log().mean() + out.cam_from_world[:, :3, 3].square().sum() + out.K[:, 0, 0].log().mean()
        loss.backward()
        params = dict(adapter.module.named_parameters())
        lora = {n: p for n, p in params.items() if "lora_" in n}
        assert len(lora) == 24 and {n for n, p in params.items() if p.requires_grad} == set(lora)
        for n, p in lora.items():
            assert p.grad is not None, n
            if "lora_B" in n:
                assert bool(p.grad.abs().sum() > 0), n
        with torch.no_grad():
            for n, p in lora.items():
                if "lora_B" in n:
                    p.normal_(0.0, 1e-3)
        adapter.module.zero_grad()
        out = adapter(inputs)
        (out.depth.log().mean() + out.cam_from_world[:, :3, 3].square().sum()).backward()
        for n, p in lora.items():
            assert bool(p.grad.abs().sum() > 0), n
        assert all(p.grad is None for n, p in params.items() if "lora_" not in n)
    finally:
        adapter.module.eval()


def test_checkpointing_keeps_outputs_and_gradients_and_saves_less(inputs: ModelInput) -> None:
    """Train-mode checkpointing of the backbone blocks and the head per frame (the default)."""
    results = {}
    for checkpointing in (False, True):
        adapter = DA3Adapter("da3-small", random_init=True, long_side=LONG_SIDE, seed=0, checkpointing=checkpointing)
        inject_lora(adapter.module, adapter.qkv_target_regex, LoRAConfig(dropout=0.1))
        with torch.no_grad():
            for n, p in adapter.module.named_parameters():
                if "lora_B" in n:
                    p.fill_(1e-3)
        set_train_mode(adapter.module)
        saved: dict[int, int] = {}

        def pack(t: torch.Tensor, saved: dict[int, int] = saved) -> torch.Tensor:
            if not isinstance(t, torch.nn.Parameter):
                saved[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
            return t

        torch.manual_seed(0)  # the LoRA dropout masks
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            out = adapter(inputs)
        loss = out.depth.log().mean() + out.cam_from_world[:, :3, 3].square().sum()
        params = [p for p in adapter.module.parameters() if p.requires_grad]
        grads = torch.autograd.grad(loss, params)
        results[checkpointing] = (out, torch.cat([g.flatten() for g in grads]), sum(saved.values()))
    (out_a, g_a, saved_a), (out_b, g_b, saved_b) = results[False], results[True]
    for k in ("cam_from_world", "K", "depth", "depth_conf"):
        torch.testing.assert_close(getattr(out_b, k), getattr(out_a, k), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(g_b, g_a, rtol=1e-3, atol=1e-6)
    assert saved_b < saved_a / 3


@pytest.mark.parametrize(
    ("variant", "count", "modules"),
    [("da3-base", 2_359_296, 12), ("da3-large", 6_291_456, 24), ("da3-giant", 15_728_640, 40)],
)
def test_table_vii_lora_counts_on_the_meta_device(variant: str, count: int, modules: int) -> None:
    meta = DA3Adapter(variant, device="meta")
    assert all(p.is_meta for p in meta.module.parameters())
    report = inject_lora(meta.module, DA3_QKV_REGEX, LoRAConfig(r=64))
    assert report.trainable_params == count
    assert len(report.target_modules) == modules
    with pytest.raises(ConfigError, match="meta-device"):
        meta(ModelInput(images=torch.zeros(1, 1, 3, 28, 28), original_hw=((28, 28),), input_hw=(28, 28)))


def test_constructor_errors() -> None:
    with pytest.raises(ConfigError, match="depth-anything/DA3-SMALL"):
        DA3Adapter("da3-small")
    with pytest.raises(ConfigError, match="unknown DA3 variant"):
        DA3Adapter("da3-huge", random_init=True)
    with pytest.raises(ConfigError, match="meta-device"):
        DA3Adapter("da3-small", weights="x", device="meta")
