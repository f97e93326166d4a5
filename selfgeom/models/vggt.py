"""VGGT (facebookresearch/vggt, pinned ``44b3afb``) adapter.

VGGT is git-only; it is imported lazily and a missing package raises :class:`ConfigError` with
:data:`VGGT_INSTALL`. ``--no-deps`` is deliberate: the package pins ``numpy<2`` while the model
code needs only torch, einops, huggingface_hub and safetensors.

Conventions: input RGB in [0, 1] (VGGT applies ImageNet normalisation inside its aggregator).
Preprocessing follows the official ``load_and_preprocess_images`` (``vggt/utils/load_fn.py``): one
PIL bicubic resize, the long side to 518 (``long_side``, a multiple of 14), the other side to
``round(side * 518 / long / 14) * 14`` (640x480 -> 518x392). Its default crop mode sets the
*width* to 518 and centre-crops a portrait image's height to 518 (480x640 -> 518x518); selfgeom
never crops (its stages map original to model pixels by a scale), so a portrait image is resized
with the long side at 518 (480x640 -> 392x518, the crop mode's size turned by 90 degrees and
the pad mode's size without its padding). ``pose_enc`` = ``(t, quat_xyzw, fov_h,
fov_w)`` of ``cam_from_world`` (OpenCV), decoded by
:func:`selfgeom.geometry.conventions.vggt_pose_encoding_to_cam_from_world`; the principal point
is always ``(w/2, h/2)`` in the centre-origin pixel convention (the centre of the top-left pixel
is (0, 0)). View 0 is VGGT's world frame and has its own camera/register tokens, so the
reference view must come first; its predicted pose is close to, not exactly, the identity, so
the cameras are re-expressed in camera 0's frame (``cam_from_world[0] = I`` exactly, relative
poses unchanged). Depth is exp-activated z-depth, ``depth_conf`` is ``1 + exp(·)``.

The point and track heads are not built (TTA needs camera and depth); their checkpoint keys
are dropped by name when loading, everything else loads strictly. In train mode VGGT wraps its
aggregator blocks in activation checkpointing (non-reentrant): the TTA loop keeps train mode
through the backward. Its DPT depth head is not checkpointed upstream and holds most of what the
graph saves outside the checkpointed blocks (full-resolution feature maps of every frame); with
``checkpointing`` (default) it runs one frame at a time under checkpointing in train mode
(:func:`checkpoint_frames_in_train_mode`; inference is unchanged). The official demo runs under
bf16 autocast on CUDA (``precision="auto"`` of :func:`selfgeom.models.registry.get_adapter`).
"""

from __future__ import annotations

import logging
import sys
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.geometry.conventions import in_first_camera_frame, vggt_pose_encoding_to_cam_from_world
from selfgeom.models.base import InputRule, ModelInput, NetworkAdapter, VFMOutput, checkpoint_frames_in_train_mode
from selfgeom.models.loading import read_checkpoint
from selfgeom.models.preprocess import validate_model_input

__all__ = [
    "VGGT_INSTALL",
    "VGGT_QKV_REGEX",
    "VGGT_UNBUILT_KEYS",
    "VGGTAdapter",
    "build_vggt_network",
    "vggt_input_rule",
    "vggt_predictions_to_output",
]

logger = logging.getLogger(__name__)

VGGT_QKV_REGEX = r"^aggregator\.(patch_embed\.blocks|frame_blocks|global_blocks)\.\d+\.attn\.qkv$"
"""The 72 aggregator QKVs (24 DINOv2 patch-embed, 24 frame, 24 global); not the camera head trunk."""
VGGT_UNBUILT_KEYS = r"^(point_head|track_head)\..+$"
VGGT_INSTALL = (
    "git clone https://github.com/facebookresearch/vggt.git && cd vggt && git checkout 44b3afb && "
    f"{sys.executable} -m pip install --no-deps -e . && "
    f"{sys.executable} -m pip install einops huggingface_hub safetensors"
)


