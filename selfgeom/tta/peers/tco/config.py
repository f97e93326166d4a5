"""TCO's settings and the ``TTAConfig`` presets that run it in the shared loop.

Imports nothing from :mod:`selfgeom.tta`, so ``TTAConfig`` can nest :class:`TCOConfig` and merge
:data:`TTA_PRESETS` without an import cycle. Values and their sources are on the fields; deviations
from the public code are stated in :mod:`selfgeom.tta.peers.tco.objective`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig

__all__ = ["TTA_PRESETS", "TCOConfig"]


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


_PRESET: dict[str, Any] = {
    "objective": "tco",
    "lora": {"r": 4, "alpha": 16.0, "dropout": 0.0},
    # Adam (AdamW with no decay) at a constant 5e-4 (ETH3D), clip 1.0, 40 steps
    "optim": {"iterations": 40, "lr": 5e-4, "weight_decay": 0.0, "warmup": 0.0, "final_lr": 5e-4, "clip": 1.0},
    "dwa": {"enabled": False},
    # every view in every step, the target first (TCO optimises on the whole input set)
    "fan": {"views_per_bin": 100_000},
}

TTA_PRESETS: Mapping[str, Mapping[str, Any]] = {
    "tco": _PRESET,
    "tco-smoke": {**_PRESET, "optim": {**_PRESET["optim"], "iterations": 3}, "checkpoint_every": 2},
}
"""``TTAConfig`` presets of TCO (they set ``objective``)."""
