"""The sg-tiny adapter: preprocessing, differentiable forward in selfgeom conventions, strict loading.

Resolution rule (the shared :func:`selfgeom.models.preprocess.preprocess_images`): the long side
is resized to 128 px and each side to the nearest multiple of 16: a 4:3 image becomes 128 x 96,
the training size, and RGB stays in [0, 1] (the network applies ImageNet normalisation itself).
The model predicts ``fx`` as a fraction of the input width; ``fy`` follows from the resize
factors assuming square pixels in the original image (``fy = fx * (h / H) / (w / W)``), so ``K`` is exact in model-input pixels even
when rounding changes the aspect ratio. The principal point is the image centre, in
centre-origin pixels ``((w - 1) / 2, (h - 1) / 2)``.

Weights: a safetensors file written by :func:`save_weights` (metadata ``model = "sg-tiny"`` and
the architecture's :class:`SGTinyConfig` JSON), or a directory holding ``sg_tiny.safetensors``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import cast

import torch
from safetensors import SafetensorError
from safetensors.torch import safe_open, save_file
from torch import nn

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.models.base import InputRule, ModelInput, VFMAdapter, VFMOutput
from selfgeom.models.loading import (
    build_network,
    check_weights_choice,
    load_state_dict_strict,
    read_checkpoint,
    sniff_format,
)
from selfgeom.models.preprocess import validate_model_input
from selfgeom.models.sg_tiny.model import QKV_TARGET_REGEX, SGTiny, SGTinyConfig, intrinsics_from_focal

logger = logging.getLogger(__name__)

__all__ = ["MODEL_NAME", "WEIGHTS_FILE", "SGTinyAdapter", "default_weights_path", "read_weights_config", "save_weights"]

MODEL_NAME = "sg-tiny"
WEIGHTS_FILE = "sg_tiny.safetensors"


def default_weights_path() -> Path:
    """The shipped weights, ``data/sg_tiny/sg_tiny.safetensors`` in the source tree."""
    from selfgeom.resources import data_dir

    return data_dir() / "sg_tiny" / WEIGHTS_FILE


def save_weights(model: SGTiny, path: str | Path, *, extra_metadata: dict[str, str] | None = None) -> None:
    """Write ``model``'s state dict as safetensors with the model name and architecture metadata."""
    metadata = {"model": MODEL_NAME, "config": model.config.to_json(), **(extra_metadata or {})}
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata=metadata)


def _weights_file(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / WEIGHTS_FILE
    if not p.is_file():
        raise BadInputError(
            "sg-tiny weights not found",
            path=p,
            fix="pass the .safetensors file or its directory (train one with `selfgeom train-tiny`)",
        )
    return p


def read_weights_config(path: str | Path) -> SGTinyConfig:
    """The architecture stored in a weights file's metadata.

    Raises:
        BadInputError: not a safetensors file (e.g. a pickle checkpoint), or weights of another model.
    """
    p = _weights_file(path)
    if sniff_format(p) != "safetensors":
        read_checkpoint(p, require_safetensors=True)  # raises the shared "safetensors required" error
    try:
        with safe_open(str(p), framework="pt") as f:
            metadata = f.metadata() or {}
    except (SafetensorError, OSError) as exc:
        raise BadInputError(
            f"not a readable safetensors file ({exc})",
            path=p,
            fix="sg-tiny loads safetensors only; pickle checkpoints (.pt/.pth) are refused",
        ) from exc
    if metadata.get("model") != MODEL_NAME:
        raise BadInputError(
            f"weights are for model {metadata.get('model')!r}, not {MODEL_NAME!r}",
            path=p,
            fix="pass sg-tiny weights, or pick the adapter matching these weights",
        )
    try:
        return SGTinyConfig.from_dict(json.loads(metadata["config"]))
    except (KeyError, json.JSONDecodeError, ConfigError) as exc:
        raise BadInputError(f"sg-tiny weights carry no valid architecture metadata ({exc})", path=p) from exc


class SGTinyAdapter(VFMAdapter):
    """sg-tiny behind the adapter protocol.

    Exactly one of ``weights`` (loaded strictly; the architecture is read from the file) and
    ``random_init`` (a network initialised from ``seed`` without touching the global RNG, of
    architecture ``config``, default :class:`SGTinyConfig`). ``device="meta"`` builds an empty
    network for parameter counting.
    """

    name = MODEL_NAME
    reference_view_is_first = True
    qkv_target_regex = QKV_TARGET_REGEX
    input_rule = InputRule(long_side=128, multiple=16, normalisation="unit")

    def __init__(
        self,
        config: SGTinyConfig | None = None,
        *,
        weights: str | Path | None = None,
        device: str | torch.device = "cpu",
        random_init: bool = False,
        seed: int = 0,
    ) -> None:
        dev = torch.device(device)
        check_weights_choice(
            MODEL_NAME,
            weights=weights,
            random_init=random_init,
            device=dev,
            where=f"e.g. the shipped {default_weights_path()}",
        )
        if config is None:
            config = read_weights_config(weights) if weights is not None else SGTinyConfig()
        arch = config
        self._model = cast(SGTiny, build_network(lambda: SGTiny(arch), device=dev, seed=seed)).eval()
        if weights is not None:
            self.load_weights(weights)
        if dev.type != "meta":
            self._model.to(dev)

    @property
    def module(self) -> nn.Module:
        return self._model

    @property
    def model(self) -> SGTiny:
        """The network (same object as :attr:`module`, typed)."""
        return self._model

    def forward(self, inputs: ModelInput) -> VFMOutput:
        """Differentiable forward on all views (the adapter call also rejects non-finite outputs)."""
        validate_model_input(inputs, self.input_rule, model=MODEL_NAME)
        h, w = inputs.input_hw
        param = next(self._model.parameters())
        pred = self._model(inputs.images.to(param.device))
        ratios = [(h / oh) / (w / ow) for oh, ow in inputs.original_hw]
        fy_over_fx = torch.tensor(ratios, dtype=pred.focal_over_width.dtype, device=param.device)
        K = intrinsics_from_focal(pred.focal_over_width[0], h, w, fy_over_fx=fy_over_fx)
        return VFMOutput(cam_from_world=pred.cam_from_world[0], K=K, depth=pred.depth[0], depth_conf=pred.depth_conf[0])

    def load_weights(self, path: str | Path) -> None:
        """Strictly load weights written by :func:`save_weights` (before any LoRA injection).

        Raises:
            BadInputError: missing file, not safetensors (pickles are refused), another model's
                weights, another sg-tiny architecture, or missing / unexpected / mis-shaped tensors.
        """
        p = _weights_file(path)
        checkpoint = read_checkpoint(p, require_safetensors=True)
        config = read_weights_config(p)
        if config != self._model.config:
            raise BadInputError(
                f"weights were trained for another sg-tiny architecture ({config.to_json()})",
                path=p,
                fix="construct SGTinyAdapter(weights=path) so the architecture is read from the file",
            )
        load_state_dict_strict(self._model, checkpoint.state_dict, model_name=MODEL_NAME, source=p)
