"""peft LoRA on an adapter's attention QKV linears: inject, freeze, count, save and load.

Injection uses ``peft.inject_adapter_in_model`` in place, so the adapter's own forward keeps
working. B is zero-initialised (peft's default), so right after injection the model's outputs
equal the base model's exactly; A is initialised from a fixed seed. Everything but the
``lora_`` parameters is frozen. Only weights, not biases, are adapted: a ``Linear(d, 3d)``
gains ``4·r·d`` parameters.

Saved adapters use peft's on-disk format: ``adapter_config.json`` plus
``adapter_model.safetensors`` with keys ``base_model.model.<module>.lora_{A,B}.weight``, which
``peft.PeftModel.from_pretrained`` also reads.

Large models are counted without memory by building them under
:func:`selfgeom.models.loading.meta_device_init`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.models.base import resolve_target_modules
from selfgeom.models.loading import meta_device_init, read_checkpoint
from selfgeom.schemas.config import StageConfig

__all__ = [
    "ADAPTER_CONFIG_FILE",
    "ADAPTER_WEIGHTS_FILE",
    "LoRAConfig",
    "LoRAReport",
    "count_lora_parameters",
    "inject_lora",
    "load_lora",
    "lora_parameters",
    "save_lora",
    "set_train_mode",
]

logger = logging.getLogger(__name__)

ADAPTER_CONFIG_FILE = "adapter_config.json"
ADAPTER_WEIGHTS_FILE = "adapter_model.safetensors"
_PEFT_PREFIX = "base_model.model."
_ADAPTER = "default"


@dataclasses.dataclass(frozen=True, kw_only=True)
class LoRAConfig(StageConfig):
    """LoRA hyper-parameters (defaults: the paper's r=64, alpha=64, dropout 0.1)."""

    r: int = 64
    """Rank of the update ``B A``."""
    alpha: float = 64.0
    """Scale numerator: the update is multiplied by ``alpha / r``."""
    dropout: float = 0.1
    """Dropout on the LoRA branch input (active in train mode only)."""
    seed: int = 0
    """Seed of the A initialisation."""

    def validate(self) -> None:
        if self.r < 1:
            raise ConfigError(f"LoRAConfig.r must be >= 1, got {self.r}")
        if self.alpha <= 0:
            raise ConfigError(f"LoRAConfig.alpha must be > 0, got {self.alpha}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"LoRAConfig.dropout must be in [0, 1), got {self.dropout}")


@dataclasses.dataclass(frozen=True)
class LoRAReport:
    """The resolved targets and parameter counts (store ``to_dict()`` with the run's artifacts)."""

    pattern: str
    target_modules: tuple[str, ...]
    trainable_params: int
    total_params: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"target_modules": list(self.target_modules)}


def _peft_config(cfg: LoRAConfig, pattern: str) -> Any:
    from peft import LoraConfig

    return LoraConfig(
        r=cfg.r,
        lora_alpha=cfg.alpha,
        lora_dropout=cfg.dropout,
        target_modules=pattern,
        bias="none",
        init_lora_weights=True,
    )


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The LoRA parameters of ``module`` (what the optimiser gets), in module order."""
    return [p for n, p in module.named_parameters() if ".lora_A." in n or ".lora_B." in n]


def set_train_mode(module: nn.Module) -> None:
    """Train mode for the LoRA dropout only: base dropout / batch-norm stay deterministic."""
    module.train()
    for name, m in module.named_modules():
        if "lora_" in name:
            continue
        if isinstance(m, (nn.Dropout, nn.Dropout1d, nn.Dropout2d, nn.Dropout3d, nn.modules.batchnorm._BatchNorm)):
            m.eval()


def _lora_layer_names(module: nn.Module) -> list[str]:
    from peft.tuners.lora import LoraLayer

    return [n for n, m in module.named_modules() if isinstance(m, LoraLayer)]


def _report(module: nn.Module, pattern: str, targets: list[str]) -> LoRAReport:
    return LoRAReport(
        pattern=pattern,
        target_modules=tuple(targets),
        trainable_params=sum(p.numel() for p in module.parameters() if p.requires_grad),
        total_params=sum(p.numel() for p in module.parameters()),
    )


def inject_lora(module: nn.Module, pattern: str, cfg: LoRAConfig) -> LoRAReport:
    """Inject LoRA into every module fully matching the anchored ``pattern``; freeze the rest.

    Raises:
        ConfigError: the pattern is unanchored, matches nothing or a non-Linear module, or
            ``module`` already has LoRA layers.
    """
    from peft import inject_adapter_in_model

    if _lora_layer_names(module):
        raise ConfigError(f"{type(module).__name__} already has LoRA layers; inject once")
    targets = resolve_target_modules(module, pattern)
    named = dict(module.named_modules())
    not_linear = [n for n in targets if not isinstance(named[n], nn.Linear)]
    if not_linear:
        raise ConfigError(f"LoRA targets must be nn.Linear; {pattern!r} also matches {not_linear[:4]}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        inject_adapter_in_model(_peft_config(cfg, pattern), module, adapter_name=_ADAPTER)
    injected = _lora_layer_names(module)
    if injected != targets:
        raise ConfigError(f"peft adapted {len(injected)} modules but {pattern!r} resolves to {len(targets)}")
    for p in module.parameters():
        p.requires_grad_(False)
    for p in lora_parameters(module):
        p.requires_grad_(True)
    report = _report(module, pattern, targets)
    logger.info(
        "LoRA r=%d alpha=%g on %d modules (%s): %d trainable of %d parameters",
        cfg.r, cfg.alpha, len(targets), pattern, report.trainable_params, report.total_params,
    )
    return report


def count_lora_parameters(build: Callable[[], nn.Module], pattern: str, cfg: LoRAConfig) -> LoRAReport:
    """Build a model on the meta device, inject LoRA and report the counts (no memory spent)."""
    with meta_device_init():
        module = build()
    return inject_lora(module, pattern, cfg)


def save_lora(module: nn.Module, directory: str | Path) -> Path:
    """Write the LoRA weights and config of ``module`` in peft's format; returns ``directory``."""
    from safetensors.torch import save_file

    peft_cfg = getattr(module, "peft_config", {}).get(_ADAPTER)
    if peft_cfg is None or not _lora_layer_names(module):
        raise ConfigError(f"{type(module).__name__} has no LoRA layers to save")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {
        _PEFT_PREFIX + n.replace(f".{_ADAPTER}.", "."): p.detach().cpu().contiguous()
        for n, p in module.named_parameters()
        if ".lora_A." in n or ".lora_B." in n
    }
    save_file(tensors, str(out / ADAPTER_WEIGHTS_FILE), metadata={"format": "pt"})
    peft_cfg.save_pretrained(str(out))
    return out


def load_lora(module: nn.Module, directory: str | Path) -> LoRAReport:
    """Load a saved adapter into ``module``: inject from its config if needed, then copy strictly.

    Raises:
        BadInputError: files missing or unreadable, or the weights do not match the targets.
        ConfigError: ``module`` already has LoRA layers of another rank or target set.
    """
    d = Path(directory)
    cfg_path = d / ADAPTER_CONFIG_FILE
    try:
        raw = json.loads(cfg_path.read_text(encoding="utf-8"))
        r, alpha, dropout, pattern = int(raw["r"]), float(raw["lora_alpha"]), float(raw["lora_dropout"]), raw[
            "target_modules"
        ]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BadInputError(f"unreadable LoRA adapter config: {exc}", path=cfg_path) from exc
    if not isinstance(pattern, str):
        raise BadInputError("adapter target_modules must be a regex string (saved by selfgeom)", path=cfg_path)
    cfg = LoRAConfig(r=r, alpha=alpha, dropout=dropout)
    if not _lora_layer_names(module):
        inject_lora(module, pattern, cfg)
    else:
        have = module.peft_config[_ADAPTER]
        if (have.r, have.target_modules) != (r, pattern):
            raise ConfigError(
                f"module has LoRA r={have.r} on {have.target_modules!r}; the saved adapter is r={r} on {pattern!r}"
            )
    state = read_checkpoint(d / ADAPTER_WEIGHTS_FILE, require_safetensors=True).state_dict
    expected = {
        _PEFT_PREFIX + n.replace(f".{_ADAPTER}.", "."): (n, p)
        for n, p in module.named_parameters()
        if ".lora_A." in n or ".lora_B." in n
    }
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    shapes = [k for k in set(state) & set(expected) if state[k].shape != expected[k][1].shape]
    if missing or unexpected or shapes:
        raise BadInputError(
            f"LoRA weights do not fit the model: missing {missing[:4]}, unexpected {unexpected[:4]}, "
            f"wrong shape {sorted(shapes)[:4]} ({len(missing)}/{len(unexpected)}/{len(shapes)})",
            path=d / ADAPTER_WEIGHTS_FILE, fix="load the adapter into the model it was trained on",
        )
    with torch.no_grad():
        for key, (_, p) in expected.items():
            p.copy_(state[key].to(dtype=p.dtype))
    return _report(module, pattern, _lora_layer_names(module))
