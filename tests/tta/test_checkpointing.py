"""TTA through a model that uses activation checkpointing in train mode, as VGGT and π3 do.

The module below wraps its LoRA-targeted block in non-reentrant ``torch.utils.checkpoint`` while
training (VGGT's aggregator and π3's encoder do the same), and peft LoRA with dropout 0.1 sits
inside the checkpointed block: the backward recomputes the block and must see the same modules in
the same mode as the forward. The loop once switched to eval mode before the backward: π3 failed
with a ``CheckpointError`` on the first step, and this block (whose eval recomputation saves as many
tensors) got silently wrong gradients, the LoRA dropout missing from the recomputation. The batched (vmapped) per-loss backward cannot replay the dropout inside vmap and is
switched off once per run.
"""

from __future__ import annotations

import logging

import pytest
import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

import selfgeom.tta.gd as gd_module
from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene
from selfgeom.datasets.synthetic.correspondences import gt_correspondences
from selfgeom.models.base import InputRule, ModelInput, VFMAdapter, VFMOutput
from selfgeom.models.lora import LoRAConfig, inject_lora, lora_parameters
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.gd import per_loss_gradients
from selfgeom.tta.loop import FileCheckpoint, run_tta
from selfgeom.tta.objectives import MatchPair, TTAScene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class _Block(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.qkv = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.tanh(self.qkv(x))


class _CheckpointedNet(nn.Module):
    """Per-pixel depth from an embedding and one residual block, checkpointed in train mode."""

    def __init__(self, dim: int = 8) -> None:
        super().__init__()
        self.embed = nn.Linear(3, dim)
        self.block = _Block(dim)
        self.head = nn.Linear(dim, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.embed(images.permute(0, 2, 3, 1))
        x = checkpoint(self.block, x, use_reentrant=False) if self.training else self.block(x)
        return 1.0 + nn.functional.softplus(self.head(x)[..., 0])


class _CheckpointAdapter(VFMAdapter):
    """The GT cameras of a synthetic scene with the network's depth (scaled by 2 + its mean)."""

    name = "checkpointed"
    reference_view_is_first = True
    qkv_target_regex = r"^block\.qkv$"
    input_rule = InputRule(long_side=128, multiple=16, normalisation="unit")

    def __init__(self, cam_from_world: torch.Tensor, K: torch.Tensor) -> None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            self._net = _CheckpointedNet().eval()
        self._cam = cam_from_world.float()
        self._K = K.float()

    @property
    def module(self) -> nn.Module:
        return self._net

    def load_weights(self, path):  # pragma: no cover - random init only
        raise NotImplementedError

    def forward(self, inputs: ModelInput) -> VFMOutput:
        depth = self._net(inputs.images[0])
        n = depth.shape[0]
        views = self._views(inputs)
        cam = self._cam[views]
        t = cam[:, :3, 3:] * (2.0 + depth.mean())
        cam = torch.cat([torch.cat([cam[:, :3, :3], t], dim=2), cam[:, 3:]], dim=1)
        return VFMOutput(
            cam_from_world=cam, K=self._K.expand(n, 3, 3).clone(), depth=depth, depth_conf=torch.ones_like(depth)
        )

    def _views(self, inputs: ModelInput) -> list[int]:
        """Which scene views the input holds (the loop passes subsets)."""
        return [int(torch.argmin(((self._all - im) ** 2).flatten(1).sum(1))) for im in inputs.images[0]]


@pytest.fixture(scope="module")
def scene():
    synth = generate_scene(
        SyntheticSceneConfig(trajectory="orbit", n_views=4, width=128, height=96, seed=200010, n_objects=6)
    )
    pairs = []
    for i, j in [(0, 1), (1, 2), (2, 3), (0, 2)]:
        c = gt_correspondences(synth, i, j, max_points=200, seed=i * 10 + j)
        pairs.append(
            MatchPair(i=i, j=j, uv_i=c.uv_i_px.float(), uv_j=c.uv_j_px.float(),
                      keep=torch.ones(c.uv_i_px.shape[0], dtype=torch.bool))
        )  # fmt: skip
    cam = synth.cam_from_world @ torch.linalg.inv(synth.cam_from_world[:1])
    adapter = _CheckpointAdapter(cam, synth.K)
    inputs = adapter.preprocess([v.rgb.numpy() for v in synth.views])
    adapter._all = inputs.images[0]
    unit = inputs.images[0].clone()
    tta_scene = TTAScene(scene="s", view_names=tuple(f"v{k}" for k in range(4)), pairs=tuple(pairs), images=unit)
    return adapter, inputs, tta_scene


def _config(iterations: int = 3) -> TTAConfig:
    return TTAConfig.preset(
        "paper",
        lora={"r": 4, "alpha": 4.0, "dropout": 0.1},
        optim={"iterations": iterations, "lr": 1e-2},
        checkpoint_every=2,
        guard={"enabled": False},
        losses={"min_matches": 4},
        refilter=False,
    )


def test_tta_runs_through_a_checkpointed_model_with_lora_dropout(scene) -> None:
    adapter, inputs, tta_scene = scene
    base_before = {n: p.detach().clone() for n, p in adapter.module.named_parameters()}
    with torch.no_grad():
        baseline = adapter(inputs)
    modes: list[bool] = []  # the block's mode at each run: the forward and each backward's recomputation
    hook = adapter.module.block.register_forward_pre_hook(lambda m, _: modes.append(m.training))
    try:
        result = run_tta(adapter, inputs, tta_scene, _config(), baseline=baseline)
    finally:
        hook.remove()
    assert len(result.history) == 3
    assert len(modes) > 2 * len(result.history) and all(modes), modes
    assert [r["skipped"] for r in result.history] == [None, None, None]
    assert all(r["grad_norm"] > 0 for r in result.history)
    assert not adapter.module.training  # eval mode again after the loop
    lora = {n: p for n, p in adapter.module.named_parameters() if "lora_" in n}
    moved = [n for n, p in lora.items() if "lora_B" in n and float(p.abs().max()) > 0]
    assert moved, "LoRA B never left zero"
    for name, before in base_before.items():
        after = dict(adapter.module.named_parameters())[name.replace("qkv.", "qkv.base_layer.")]
        assert torch.equal(after, before), name


def test_batched_backward_is_switched_off_once_per_parameter_set(scene, caplog, monkeypatch) -> None:
    adapter, inputs, _ = scene
    net = _CheckpointedNet()
    inject_lora(net, r"^block\.qkv$", LoRAConfig(r=2, alpha=2.0, dropout=0.1))
    net.train()
    params = lora_parameters(net)
    tries = []
    real = gd_module._batched
    monkeypatch.setattr(gd_module, "_batched", lambda *a, **k: tries.append(1) or real(*a, **k))

    def losses() -> dict[str, torch.Tensor]:
        depth = net(inputs.images[0])
        return {"a": depth.mean(), "b": (depth**2).mean(), "c": depth.std()}

    with caplog.at_level(logging.WARNING, logger="selfgeom.tta.gd"):
        first = per_loss_gradients(losses(), params, batched=True)
        second = per_loss_gradients(losses(), params, batched=True)
    assert len(tries) == 1  # the second call went straight to one backward per loss
    warnings = [r for r in caplog.records if "batched per-loss backward" in r.getMessage()]
    assert len(warnings) == 1 and "vmap" in warnings[0].getMessage()
    assert set(first) == set(second) == {"a", "b", "c"}
    assert all(bool(torch.isfinite(g).all()) and float(g.norm()) > 0 for g in first.values())
    # a new parameter set (another run) tries the batched backward again
    other = _CheckpointedNet()
    inject_lora(other, r"^block\.qkv$", LoRAConfig(r=2, alpha=2.0, dropout=0.1))
    other.train()
    depth = other(inputs.images[0])
    per_loss_gradients({"a": depth.mean(), "b": depth.std()}, lora_parameters(other), batched=True)
    assert len(tries) == 2


def test_resume_state_holds_the_rng_of_every_device_in_use(scene, tmp_path) -> None:
    adapter, inputs, tta_scene = scene
    fresh = _CheckpointAdapter(adapter._cam, adapter._K)
    fresh._all = adapter._all
    with torch.no_grad():
        baseline = fresh(inputs)
    run_tta(fresh, inputs, tta_scene, _config(), baseline=baseline, checkpoint=FileCheckpoint(tmp_path))
    state = FileCheckpoint(tmp_path).load()
    assert state is not None and state["next_iteration"] == 2
    assert isinstance(state["rng_torch"], torch.Tensor)
    if not torch.cuda.is_available():
        assert state["rng_cuda"] == []


def test_checkpoint_in_train_mode_keeps_names_and_gradients_and_frees_the_model() -> None:
    import gc
    import weakref

    from selfgeom.models.base import checkpoint_in_train_mode

    def build() -> nn.Sequential:
        torch.manual_seed(0)
        return nn.Sequential(_Block(4), _Block(4), nn.Linear(4, 1))

    plain, wrapped = build(), build()
    checkpoint_in_train_mode([wrapped[0], wrapped[1]])
    assert list(wrapped.state_dict()) == list(plain.state_dict())
    calls: list[bool] = []
    wrapped[0].qkv.register_forward_pre_hook(lambda m, _: calls.append(torch.is_grad_enabled()))
    x = torch.randn(5, 4, requires_grad=True)
    plain.train()
    wrapped.train()
    g_plain = torch.autograd.grad(plain(x).sum(), [x, *plain.parameters()])
    g_wrapped = torch.autograd.grad(wrapped(x).sum(), [x, *wrapped.parameters()])
    assert len(calls) == 2  # the forward and its recomputation in the backward
    for a, b in zip(g_plain, g_wrapped, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    wrapped.eval()
    with torch.no_grad():
        assert torch.equal(wrapped(x), plain.eval()(x))
    ref = weakref.ref(wrapped)
    gc.disable()
    try:
        del wrapped
        assert ref() is None  # freed by reference counting: no cycle through the wrapper
    finally:
        gc.enable()


class _FrameHead(nn.Module):
    """A DPT-like head: ``forward`` chunks the frames and ``_forward_impl`` runs per chunk."""

    def __init__(self) -> None:
        super().__init__()
        self.conv0 = nn.Conv2d(2, 16, 3, padding=1)
        self.conv1 = nn.Conv2d(16, 1, 3, padding=1)
        self.chunks: list[int] = []

    def forward(self, x: torch.Tensor, *, scale: float = 1.0, chunk_size: int = 8) -> torch.Tensor:
        if chunk_size >= x.shape[0]:
            return self._forward_impl(x, scale)
        return torch.cat([self._forward_impl(x[s : s + chunk_size], scale) for s in range(0, len(x), chunk_size)])

    def _forward_impl(self, x: torch.Tensor, scale: float) -> torch.Tensor:
        self.chunks.append(x.shape[0])
        return scale * self.conv1(torch.relu(self.conv0(x)))


def _saved_bytes(head: nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """``head(x, scale=2)`` and the bytes of the non-parameter tensors its graph saves for the backward."""
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        if not isinstance(t, nn.Parameter):
            seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = head(x, scale=2.0)
    return out, sum(seen.values())


def test_checkpoint_frames_in_train_mode_runs_one_frame_at_a_time_with_the_same_gradients() -> None:
    import gc
    import weakref

    from selfgeom.models.base import checkpoint_frames_in_train_mode

    torch.manual_seed(0)
    plain = _FrameHead()
    wrapped = _FrameHead()
    wrapped.load_state_dict(plain.state_dict())
    checkpoint_frames_in_train_mode(wrapped, "chunk_size")
    checkpoint_frames_in_train_mode(wrapped, "chunk_size")  # idempotent
    assert list(wrapped.state_dict()) == list(plain.state_dict())
    x = torch.randn(4, 2, 16, 12, requires_grad=True)
    plain.train()
    wrapped.train()
    out_plain, saved_plain = _saved_bytes(plain, x)
    out_wrapped, saved_wrapped = _saved_bytes(wrapped, x)
    assert plain.chunks == [4] and wrapped.chunks == [1, 1, 1, 1]
    # the graph keeps no per-frame feature maps: at most the frames themselves
    assert saved_wrapped <= x.numel() * x.element_size()
    assert saved_wrapped < saved_plain / 4
    torch.testing.assert_close(out_wrapped, out_plain)
    g_plain = torch.autograd.grad(out_plain.square().sum(), [x, *plain.parameters()])
    g_wrapped = torch.autograd.grad(out_wrapped.square().sum(), [x, *wrapped.parameters()])
    assert wrapped.chunks == [1] * 8  # each frame recomputed in the backward
    for a, b in zip(g_plain, g_wrapped, strict=True):
        torch.testing.assert_close(a, b)
    # eval mode and no_grad: the head's own chunking, nothing recomputed
    wrapped.chunks.clear()
    with torch.no_grad():
        wrapped(x, chunk_size=3)
        wrapped.eval()
        assert torch.equal(wrapped(x), plain.eval()(x))
    assert wrapped.chunks == [3, 1, 4]
    ref = weakref.ref(wrapped)
    gc.disable()
    try:
        del wrapped
        assert ref() is None  # no reference cycle through the subclass
    finally:
        gc.enable()
