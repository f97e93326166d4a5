"""π3 / Pi3X (yyfz/Pi3, pinned ``9fa3ddb``) adapter.

π3 is git-only; it is imported lazily and a missing package raises :class:`ConfigError` with
:data:`PI3_INSTALL`.

Conventions: input RGB in [0, 1] (π3 normalises inside ``forward``). Preprocessing follows the
official ``load_images_as_tensor`` (``pi3/utils/basic.py``): the largest size of the image's
aspect with sides multiples of 14 and at most 255,000 pixels (``pixel_limit``; 640x480 -> 574x434,
1920x1080 -> 672x378), one PIL LANCZOS resize. ``long_side`` (e.g. 252 for CPU runs) replaces the
pixel limit by DA3's long-side rule, still resized with LANCZOS. Outputs, converted by
:func:`pi3_predictions_to_output`:

- ``camera_poses`` are camera-to-world (OpenCV); π3 has no reference view, so its arbitrary
  output frame is re-expressed in camera 0's frame (``cam_from_world[0] = I``); this rigid change
  leaves depth and relative poses untouched.
- ``depth`` is ``local_points[..., 2]`` (z-depth); ``conf`` are logits, so
  ``depth_conf = sigmoid(conf)`` in (0, 1).
- ``K`` is fit by least squares to ``local_points`` over the centre-origin pixel grid (the
  centre of the top-left pixel is (0, 0)) with a free principal point
  (:func:`selfgeom.geometry.conventions.intrinsics_from_local_points`).

Pi3X is built with ``use_multimodal=False``: its depth/ray/pose prior branches are absent (they
add a random scale jitter even in eval mode), and their checkpoint keys are dropped by name. The
LoRA pattern is anchored to ``encoder.blocks``, so ``depth_encoder`` could never match anyway.

Memory: π3 checkpoints its encoder blocks in train mode, not its 36 decoder blocks nor the
point, confidence and camera decoders; with ``checkpointing`` (default) those blocks are run under
non-reentrant activation checkpointing in train mode too (:func:`checkpoint_in_train_mode`), so a
TTA step keeps block boundaries instead of every block's activations (same gradients; each
backward recomputes the blocks). The official demo runs under bf16 autocast on CUDA
(``precision="auto"`` of :func:`selfgeom.models.registry.get_adapter`).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.geometry.conventions import (
    in_first_camera_frame,
    intrinsics_from_local_points,
    pi3_camera_poses_to_cam_from_world,
)
from selfgeom.models.base import InputRule, ModelInput, NetworkAdapter, VFMOutput, checkpoint_in_train_mode
from selfgeom.models.loading import read_checkpoint
from selfgeom.models.preprocess import validate_model_input

__all__ = [
    "PI3X_UNBUILT_KEYS",
    "PI3_INSTALL",
    "PI3_PIXEL_LIMIT",
    "PI3_QKV_REGEX",
    "PI3_VARIANTS",
    "Pi3Adapter",
    "build_pi3_network",
    "pi3_input_rule",
    "pi3_predictions_to_output",
]

logger = logging.getLogger(__name__)

PI3_VARIANTS = ("pi3", "pi3x")
PI3_QKV_REGEX = r"^encoder\.blocks\.\d+\.attn\.qkv$"
"""The 24 DINOv2 encoder QKVs; not the decoders, ``depth_encoder`` or ``pose_inject_blk``."""
PI3X_UNBUILT_KEYS = r"^(depth_encoder\..+|depth_emb|ray_embed\..+|pose_inject_blk\..+)$"
PI3_INSTALL = (
    "git clone https://github.com/yyfz/Pi3.git && cd Pi3 && git checkout 9fa3ddb && "
    f"{sys.executable} -m pip install -e ."
)
_HUB_IDS = {"pi3": "yyfz233/Pi3", "pi3x": "yyfz233/Pi3X"}
PI3_PIXEL_LIMIT = 255_000
"""``PIXEL_LIMIT`` of π3's ``load_images_as_tensor``."""


def _import_pi3(variant: str) -> Any:
    try:
        if variant == "pi3":
            from pi3.models.pi3 import Pi3 as cls
        else:
            from pi3.models.pi3x import Pi3X as cls
    except ImportError as exc:
        raise ConfigError(
            f"the {variant} adapter needs the git-only 'pi3' package ({exc}); install it with: {PI3_INSTALL}"
        ) from exc
    return cls


