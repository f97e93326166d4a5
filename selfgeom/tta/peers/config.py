"""Settings of the peer TTA objectives and the :class:`~selfgeom.tta.config.TTAConfig` presets that
run them in the shared loop.

This module imports nothing from :mod:`selfgeom.tta.config`, so ``TTAConfig`` can nest
:class:`FreeGeometryConfig` and :class:`TCOConfig` and merge :data:`PEER_TTA_PRESETS` without an
import cycle. Values and their sources are on the fields; deviations from the public code are
stated in :mod:`selfgeom.tta.peers.free_geometry` and :mod:`selfgeom.tta.peers.tco`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig

__all__ = ["PEER_TTA_PRESETS", "FreeGeometryConfig", "TCOConfig"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class FreeGeometryConfig(StageConfig):
    """Free-Geometry (hiteacherIamhumble/Free-Geometry, DA3 trainer defaults)."""

    num_views: int = 8
    """Views of one sample, all seen by the frozen teacher."""
    mask_rate: float = 0.5
    """Share of the sample's views hidden from the student (8 views, 0.5: the student sees the
    sample's positions 0, 2, 4, 6, as the public trainer does)."""
    huber_weight: float = 1.0
    """Weight of the per-patch token Smooth-L1 loss."""
    huber_delta: float = 1.0
    """Smooth-L1 ``beta`` of the per-patch token loss."""
    cosine_weight: float = 2.0
    """Weight of the per-patch cosine distance ``1 - cos``."""
    angle_weight: float = 2.0
    """Weight of the cross-frame angle loss (the trainer's ``cf_weight``)."""
    distance_weight: float = 1.0
    """Weight of the cross-frame distance loss (``cf_distance_weight``; 0 turns it off)."""
    distance_temperature: float = 1.0
    """Softmax temperature of the distance loss' KL over feature channels."""
    distance_huber_beta: float = 0.5
    """Smooth-L1 ``beta`` applied to each KL value."""
    topk: int = 4
    """Teacher-only tokens most similar to each reference patch (third triangle vertex)."""
    num_ref_samples: int = 256
    """Reference-view patches sampled per iteration (capped at the patch count)."""
    num_shared_samples: int = 256
    """Patches sampled in every other student view (capped at the patch count)."""

    def validate(self) -> None:
        if self.num_views < 2:
            raise ConfigError(f"FreeGeometryConfig.num_views must be >= 2, got {self.num_views}")
        if not 0.0 <= self.mask_rate < 1.0:
            raise ConfigError(f"FreeGeometryConfig.mask_rate must be in [0, 1), got {self.mask_rate}")
        for name in ("huber_weight", "cosine_weight", "angle_weight", "distance_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"FreeGeometryConfig.{name} must be >= 0")
        if self.huber_weight + self.cosine_weight <= 0:
            raise ConfigError(
                "FreeGeometryConfig: huber_weight or cosine_weight must be > 0 (the patch loss is always on)"
            )
        if self.huber_delta <= 0 or self.distance_temperature <= 0 or self.distance_huber_beta <= 0:
            raise ConfigError("FreeGeometryConfig: huber_delta, distance_temperature, distance_huber_beta must be > 0")
        if self.topk < 1 or self.num_ref_samples < 1 or self.num_shared_samples < 1:
            raise ConfigError("FreeGeometryConfig: topk, num_ref_samples and num_shared_samples must be >= 1")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TCOConfig(StageConfig):
    """TCO in the GT-free setting (cvlab-stonybrook/TCO, ``scripts/tco_vggt_eth3d.sh`` on top of
    ``configs/evaluation/mv_recon.yaml``): the frozen model's own predictions are the priors."""

    lambda_pose: float = 1.0
    """Weight of the pose prior (the frozen model's cameras)."""
    pose_translation_weight: float = 2.0
    """Translation share of the pose prior (ETH3D script)."""
    lambda_intrinsics: float = 0.01
    """Weight of the intrinsics prior (the frozen model's focal)."""
    lambda_depth: float = 1.0
    """Depth prior weight. Ours: the public ETH3D run leaves TCO's depth term off (GT depth is its
    only source there); here the frozen depth is the prior, weighted like the pose prior."""
    depth_confidence_quantile: float = 0.5
    """The depth alignment uses the prior pixels with confidence at or above this quantile."""
    lambda_photometric: float = 0.2
    """Weight of the multi-view photometric term (TCO's ``lambda_mv_consistency``, ETH3D)."""
    photometric_alpha: float = 0.0
    """SSIM share of the photometric residual; 0 = TCO's per-pixel RGB L1."""
    occlusion_tol: float = 0.02
    """Relative depth margin of the photometric term's visibility test (a target pixel's point
    counts as hidden in the source if it lies more than this share behind the source depth)."""

    def validate(self) -> None:
        for name in (
            "lambda_pose",
            "pose_translation_weight",
            "lambda_intrinsics",
            "lambda_depth",
            "lambda_photometric",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"TCOConfig.{name} must be >= 0")
        if not 0.0 <= self.depth_confidence_quantile < 1.0 or not 0.0 <= self.photometric_alpha <= 1.0:
            raise ConfigError("TCOConfig: need 0 <= depth_confidence_quantile < 1 and 0 <= photometric_alpha <= 1")
        if self.occlusion_tol <= 0:
            raise ConfigError(f"TCOConfig.occlusion_tol must be > 0, got {self.occlusion_tol}")
        if self.lambda_pose + self.lambda_intrinsics + self.lambda_depth + self.lambda_photometric == 0:
            raise ConfigError("TCOConfig: at least one term must have a positive weight")


_FREE_GEOMETRY: dict[str, Any] = {
    "objective": "free-geometry",
    # LoRA r = alpha = 32 on QKV and proj; the public trainer's dropout 0.1
    "lora": {"r": 32, "alpha": 32.0, "dropout": 0.1},
    # AdamW lr 1e-4, wd 1e-5, clip 1.0, cosine to the trainer's eta_min 1e-6 without warm-up.
    # 16 iterations: the public runs see 4 sampled subsets per scene for 1-2 epochs at batch 2
    # (8-16 sample forwards); one sample per iteration here.
    "optim": {"iterations": 16, "lr": 1e-4, "weight_decay": 1e-5, "warmup": 0.0, "final_lr": 1e-6, "clip": 1.0},
    "dwa": {"enabled": False},
    # The objective samples its own views; the loop's ANS batch is kept minimal (see free_geometry.py).
    "fan": {"max_views": 2},
}

_TCO: dict[str, Any] = {
    "objective": "tco",
    "lora": {"r": 4, "alpha": 16.0, "dropout": 0.0},
    # Adam (AdamW with no decay) at a constant 5e-4 (ETH3D), clip 1.0, 40 steps
    "optim": {"iterations": 40, "lr": 5e-4, "weight_decay": 0.0, "warmup": 0.0, "final_lr": 5e-4, "clip": 1.0},
    "dwa": {"enabled": False},
    # every view in every step, the target first (TCO optimises on the whole input set)
    "fan": {"views_per_bin": 100_000},
}

PEER_TTA_PRESETS: Mapping[str, Mapping[str, Any]] = {
    "free-geometry": _FREE_GEOMETRY,
    "free-geometry-smoke": {
        **_FREE_GEOMETRY,
        "optim": {**_FREE_GEOMETRY["optim"], "iterations": 3},
        "checkpoint_every": 2,
    },
    "tco": _TCO,
    "tco-smoke": {**_TCO, "optim": {**_TCO["optim"], "iterations": 3}, "checkpoint_every": 2},
}
"""``TTAConfig`` presets of the peers (merge into ``TTAConfig.PRESETS``; they set ``objective``)."""