def _import_vggt() -> Any:
    try:
        from vggt.models.vggt import VGGT
    except ImportError as exc:
        raise ConfigError(
            f"the VGGT adapter needs the git-only 'vggt' package ({exc}); install it with: {VGGT_INSTALL}"
        ) from exc
    return VGGT


def build_vggt_network() -> nn.Module:
    """A randomly initialised VGGT-1B with only the camera and depth heads."""
    return _import_vggt()(enable_camera=True, enable_point=False, enable_depth=True, enable_track=False)


def vggt_predictions_to_output(predictions: Mapping[str, torch.Tensor], input_hw: tuple[int, int]) -> VFMOutput:
    """Convert VGGT's output dict (batch of one) to a :class:`VFMOutput`.

    Args:
        predictions: ``pose_enc`` (1,N,9), ``depth`` (1,N,h,w,1), ``depth_conf`` (1,N,h,w).
        input_hw: ``(h, w)`` of the images VGGT saw.
    """
    h, w = input_hw
    for key in ("pose_enc", "depth", "depth_conf"):
        if not isinstance(predictions.get(key), torch.Tensor):
            raise BadInputError(f"VGGT returned no {key!r}", fix="build VGGT with the camera and depth heads")
    pose_enc, depth, conf = predictions["pose_enc"], predictions["depth"], predictions["depth_conf"]
    n = pose_enc.shape[1] if pose_enc.ndim == 3 else -1
    if (
        tuple(pose_enc.shape) != (1, n, 9)
        or tuple(depth.shape) != (1, n, h, w, 1)
        or tuple(conf.shape) != (1, n, h, w)
    ):
        raise ShapeError(
            f"VGGT outputs pose_enc {tuple(pose_enc.shape)}, depth {tuple(depth.shape)}, depth_conf "
            f"{tuple(conf.shape)}; expected (1,N,9), (1,N,{h},{w},1), (1,N,{h},{w})"
        )
    cam_from_world, K = vggt_pose_encoding_to_cam_from_world(pose_enc[0], (h, w))
    return VFMOutput(
        cam_from_world=in_first_camera_frame(cam_from_world), K=K, depth=depth[0, ..., 0],
        depth_conf=conf[0],
    )


def vggt_input_rule(long_side: int = 518) -> InputRule:
    """The official loader's resizing (module docstring): long side ``long_side``, PIL bicubic."""
    return InputRule(long_side=long_side, multiple=14, normalisation="unit", sizing="vggt", resample="pil-bicubic")


class VGGTAdapter(NetworkAdapter):
    """VGGT-1B. ``device="meta"`` builds an empty model for counting only; starts in eval mode."""

    name = "vggt"
    reference_view_is_first = True
    qkv_target_regex = VGGT_QKV_REGEX

    def __init__(
        self,
        *,
        weights: str | Path | None = None,
        device: str | torch.device = "cpu",
        random_init: bool = False,
        long_side: int = 518,
        checkpointing: bool = True,
        seed: int = 0,
    ) -> None:
        self.input_rule = vggt_input_rule(long_side)
        self._setup_network(
            build_vggt_network, weights=weights, device=device, random_init=random_init, seed=seed,
            where="a local copy of facebook/VGGT-1B: model.safetensors, or model.pt",
        )
        if checkpointing:
            checkpoint_frames_in_train_mode(self._net.depth_head, "frames_chunk_size")

    def load_weights(self, path: str | Path) -> None:
        """Strict load; the point/track head keys of the full checkpoint are dropped by name."""
        ckpt = read_checkpoint(path, device=self.device)
        self._load_checkpoint(ckpt, ignore_unexpected=VGGT_UNBUILT_KEYS)

    def forward(self, inputs: ModelInput) -> VFMOutput:
        if self.device.type == "meta":
            raise ConfigError("a meta-device adapter cannot run; it only counts parameters")
        validate_model_input(inputs, self.input_rule, model=self.name)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning, message=r".*autocast.*")
            predictions = self._net(inputs.images.to(self.device))
        return vggt_predictions_to_output(predictions, inputs.input_hw)
