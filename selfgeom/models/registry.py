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

__all__ = ["DEFAULT_MODEL", "get_adapter", "list_models", "model_code_version"]

logger = logging.getLogger(__name__)

DEFAULT_MODEL = "sg-tiny"
_DA3 = ("da3-small", "da3-base", "da3-large", "da3-giant")
_MODELS = (DEFAULT_MODEL, *_DA3, "vggt", "pi3", "pi3x")


_CODE_VERSIONS = {DEFAULT_MODEL: "3"}
"""Bumped when a model's forward gives other outputs for the same weights (sg-tiny 2: symmetric
pair fits in its camera solver; 3: the local match refinement); models not listed are at "1"."""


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


def _sg_tiny(
    weights: str | Path | None, device: torch.device, random_init: bool, options: dict[str, Any]
) -> VFMAdapter:
    from selfgeom.models.sg_tiny.adapter import SGTinyAdapter, default_weights_path

    if weights is None and not random_init and device.type != "meta":
        weights = default_weights_path()
    return SGTinyAdapter(weights=weights, device=device, random_init=random_init, **options)


def get_adapter(
    name: str = DEFAULT_MODEL,
    *,
    weights: str | Path | None = None,
    device: str | torch.device = "cpu",
    random_init: bool = False,
    **options: Any,
) -> VFMAdapter:
    """The adapter ``name`` with its weights loaded strictly from the local path ``weights``.

    Args:
        weights: local weights file or directory; ``None`` means the shipped weights for sg-tiny
            and is an error for the external models unless ``random_init``.
        device: where the module lives; ``"meta"`` (external models) builds an empty model whose
            parameters can be counted, e.g. for LoRA sizes, without memory.
        random_init: a randomly initialised model (tests, parameter counts).
        options: adapter-specific keywords, e.g. ``long_side`` for DA3, VGGT and π3.

    Raises:
        ConfigError: unknown name, or a missing model package (the message gives the install command).
    """
    dev = torch.device(device)
    if name == DEFAULT_MODEL:
        return _sg_tiny(weights, dev, random_init, options)
    if name in _DA3:
        from selfgeom.models.da3 import DA3Adapter

        return DA3Adapter(name, weights=weights, device=dev, random_init=random_init, **options)
    if name == "vggt":
        from selfgeom.models.vggt import VGGTAdapter

        return VGGTAdapter(weights=weights, device=dev, random_init=random_init, **options)
    if name in ("pi3", "pi3x"):
        from selfgeom.models.pi3 import Pi3Adapter

        return Pi3Adapter(name, weights=weights, device=dev, random_init=random_init, **options)
    close = difflib.get_close_matches(name, _MODELS, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ConfigError(f"unknown model {name!r}{hint}; known models: {', '.join(_MODELS)}")
