"""Adapters by name: ``sg-tiny`` (the default), ``da3-small|base|large|giant``, ``vggt``, ``pi3``, ``pi3x``.

Model packages are imported only when their adapter is requested, so a missing optional
package (VGGT and π3 are git-only) fails with its install command at that point and nowhere
else. ``sg-tiny`` without ``weights`` loads the weights shipped with selfgeom.
"""

from __future__ import annotations

import difflib
import logging
from pathlib import Path
from typing import Any

import torch

from selfgeom.errors import ConfigError
from selfgeom.models.base import VFMAdapter

__all__ = ["DEFAULT_MODEL", "get_adapter", "list_models", "model_code_version", "weights_path"]

logger = logging.getLogger(__name__)

DEFAULT_MODEL = "sg-tiny"
_DA3 = ("da3-small", "da3-base", "da3-large", "da3-giant")
_MODELS = (DEFAULT_MODEL, *_DA3, "vggt", "pi3", "pi3x")


_CODE_VERSIONS = {DEFAULT_MODEL: "3", "vggt": "3", "pi3": "2", "pi3x": "2", **{m: "3" for m in _DA3}}
"""Bumped when a model's forward gives other outputs for the same weights (sg-tiny 2: symmetric
pair fits in its camera solver; 3: the local match refinement; VGGT, π3, DA3 2: the official
loaders' resizing, DA3's official reference view, view 0 at the identity; VGGT, DA3 3: in train
mode the DPT head runs one frame at a time, which changes TTA outputs in the last bits); others are
at "1"."""


def list_models() -> tuple[str, ...]:
    """Every registered model name, the default first."""
    return _MODELS


def model_code_version(name: str) -> str:
    """``name-version`` of the model code, part of the cache key of every stage that runs the model.

    Stage keys cover the weights file's fingerprint but not the code that turns weights into
    outputs; with this in the baseline and adapt keys (the predict key includes both), artifacts
    made by an older forward are recomputed instead of reused.
    """
    if name not in _MODELS:
        raise ConfigError(f"unknown model {name!r}; known: {', '.join(_MODELS)}")
    return f"{name}-{_CODE_VERSIONS.get(name, '1')}"


def weights_path(model: str, weights: str | Path | None) -> Path | None:
    """The weights file a stage loads and keys: ``weights``, the shipped sg-tiny weights, or None (no file)."""
    if weights is not None:
        return Path(weights)
    if model == DEFAULT_MODEL:
        from selfgeom.models.sg_tiny.adapter import default_weights_path

        return default_weights_path()
    return None


def _sg_tiny(
    weights: str | Path | None, device: torch.device, random_init: bool, options: dict[str, Any]
) -> VFMAdapter:
    from selfgeom.models.sg_tiny.adapter import SGTinyAdapter, default_weights_path

    if weights is None and not random_init and device.type != "meta":
        weights = default_weights_path()
    return SGTinyAdapter(weights=weights, device=device, random_init=random_init, **options)


def _adapter_class(name: str) -> type[VFMAdapter]:
    if name == DEFAULT_MODEL:
        from selfgeom.models.sg_tiny.adapter import SGTinyAdapter

        return SGTinyAdapter
    if name in _DA3:
        from selfgeom.models.da3 import DA3Adapter

        return DA3Adapter
    if name == "vggt":
        from selfgeom.models.vggt import VGGTAdapter

        return VGGTAdapter
    if name in ("pi3", "pi3x"):
        from selfgeom.models.pi3 import Pi3Adapter

        return Pi3Adapter
    close = difflib.get_close_matches(name, _MODELS, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ConfigError(f"unknown model {name!r}{hint}; known models: {', '.join(_MODELS)}")


def get_adapter(
    name: str = DEFAULT_MODEL,
    *,
    weights: str | Path | None = None,
    device: str | torch.device = "cpu",
    random_init: bool = False,
    precision: str = "auto",
    **options: Any,
) -> VFMAdapter:
    """The adapter ``name`` with its weights loaded strictly from the local path ``weights``.

    Args:
        weights: local weights file or directory; ``None`` means the shipped weights for sg-tiny
            and is an error for the external models unless ``random_init``.
        device: where the module lives (``"auto"``: CUDA when available); ``"meta"`` (external
            models) builds an empty model whose parameters can be counted, e.g. for LoRA sizes,
            without memory.
        random_init: a randomly initialised model (tests, parameter counts).
        precision: ``"auto"`` (the official inference precision: bf16 autocast on CUDA for VGGT, π3
            and DA3, else fp32), ``"fp32"`` or ``"bf16"`` (:mod:`selfgeom.models.runtime`).
        options: adapter-specific keywords, e.g. ``long_side`` for DA3, VGGT and π3 (an unknown
            one is an error that lists the adapter's options).

    Raises:
        ConfigError: unknown name or option, or a missing model package (the message gives the
            install command).
    """
    from selfgeom.models.runtime import autocast_dtype, check_adapter_options, resolve_device

    dev = torch.device("meta") if str(device) == "meta" else resolve_device(device)
    cls = _adapter_class(name)
    check_adapter_options(name, cls.__init__, options)
    adapter: VFMAdapter
    if name == DEFAULT_MODEL:
        adapter = _sg_tiny(weights, dev, random_init, options)
    elif name == "vggt":
        adapter = cls(weights=weights, device=dev, random_init=random_init, **options)
    else:
        adapter = cls(name, weights=weights, device=dev, random_init=random_init, **options)  # type: ignore[call-arg]
    adapter.autocast_dtype = None if dev.type == "meta" else autocast_dtype(name, precision, dev)
    return adapter
