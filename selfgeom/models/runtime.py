"""Where and how a model runs: its device, its autocast precision and adapter options given as text.

- ``device``: ``"auto"`` (CUDA when torch sees a GPU, else the CPU), ``"cpu"``, ``"cuda"`` or
  ``"cuda:N"``.
- ``precision``: ``"auto"`` is what the model's official inference code uses on that device: bf16
  autocast on CUDA for VGGT, π3 and DA3 (fp16 on GPUs without bf16, as their demos choose), fp32 on
  the CPU and for sg-tiny (trained and shipped in fp32); ``"fp32"`` and ``"bf16"`` force one
  (bf16 autocast also runs on the CPU, e.g. to test it).
- model options: ``KEY=VALUE`` strings (``--model-options long_side=252``) for the adapter's
  keyword arguments; a value is read as JSON when it parses (``252``, ``0.5``, ``true``,
  ``null``), else kept as text (``ref_view_strategy=first``).

Stage keys hold :func:`runtime_key`: the device *type* and the resolved precision, so ``auto`` on
a CPU-only machine and ``cpu`` share their artifacts (and ``cuda:0`` / ``cuda:1`` theirs), while a
CPU and a CUDA run, whose numbers differ, do not; the options are parsed and sorted, so their order
on the command line does not matter.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import torch

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig

__all__ = [
    "OFFICIAL_AUTOCAST_MODELS",
    "AllViewsConfig",
    "ModelRunConfig",
    "Precision",
    "RuntimeConfig",
    "autocast_dtype",
    "canonical_model_options",
    "check_adapter_options",
    "keyed_config",
    "parse_model_options",
    "precision_name",
    "resolve_device",
    "runtime_key",
]

logger = logging.getLogger(__name__)

Precision = Literal["auto", "fp32", "bf16"]

OFFICIAL_AUTOCAST_MODELS = frozenset(
    {"vggt", "pi3", "pi3x", "da3-small", "da3-base", "da3-large", "da3-giant"}
)
"""Models whose official inference runs under bf16 autocast on CUDA (VGGT's and π3's demos, DA3's API)."""

_DTYPE_NAMES = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}


def resolve_device(device: str | torch.device) -> torch.device:
    """The torch device ``device`` names; ``"auto"`` is CUDA when available, else the CPU."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"device {device!r} is not a torch device; use auto, cpu, cuda or cuda:N") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} but torch sees no CUDA device; use --device auto or cpu")
    return dev


def autocast_dtype(model: str, precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of ``model``'s forward on ``device`` (None: plain fp32)."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision != "auto":
        raise ConfigError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    if device.type != "cuda" or model not in OFFICIAL_AUTOCAST_MODELS:
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def precision_name(dtype: torch.dtype | None) -> str:
    """``"fp32"``, ``"bf16"`` or ``"fp16"``."""
    return "fp32" if dtype is None else _DTYPE_NAMES[dtype]


def _parse_value(text: str) -> Any:
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return text
    return value if value is None or isinstance(value, (bool, int, float, str)) else text


def parse_model_options(options: Sequence[str]) -> dict[str, Any]:
    """``("long_side=252", "ref_view_strategy=first")`` -> ``{"long_side": 252, ...}``."""
    out: dict[str, Any] = {}
    for item in options:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ConfigError(f"model option {item!r} is not KEY=VALUE (e.g. long_side=252)")
        if key in out:
            raise ConfigError(f"model option {key!r} is given twice")
        out[key] = _parse_value(value.strip())
    return out


def canonical_model_options(options: Sequence[str]) -> list[str]:
    """The options parsed, sorted by key and re-rendered (``key=<JSON value>``): the form in stage keys."""
    parsed = parse_model_options(options)
    return [f"{k}={json.dumps(parsed[k])}" for k in sorted(parsed)]


@dataclasses.dataclass(frozen=True, kw_only=True)
class RuntimeConfig(StageConfig):
    """Where and in which precision a stage runs its model (baseline, adapt, predict)."""

    device: str = dataclasses.field(
        default="auto", metadata={"help": "torch device: auto (CUDA when available), cpu, cuda, cuda:N"}
    )
    precision: Precision = dataclasses.field(
        default="auto", metadata={"help": "auto: the official inference precision (bf16 on CUDA for VGGT, π3, DA3)"}
    )


@dataclasses.dataclass(frozen=True, kw_only=True)
class AllViewsConfig(RuntimeConfig):
    """A stage that predicts every view, in chunks (baseline, predict: :func:`selfgeom.tta.loop.predict_all_views`)."""

    chunk_size: int = dataclasses.field(
        default=64, metadata={"help": "views per forward (each chunk includes view 0); more views are chunked"}
    )

    def validate(self) -> None:
        if self.chunk_size < 2:
            raise ConfigError(f"{type(self).__name__}.chunk_size must be >= 2, got {self.chunk_size}")
        super().validate()


@dataclasses.dataclass(frozen=True, kw_only=True)
class ModelRunConfig(RuntimeConfig):
    """The model a stage runs, its weights and options (baseline and adapt), besides its device and precision."""

    model: str = dataclasses.field(default="sg-tiny", metadata={"help": "model registry name"})
    weights: str | None = dataclasses.field(
        default=None, metadata={"help": "local weights file or directory (None: the shipped sg-tiny weights)"}
    )
    model_options: tuple[str, ...] = dataclasses.field(
        default=(), metadata={"help": "adapter options KEY=VALUE, e.g. long_side=252 (adapt: the baseline's)"}
    )

    def validate(self) -> None:
        parse_model_options(self.model_options)
        super().validate()


def check_adapter_options(model: str, factory: Callable[..., Any], options: Mapping[str, Any]) -> None:
    """Refuse options the adapter's constructor does not take, naming the ones it does."""
    params = inspect.signature(factory).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    fixed = {"self", "weights", "device", "random_init"}
    accepted = sorted(
        n for n, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY and n not in fixed
    )
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(
            f"model {model!r} takes no option {', '.join(unknown)}; its options are: {', '.join(accepted) or 'none'}"
        )


def runtime_key(model: str, device: str, precision: str, model_options: Sequence[str] = ()) -> dict[str, Any]:
    """What of the runtime enters a stage key: device type, resolved precision, canonical options."""
    dev = resolve_device(device)
    return {
        "device": dev.type,
        "precision": precision_name(autocast_dtype(model, precision, dev)),
        "model_options": canonical_model_options(model_options),
    }


def keyed_config(config: Any, model: str) -> dict[str, Any]:
    """A stage config as its stage key sees it: ``device``, ``precision`` and ``model_options``
    (those it has) replaced by :func:`runtime_key` under ``"runtime"``."""
    data = config.to_dict()
    device, precision = data.pop("device"), data.pop("precision")
    options = data.pop("model_options", ())
    return {"type": type(config).__name__, "config": data, "runtime": runtime_key(model, device, precision, options)}