def build_pi3_network(variant: str, *, multimodal: bool = False) -> nn.Module:
    """A randomly initialised Pi3 or Pi3X (Pi3X multimodal branches only if ``multimodal``)."""
    if variant not in PI3_VARIANTS:
        raise ConfigError(f"unknown π3 variant {variant!r}; choose one of {list(PI3_VARIANTS)}")
    cls = _import_pi3(variant)
    return cls() if variant == "pi3" else cls(use_multimodal=multimodal)


def pi3_predictions_to_output(predictions: Mapping[str, torch.Tensor]) -> VFMOutput:
    """Convert π3's output dict (batch of one) to a :class:`VFMOutput` (see the module docstring).

    Args:
        predictions: ``camera_poses`` (1,N,4,4) camera-to-world, ``local_points`` (1,N,h,w,3),
            ``conf`` (1,N,h,w,1) logits.
    """
    for key in ("camera_poses", "local_points", "conf"):
        if not isinstance(predictions.get(key), torch.Tensor):
            raise BadInputError(f"π3 returned no {key!r}", fix="use a Pi3 or Pi3X model")
    poses, points, conf = predictions["camera_poses"], predictions["local_points"], predictions["conf"]
    n = poses.shape[1] if poses.ndim == 4 else -1
    hw = tuple(points.shape[2:4]) if points.ndim == 5 else (-1, -1)
    if (
        tuple(poses.shape) != (1, n, 4, 4)
        or tuple(points.shape) != (1, n, *hw, 3)
        or tuple(conf.shape) != (1, n, *hw, 1)
    ):
        raise ShapeError(
            f"π3 outputs camera_poses {tuple(poses.shape)}, local_points {tuple(points.shape)}, conf "
            f"{tuple(conf.shape)}; expected (1,N,4,4), (1,N,h,w,3), (1,N,h,w,1)"
        )
    cam_from_world = pi3_camera_poses_to_cam_from_world(poses[0])
    return VFMOutput(
        cam_from_world=in_first_camera_frame(cam_from_world),
        K=intrinsics_from_local_points(points[0]),
        depth=points[0, ..., 2],
        depth_conf=torch.sigmoid(conf[0, ..., 0]),
    )


def pi3_input_rule(pixel_limit: int = PI3_PIXEL_LIMIT, long_side: int | None = None) -> InputRule:
    """The official loader's resizing (module docstring): ``pixel_limit`` pixels, or ``long_side``; LANCZOS."""
    if long_side is not None:
        return InputRule(long_side=long_side, multiple=14, normalisation="unit", resample="pil-lanczos")
    return InputRule(
        long_side=None, multiple=14, normalisation="unit", sizing="pi3", resample="pil-lanczos",
        pixel_limit=pixel_limit,
    )  # fmt: skip


class Pi3Adapter(NetworkAdapter):
    """Pi3 or Pi3X. ``device="meta"`` builds an empty model for counting only; starts in eval mode."""

    reference_view_is_first = False
    qkv_target_regex = PI3_QKV_REGEX

    def __init__(
        self,
        variant: str = "pi3",
        *,
        weights: str | Path | None = None,
        device: str | torch.device = "cpu",
        random_init: bool = False,
        pixel_limit: int = PI3_PIXEL_LIMIT,
        long_side: int | None = None,
        checkpointing: bool = True,
        seed: int = 0,
    ) -> None:
        if variant not in PI3_VARIANTS:
            raise ConfigError(f"unknown π3 variant {variant!r}; choose one of {list(PI3_VARIANTS)}")
        self.name = variant
        self.input_rule = pi3_input_rule(pixel_limit, long_side)
        self._setup_network(
            lambda: build_pi3_network(variant), weights=weights, device=device, random_init=random_init, seed=seed,
            where=f"a local copy of {_HUB_IDS[variant]}: model.safetensors",
        )
        if checkpointing:
            net = self._net
            heads = (net.point_decoder, net.conf_decoder, net.camera_decoder)
            checkpoint_in_train_mode([*net.decoder, *(b for d in heads for b in d.blocks)])

    def load_weights(self, path: str | Path) -> None:
        """Strict load; for Pi3X the multimodal-branch keys are dropped by name."""
        ckpt = read_checkpoint(path, device=self.device)
        self._load_checkpoint(ckpt, ignore_unexpected=PI3X_UNBUILT_KEYS if self.name == "pi3x" else None)

    def forward(self, inputs: ModelInput) -> VFMOutput:
        if self.device.type == "meta":
            raise ConfigError("a meta-device adapter cannot run; it only counts parameters")
        validate_model_input(inputs, self.input_rule, model=self.name)
        return pi3_predictions_to_output(self._net(inputs.images.to(self.device)))
