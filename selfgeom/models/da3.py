"""Depth Anything 3 (``depth-anything-3==0.1.1``) adapter: the official network, called directly.

The network is built from the package's yaml config by registry name and its inner
``DepthAnything3Net`` is called directly (the public ``DepthAnything3.forward`` runs under
``inference_mode``, so gradients would not flow). Inputs are ImageNet-normalised RGB at the
504 long side / multiple-of-14 rule with DA3's own two cv2 resizes (``upper_bound_resize``, the
official input processor; a smaller long side can be chosen, e.g. for CPU tests).
``ref_view_strategy`` defaults to the official inference's ``"saddle_balanced"`` (DA3 picks the
reference view from feature statistics when there are 3 or more views; ``"first"``, the benchmark
setting, makes view 0 the reference). Whatever view DA3 takes as its world frame, the cameras are
re-expressed in camera 0's frame (``cam_from_world[0] = I``; relative poses and depth unchanged).
The official API runs under bf16 autocast on CUDA (``precision="auto"`` of
:func:`selfgeom.models.registry.get_adapter`).

Memory: DA3 has no activation checkpointing of its own. With ``checkpointing`` (default) its
backbone blocks run under non-reentrant checkpointing in train mode
(:func:`checkpoint_in_train_mode`) and its DPT head one frame at a time under checkpointing
(:func:`checkpoint_frames_in_train_mode`): a TTA step keeps block boundaries instead of every
block's and every frame's activations. Inference is unchanged.

Outputs: DA3's world-to-camera ``extrinsics`` become ``cam_from_world`` through
:func:`selfgeom.geometry.conventions.da3_extrinsics_to_cam_from_world`; its ``intrinsics``
(principal point ``(w/2, h/2)``) are used verbatim, as the conventions module explains for the
centre-origin pixel convention (the centre of the top-left pixel is (0, 0)). ``depth`` is
z-depth up to scale; ``depth_conf`` is ``1 + exp(·)`` (>= 1).

Optional input cameras are normalised the way DA3's API does it before they are encoded:
``E_i <- E_i E_0^-1``, then translations divided by the lower median camera distance from camera
0, clamped to >= 0.1. Outputs stay in that normalised frame.

Installation (no heavy extras): ``pip install --no-deps depth-anything-3==0.1.1`` then
``pip install omegaconf addict einops``. DA3's own logger prints to stdout; unless
``DA3_LOG_LEVEL`` is set, the adapter lowers it to errors only.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.geometry.camera import camera_centers, invert_pose, to_homogeneous_pose
from selfgeom.geometry.conventions import da3_extrinsics_to_cam_from_world, in_first_camera_frame
from selfgeom.models.base import (
    InputRule,
    ModelInput,
    NetworkAdapter,
    VFMOutput,
    checkpoint_frames_in_train_mode,
    checkpoint_in_train_mode,
)
from selfgeom.models.loading import read_checkpoint
from selfgeom.models.preprocess import validate_model_input

__all__ = [
    "DA3_ALLOWED_MISSING",
    "DA3_INSTALL",
    "DA3_QKV_REGEX",
    "DA3_REF_VIEW_STRATEGIES",
    "DA3_VARIANTS",
    "DA3Adapter",
    "build_da3_network",
    "normalise_da3_input_cameras",
]

logger = logging.getLogger(__name__)

DA3_VARIANTS = ("da3-small", "da3-base", "da3-large", "da3-giant")
DA3_REF_VIEW_STRATEGIES = ("saddle_balanced", "first", "middle", "saddle_sim_range", "empty")
"""``ref_view_strategy`` values of DA3 0.1.1 (its CLI's list); the first is its default."""
DA3_QKV_REGEX = r"^backbone\.pretrained\.blocks\.\d+\.attn\.qkv$"
DA3_ALLOWED_MISSING = frozenset(
    f"head.scratch.output_conv2_aux.{i}.2.{p}" for i in (1, 2, 3) for p in ("weight", "bias")
)
"""Aliases of one LayerNorm shared across the aux levels; safetensors stores it once."""
DA3_INSTALL = (
    f"{sys.executable} -m pip install --no-deps depth-anything-3==0.1.1 && "
    f"{sys.executable} -m pip install omegaconf addict einops"
)
_HUB_IDS = {
    "da3-small": "depth-anything/DA3-SMALL",
    "da3-base": "depth-anything/DA3-BASE",
    "da3-large": "depth-anything/DA3-LARGE-1.1",
    "da3-giant": "depth-anything/DA3-GIANT-1.1",
}


def _import_da3() -> tuple[Any, Any, Any]:
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*register_new_resolver.*")
            from depth_anything_3.cfg import create_object, load_config
            from depth_anything_3.registry import MODEL_REGISTRY
            from depth_anything_3.utils.logger import LOG_LEVELS
            from depth_anything_3.utils.logger import logger as da3_logger
    except ImportError as exc:
        raise ConfigError(
            f"the DA3 adapter needs the depth-anything-3 package ({exc}); install it with: {DA3_INSTALL}"
        ) from exc
    if "DA3_LOG_LEVEL" not in os.environ:
        da3_logger.level = LOG_LEVELS["ERROR"]
    return create_object, load_config, MODEL_REGISTRY


def build_da3_network(variant: str) -> nn.Module:
    """A randomly initialised ``DepthAnything3Net`` for ``variant`` (one of :data:`DA3_VARIANTS`)."""
    if variant not in DA3_VARIANTS:
        raise ConfigError(f"unknown DA3 variant {variant!r}; choose one of {list(DA3_VARIANTS)}")
    create_object, load_config, registry = _import_da3()
    return create_object(load_config(registry[variant]))


def normalise_da3_input_cameras(cam_from_world: torch.Tensor) -> torch.Tensor:
    """DA3's input-camera normalisation (``api.py`` ``_normalize_extrinsics``).

    Args:
        cam_from_world: ``(N, 4, 4)`` or ``(N, 3, 4)``.

    Returns:
        ``(N, 4, 4)``: camera 0 at the identity, translations divided by the lower median of the
        camera distances from camera 0 (clamped to >= 0.1).
    """
    if cam_from_world.ndim != 3 or cam_from_world.shape[0] < 1:
        raise ShapeError(f"cam_from_world must be (N, 4, 4) or (N, 3, 4), got {tuple(cam_from_world.shape)}")
    T = to_homogeneous_pose(cam_from_world)
    rel = T @ invert_pose(T[:1])
    scale = torch.median(camera_centers(rel).norm(dim=-1)).clamp(min=0.1)
    top = torch.cat([rel[:, :3, :3], rel[:, :3, 3:] / scale], dim=-1)
    return to_homogeneous_pose(top)


class DA3Adapter(NetworkAdapter):
    """DA3 small/base/large/giant. ``device="meta"`` builds an empty model for counting only.

    The module starts in eval mode; switch it to train mode for LoRA dropout during TTA.
    """

    qkv_target_regex = DA3_QKV_REGEX

    def __init__(
        self,
        variant: str = "da3-small",
        *,
        weights: str | Path | None = None,
        device: str | torch.device = "cpu",
        random_init: bool = False,
        long_side: int = 504,
        ref_view_strategy: str = DA3_REF_VIEW_STRATEGIES[0],
        checkpointing: bool = True,
        seed: int = 0,
    ) -> None:
        if variant not in DA3_VARIANTS:
            raise ConfigError(f"unknown DA3 variant {variant!r}; choose one of {list(DA3_VARIANTS)}")
        if ref_view_strategy not in DA3_REF_VIEW_STRATEGIES:
            raise ConfigError(
                f"unknown DA3 ref_view_strategy {ref_view_strategy!r}; choose one of {list(DA3_REF_VIEW_STRATEGIES)}"
            )
        self.name = variant
        self.ref_view_strategy = ref_view_strategy
        self.reference_view_is_first = ref_view_strategy == "first"
        self.input_rule = InputRule(long_side=long_side, multiple=14, normalisation="imagenet")
        self._setup_network(
            lambda: build_da3_network(variant), weights=weights, device=device, random_init=random_init, seed=seed,
            where=f"a local copy of {_HUB_IDS[variant]}: config.json + model.safetensors",
        )
        if checkpointing:
            checkpoint_in_train_mode(self._net.backbone.pretrained.blocks)
            checkpoint_frames_in_train_mode(self._net.head, "chunk_size")

    def load_weights(self, path: str | Path) -> None:
        """Strict load of a DA3 checkpoint (``model.``-prefixed keys, as the hub files store them)."""
        ckpt = read_checkpoint(path, require_safetensors=True, device=self.device)
        named = (ckpt.config or {}).get("model_name")
        if named is not None and named != self.name:
            raise BadInputError(
                f"these weights are for {named!r}, not {self.name!r} (config.json model_name)",
                path=ckpt.path, fix=f"pass a checkpoint of {self.name} or choose the model {named}",
            )
        self._load_checkpoint(ckpt, strip_prefix="model.", allowed_missing=DA3_ALLOWED_MISSING)

    def forward(
        self,
        inputs: ModelInput,
        *,
        cam_from_world: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
    ) -> VFMOutput:
        """Differentiable forward; optional known cameras ``cam_from_world`` (N,4,4) and ``K``
        (N,3,3, pixels of the model input) are normalised and encoded as DA3 camera tokens."""
        if self.device.type == "meta":
            raise ConfigError("a meta-device adapter cannot run; it only counts parameters")
        validate_model_input(inputs, self.input_rule, model=self.name)
        x = inputs.images.to(self.device)
        n = inputs.n_views
        ext = intr = None
        if (cam_from_world is None) != (K is None):
            raise ConfigError("DA3 camera conditioning needs both cam_from_world and K")
        if cam_from_world is not None and K is not None:
            if cam_from_world.shape[0] != n or tuple(K.shape) != (n, 3, 3):
                raise ShapeError(
                    f"camera conditioning for {n} views needs cam_from_world (N,4,4) and K (N,3,3), got "
                    f"{tuple(cam_from_world.shape)} and {tuple(K.shape)}"
                )
            ext = normalise_da3_input_cameras(cam_from_world.to(self.device, torch.float32))[None]
            intr = K.to(self.device, torch.float32)[None]
        out = self._net(
            x, ext, intr, export_feat_layers=[], infer_gs=False, use_ray_pose=False,
            ref_view_strategy=self.ref_view_strategy,
        )  # fmt: skip
        for key in ("depth", "depth_conf", "extrinsics", "intrinsics"):
            if not isinstance(out.get(key), torch.Tensor):
                raise BadInputError(f"{self.name} returned no {key!r}", fix="use a da3-small/base/large/giant model")
        cam_from_world = da3_extrinsics_to_cam_from_world(out["extrinsics"][0])
        return VFMOutput(
            cam_from_world=in_first_camera_frame(cam_from_world),
            K=out["intrinsics"][0],
            depth=out["depth"][0],
            depth_conf=out["depth_conf"][0],
        )
