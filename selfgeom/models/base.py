"""The adapter protocol every multi-view VFM implements, so the TTA never knows which model runs.

Shapes: N views, model input ``h x w``. Outputs are in selfgeom conventions: ``cam_from_world``
(N,4,4) OpenCV, ``K`` (N,3,3) in pixels *of the model input*, z-depth (N,h,w) and a positive depth
confidence (N,h,w). Pixel convention: ``*_px`` coordinates and ``K`` are centre-origin, the centre
of the top-left pixel is (0, 0) (OpenCV). Whether view 0 is the reference frame is a property of
the model (``reference_view_is_first``).

Constructor contract (what :func:`selfgeom.models.registry.get_adapter` calls): every adapter
class accepts the keyword arguments ``weights`` (local path or ``None``), ``device`` and
``random_init``; weights load strictly *before* LoRA is injected.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.models.inputs import InputRule, ModelInput

if TYPE_CHECKING:
    from selfgeom.models.loading import Checkpoint

__all__ = [
    "InputRule",
    "ModelInput",
    "NetworkAdapter",
    "VFMAdapter",
    "VFMOutput",
    "checkpoint_frames_in_train_mode",
    "checkpoint_in_train_mode",
    "match_module_names",
    "resolve_target_modules",
]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class VFMOutput:
    """Differentiable predictions for N views (no batch dim); shapes are checked on construction."""

    cam_from_world: torch.Tensor  # (N,4,4)
    K: torch.Tensor  # (N,3,3) pixels of the model input
    depth: torch.Tensor  # (N,h,w) z-depth
    depth_conf: torch.Tensor  # (N,h,w) > 0

    def __post_init__(self) -> None:
        c, k, d, s = self.cam_from_world, self.K, self.depth, self.depth_conf
        n = c.shape[0] if c.ndim == 3 else 0
        if not (
            n >= 1
            and tuple(c.shape[1:]) == (4, 4)
            and tuple(k.shape) == (n, 3, 3)
            and d.ndim == 3
            and d.shape[0] == n
            and s.shape == d.shape
        ):
            raise ShapeError(
                "VFMOutput expects cam_from_world (N,4,4), K (N,3,3), depth and depth_conf (N,h,w); got "
                f"{tuple(c.shape)}, {tuple(k.shape)}, {tuple(d.shape)}, {tuple(s.shape)}"
            )

    @property
    def n_views(self) -> int:
        return int(self.depth.shape[0])

    @property
    def input_hw(self) -> tuple[int, int]:
        return int(self.depth.shape[1]), int(self.depth.shape[2])

    def check_finite(self, where: str) -> None:
        """Raise BadInputError naming the tensor if any output is NaN/inf (never fed to losses)."""
        for name in ("cam_from_world", "K", "depth", "depth_conf"):
            t = getattr(self, name)
            finite = torch.isfinite(t)
            if not bool(finite.all()):
                bad = int((~finite).sum())
                raise BadInputError(
                    f"{where}: model output {name} has {bad} non-finite values",
                    fix="check the input images and weights; lower the learning rate if this happens during TTA",
                )


class VFMAdapter(abc.ABC):
    """Wraps one model. ``module`` is the nn.Module LoRA is injected into; weights load strictly.

    Call the adapter (``adapter(inputs)``) rather than ``forward``: the call also rejects
    non-finite outputs with :class:`BadInputError`.
    """

    name: str
    autocast_dtype: torch.dtype | None = None
    """The forward runs under ``torch.autocast`` with this dtype, outputs cast back to float32
    (None: plain fp32); :func:`selfgeom.models.registry.get_adapter` sets it from its ``precision``."""
    reference_view_is_first: bool
    qkv_target_regex: str
    """Anchored regex (``^…$``) over ``module.named_modules()`` names of the attention QKV linears."""
    input_rule: InputRule

    @property
    @abc.abstractmethod
    def module(self) -> nn.Module: ...

    def preprocess(self, images: Sequence[np.ndarray | torch.Tensor]) -> ModelInput:
        """Resize/normalise uint8 RGB images (each (H,W,3)) per ``input_rule``."""
        from selfgeom.models.preprocess import preprocess_images

        return preprocess_images(images, self.input_rule)

    @abc.abstractmethod
    def forward(self, inputs: ModelInput) -> VFMOutput:
        """Differentiable forward on all views of ``inputs``."""

    @abc.abstractmethod
    def load_weights(self, path: str | Path) -> None:
        """Strict load from a local safetensors file/dir (or ``torch.load(weights_only=True)``)."""

    def __call__(self, inputs: ModelInput, **kwargs: object) -> VFMOutput:
        if self.autocast_dtype is None:
            out = self.forward(inputs, **kwargs)
        else:
            device_type = next(self.module.parameters()).device.type
            with torch.autocast(device_type=device_type, dtype=self.autocast_dtype):
                out = self.forward(inputs, **kwargs)
            out = VFMOutput(*(t.float() for t in (out.cam_from_world, out.K, out.depth, out.depth_conf)))
        out.check_finite(self.name)
        return out


class NetworkAdapter(VFMAdapter):
    """An adapter around one network: the weights choice checked, built, loaded strictly, in eval mode.

    With weights the network is built on the meta device (no memory, no random init) and the
    checkpoint's tensors, read straight onto ``device``, become its parameters: host memory peaks
    at about one copy of the model (none for a CUDA device) instead of a random copy plus the
    checkpoint. Without weights it is initialised from ``seed`` on the CPU, then moved.
    """

    def _setup_network(
        self,
        build: Callable[[], nn.Module],
        *,
        weights: str | Path | None,
        device: str | torch.device,
        random_init: bool,
        seed: int,
        where: str,
    ) -> None:
        """Build ``self.module`` with ``build``; ``where`` tells the user what weights to provide."""
        from selfgeom.models.loading import build_network, check_weights_choice

        self.device = torch.device(device)
        check_weights_choice(self.name, weights=weights, random_init=random_init, device=self.device, where=where)
        meta = weights is not None or self.device.type == "meta"
        self._net = build_network(build, device=torch.device("meta") if meta else self.device, seed=seed)
        if weights is not None:
            self.load_weights(weights)
        self._net.to(self.device).eval()

    def _load_checkpoint(self, ckpt: Checkpoint, **kwargs: Any) -> None:
        """Strict load of ``ckpt`` (its tensors become the parameters of a meta-built network)."""
        from selfgeom.models.loading import load_state_dict_strict

        meta = any(p.is_meta for p in self._net.parameters())
        load_state_dict_strict(
            self._net, ckpt.state_dict, model_name=self.name, source=ckpt.path, assign=meta, **kwargs
        )

    @property
    def module(self) -> nn.Module:
        return self._net


def checkpoint_in_train_mode(blocks: Iterable[nn.Module]) -> None:
    """Run each of ``blocks`` under non-reentrant activation checkpointing while it is in train
    mode and gradients are on (as VGGT's aggregator and π3's encoder do with their own blocks).

    Each block's class becomes a subclass whose ``forward`` does that (module names, the state
    dict and LoRA targets stay as they are; no reference cycle keeps a dropped model alive). Eval
    mode and ``no_grad`` run the plain forward.
    """
    for block in blocks:
        _checkpoint_method(block, "forward")


def checkpoint_frames_in_train_mode(head: nn.Module, chunk_keyword: str) -> None:
    """Run a DPT-style head one frame at a time, each frame under non-reentrant activation
    checkpointing, while it is in train mode and gradients are on.

    ``head`` is a head whose ``forward`` splits the frames into chunks of ``chunk_keyword`` frames
    and calls ``_forward_impl`` on each (VGGT's ``DPTHead``, DA3's ``DPT`` / ``DualDPT``). Its
    full-resolution feature maps are most of what the graph saves outside checkpointed blocks;
    checkpointed per frame, the graph keeps none of them between forward and backward, and each
    backward recomputes one frame's at a time. The class swap is that of
    :func:`checkpoint_in_train_mode`; eval mode and ``no_grad`` run the official chunking. Frames are
    independent in these heads, so the outputs are the official ones up to float rounding of the
    smaller convolution batches.
    """
    _checkpoint_method(head, "_forward_impl", chunk_keyword=chunk_keyword)


def _recomputes(module: nn.Module) -> bool:
    """Whether a checkpointed ``module`` runs under checkpointing now: train mode with gradients."""
    return module.training and torch.is_grad_enabled()


_CHECKPOINTED: dict[tuple[type, str, str | None], type] = {}


def _checkpoint_method(module: nn.Module, method: str, *, chunk_keyword: str | None = None) -> None:
    """Give ``module`` a (cached) subclass of its class whose ``method`` runs under checkpointing
    while :func:`_recomputes`; with ``chunk_keyword``, its ``forward`` then also passes
    ``chunk_keyword=1``. A module already swapped stays as it is."""
    cls = type(module)
    if getattr(cls, "_selfgeom_checkpointed", False):
        return
    key = (cls, method, chunk_keyword)
    if key not in _CHECKPOINTED:
        from torch.utils.checkpoint import checkpoint

        plain = getattr(cls, method)

        def checkpointed(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
            if _recomputes(self):
                return checkpoint(plain, self, *args, use_reentrant=False, **kwargs)
            return plain(self, *args, **kwargs)

        members: dict[str, Any] = {method: checkpointed, "_selfgeom_checkpointed": True}
        if chunk_keyword is not None:

            def forward(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
                if _recomputes(self):
                    kwargs[chunk_keyword] = 1
                return cls.forward(self, *args, **kwargs)

            members["forward"] = forward
        _CHECKPOINTED[key] = type(cls.__name__, (cls,), members)
    module.__class__ = _CHECKPOINTED[key]


def _compile_anchored(pattern: str) -> re.Pattern[str]:
    if not (pattern.startswith("^") and pattern.endswith("$")):
        raise ConfigError(
            f"LoRA target pattern {pattern!r} must be anchored as '^…$' so that re.search and peft's "
            "re.fullmatch select the same modules"
        )
    try:
        return re.compile(pattern)
    except re.error as exc:
        raise ConfigError(f"LoRA target pattern {pattern!r} is not a valid regex: {exc}") from exc


def match_module_names(names: Iterable[str], pattern: str) -> list[str]:
    """The ``names`` fully matching the anchored ``pattern``, in input order (may be empty)."""
    rx = _compile_anchored(pattern)
    return [n for n in names if rx.fullmatch(n)]


def resolve_target_modules(module: nn.Module, pattern: str) -> list[str]:
    """Names of modules fully matching the anchored ``pattern``; zero matches is an error."""
    names = match_module_names((n for n, _ in module.named_modules()), pattern)
    if not names:
        raise ConfigError(f"LoRA target pattern {pattern!r} matches no module of {type(module).__name__}")
    return names
