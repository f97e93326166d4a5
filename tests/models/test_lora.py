"""LoRA injection, freezing, counts, zero-init equality, gradients, save/load (peft format)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.models.lora import (
    ADAPTER_CONFIG_FILE,
    ADAPTER_WEIGHTS_FILE,
    LoRAConfig,
    count_lora_parameters,
    inject_lora,
    load_lora,
    lora_parameters,
    save_lora,
)

QKV = r"^blocks\.\d+\.attn\.qkv$"


class Attn(nn.Module):
    def __init__(self, d: int) -> None:
        super().__init__()
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(3 * d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(torch.tanh(self.qkv(x)))


class Block(nn.Module):
    def __init__(self, d: int) -> None:
        super().__init__()
        self.attn = Attn(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.attn(x)


class Tiny(nn.Module):
    """Blocks with fused qkv plus a head whose ``attn.qkv`` must not be adapted."""

    def __init__(self, d: int = 16, depth: int = 3) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([Block(d) for _ in range(depth)])
        self.head = Block(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for b in self.blocks:
            x = b(x)
        return self.head(x)


def _tiny(seed: int = 0, d: int = 16) -> Tiny:
    torch.manual_seed(seed)
    return Tiny(d)


def _x() -> torch.Tensor:
    return torch.randn(5, 16, generator=torch.Generator().manual_seed(1))


def test_counts_targets_and_freezing() -> None:
    net = _tiny()
    total_before = sum(p.numel() for p in net.parameters())
    report = inject_lora(net, QKV, LoRAConfig(r=4, alpha=8.0, dropout=0.0))
    assert report.target_modules == ("blocks.0.attn.qkv", "blocks.1.attn.qkv", "blocks.2.attn.qkv")
    assert report.trainable_params == 3 * 4 * 4 * 16  # 4 r d per Linear(d, 3d)
    assert report.total_params == total_before + report.trainable_params
    trainable = {n for n, p in net.named_parameters() if p.requires_grad}
    assert trainable == {f"blocks.{i}.attn.qkv.lora_{ab}.default.weight" for i in range(3) for ab in "AB"}
    assert len(lora_parameters(net)) == 6
    assert not any("lora" in n for n, _ in net.head.named_parameters())
    assert report.to_dict()["target_modules"] == list(report.target_modules)


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_zero_initialised_b_gives_exactly_the_base_output(mode: str) -> None:
    net = _tiny()
    getattr(net, mode)()
    base = net(_x())
    inject_lora(net, QKV, LoRAConfig(r=4, dropout=0.5))
    getattr(net, mode)()
    assert torch.equal(net(_x()), base)
    assert all(not bool(p.any()) for n, p in net.named_parameters() if "lora_B" in n)


def test_backward_reaches_every_lora_parameter() -> None:
    net = _tiny()
    inject_lora(net, QKV, LoRAConfig(r=4, dropout=0.0))
    net.train()
    net(_x()).square().mean().backward()
    for n, p in net.named_parameters():
        if "lora_B" in n:
            assert p.grad is not None and bool(p.grad.abs().sum() > 0), n
        elif "lora_A" in n:
            assert p.grad is not None and not bool(p.grad.any()), n  # B = 0 blocks A's gradient
        else:
            assert p.grad is None, n
    with torch.no_grad():
        for n, p in net.named_parameters():
            if "lora_B" in n:
                p.normal_(0.0, 0.1)
    net.zero_grad()
    net(_x()).square().mean().backward()
    assert all(bool(p.grad.abs().sum() > 0) for p in lora_parameters(net))


def test_a_initialisation_is_seeded() -> None:
    a, b, c = _tiny(), _tiny(), _tiny()
    inject_lora(a, QKV, LoRAConfig(r=4, seed=3))
    inject_lora(b, QKV, LoRAConfig(r=4, seed=3))
    inject_lora(c, QKV, LoRAConfig(r=4, seed=4))
    pa, pb, pc = lora_parameters(a), lora_parameters(b), lora_parameters(c)
    assert all(torch.equal(x, y) for x, y in zip(pa, pb, strict=True))
    assert not torch.equal(pa[0], pc[0])


def test_bad_patterns_and_double_injection() -> None:
    with pytest.raises(ConfigError, match="must be anchored"):
        inject_lora(_tiny(), r"blocks\.\d+\.attn\.qkv", LoRAConfig(r=4))
    with pytest.raises(ConfigError, match="matches no module"):
        inject_lora(_tiny(), r"^backbone\.blocks\.\d+\.attn\.qkv$", LoRAConfig(r=4))
    with pytest.raises(ConfigError, match=r"must be nn\.Linear"):
        inject_lora(_tiny(), r"^blocks\.\d+\.attn$", LoRAConfig(r=4))
    with pytest.raises(ConfigError, match="not a valid regex"):
        inject_lora(_tiny(), r"^blocks\.(\d+$", LoRAConfig(r=4))
    net = _tiny()
    inject_lora(net, QKV, LoRAConfig(r=4))
    with pytest.raises(ConfigError, match="already has LoRA"):
        inject_lora(net, QKV, LoRAConfig(r=4))


def test_config_validation_and_round_trip() -> None:
    cfg = LoRAConfig.from_dict({"r": 8, "alpha": 16, "dropout": 0.0})
    assert cfg == LoRAConfig(r=8, alpha=16.0, dropout=0.0)
    assert LoRAConfig.from_dict(cfg.to_dict()) == cfg
    assert LoRAConfig() == LoRAConfig(r=64, alpha=64.0, dropout=0.1, seed=0)
    for bad in ({"r": 0}, {"alpha": 0.0}, {"dropout": 1.0}, {"rank": 4}):
        with pytest.raises(ConfigError):
            LoRAConfig.from_dict(bad)


def _trained(seed: int = 0) -> Tiny:
    net = _tiny()
    inject_lora(net, QKV, LoRAConfig(r=4, alpha=8.0))
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed)
        for p in lora_parameters(net):
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return net.eval()


def test_save_load_round_trip_and_peft_reads_the_files(tmp_path: Path) -> None:
    from peft import PeftModel

    net = _trained()
    save_lora(net, tmp_path / "lora")
    assert (tmp_path / "lora" / ADAPTER_CONFIG_FILE).is_file()
    assert (tmp_path / "lora" / ADAPTER_WEIGHTS_FILE).is_file()
    fresh = _tiny()
    report = load_lora(fresh, tmp_path / "lora")
    assert report.trainable_params == 3 * 4 * 4 * 16
    fresh.eval()
    assert torch.equal(fresh(_x()), net(_x()))
    assert not torch.equal(fresh(_x()), _tiny()(_x()))
    # loading into a module that already carries the same (untrained) LoRA copies the weights
    same = _tiny()
    inject_lora(same, QKV, LoRAConfig(r=4, alpha=8.0))
    load_lora(same, tmp_path / "lora")
    assert torch.equal(same.eval()(_x()), net(_x()))
    peft_model = PeftModel.from_pretrained(_tiny(), str(tmp_path / "lora")).eval()
    assert torch.equal(peft_model(_x()), net(_x()))


def test_load_refuses_mismatched_adapters(tmp_path: Path) -> None:
    save_lora(_trained(), tmp_path / "lora")
    with pytest.raises(BadInputError, match="do not fit"):
        load_lora(_tiny(d=8), tmp_path / "lora")
    other = _tiny()
    inject_lora(other, QKV, LoRAConfig(r=2))
    with pytest.raises(ConfigError, match="r=2"):
        load_lora(other, tmp_path / "lora")
    with pytest.raises(BadInputError, match="unreadable LoRA adapter config"):
        load_lora(_tiny(), tmp_path / "missing")
    with pytest.raises(ConfigError, match="no LoRA layers"):
        save_lora(_tiny(), tmp_path / "empty")


def test_counting_on_the_meta_device_spends_no_memory() -> None:
    report = count_lora_parameters(lambda: Tiny(d=1024, depth=24), QKV, LoRAConfig(r=64))
    assert report.trainable_params == 24 * 4 * 64 * 1024 == 6_291_456
    assert len(report.target_modules) == 24
