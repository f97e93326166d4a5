"""Free-Geometry's settings and the ``TTAConfig`` presets that run it in the shared loop.

Imports nothing from :mod:`selfgeom.tta`, so ``TTAConfig`` can nest :class:`FreeGeometryConfig` and
merge :data:`TTA_PRESETS` without an import cycle. Values and their sources are on the fields;
deviations from the public code are stated in :mod:`selfgeom.tta.peers.free_geometry.objective`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig

__all__ = ["TTA_PRESETS", "FreeGeometryConfig"]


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


_PRESET: dict[str, Any] = {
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

TTA_PRESETS: Mapping[str, Mapping[str, Any]] = {
    "free-geometry": _PRESET,
    "free-geometry-smoke": {**_PRESET, "optim": {**_PRESET["optim"], "iterations": 3}, "checkpoint_every": 2},
}
"""``TTAConfig`` presets of Free-Geometry (they set ``objective``)."""
