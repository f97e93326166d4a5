"""Per-dataset reconstruction-evaluation constants (protocol §3.3, ``depth_anything_3/utils/constants.py``).

All lengths are metres. ``fusion_hw`` is the TSDF fusion resolution when it is not the original
image size (ScanNet++: predicted depth is NEAREST-resized to the raw camera size, then LINEAR to
1024x768). ``crop_margin_m`` crops predicted points to the GT bounding box ± margin before
down-sampling (ScanNet++ only).

``synthetic`` is ours, for selfgeom's procedural rooms and outdoor blocks (metres, a few metres
across, 128x96 to 512x384 renders): a 2 cm TSDF voxel (a render pixel covers 1-3 cm at room
distances, so finer voxels add cost, not detail), the 7Scenes/ETH3D truncation ratio
(``sdf_trunc`` = 5 voxels), no depth truncation, the indoor 5 cm F-score threshold and the eval
voxel equal to the TSDF voxel, as every DA3 dataset does.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any, ClassVar

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = ["DATASETS", "EvalPreset", "get_preset"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalPreset(StageConfig):
    """TSDF fusion and point-cloud metric constants of one dataset. Defaults are ``synthetic``."""

    dataset: str = "synthetic"
    tsdf_voxel_length_m: float = 0.02
    tsdf_sdf_trunc_m: float = 0.10
    tsdf_depth_trunc_m: float = 1e4
    fscore_threshold_m: float = 0.05
    eval_voxel_m: float = 0.02
    num_sample_points: int = 1_000_000
    fusion_hw: tuple[int, int] | None = None
    crop_margin_m: float | None = None
    sample_seed: int = 42
    max_tsdf_blocks: int | None = 100_000
    """Refuse fusions needing more Open3D voxel blocks (80 KiB each; 100k ≈ 8 GiB); None: no limit."""

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "7scenes": {
            "dataset": "7scenes",
            "tsdf_voxel_length_m": 4.0 / 512.0,
            "tsdf_sdf_trunc_m": 0.04,
            "tsdf_depth_trunc_m": 1e6,
            "fscore_threshold_m": 0.05,
            "eval_voxel_m": 4.0 / 512.0,
        },
        "eth3d": {
            "dataset": "eth3d",
            "tsdf_voxel_length_m": 4.0 / 512.0 * 5,
            "tsdf_sdf_trunc_m": 0.04 * 5,
            "tsdf_depth_trunc_m": 1e5,
            "fscore_threshold_m": 0.05 * 5,
            "eval_voxel_m": 4.0 / 512.0 * 5,
        },
        "scannetpp": {
            "dataset": "scannetpp",
            "tsdf_voxel_length_m": 0.02,
            "tsdf_sdf_trunc_m": 0.15,
            "tsdf_depth_trunc_m": 5.0,
            "fscore_threshold_m": 0.05,
            "eval_voxel_m": 0.02,
            "fusion_hw": (768, 1024),
            "crop_margin_m": 0.1,
        },
        "hiroom": {
            "dataset": "hiroom",
            "tsdf_voxel_length_m": 4.0 / 512.0,
            "tsdf_sdf_trunc_m": 0.04,
            "tsdf_depth_trunc_m": 1e4,
            "fscore_threshold_m": 0.05,
            "eval_voxel_m": 4.0 / 512.0,
        },
        "synthetic": {},
        # Our outdoor scenes span ~180 m (buildings up to 60 m out): ETH3D-like threshold, coarser voxels.
        "synthetic-outdoor": {
            "dataset": "synthetic-outdoor",
            "tsdf_voxel_length_m": 0.1,
            "tsdf_sdf_trunc_m": 0.5,
            "tsdf_depth_trunc_m": 1e4,
            "fscore_threshold_m": 0.25,
            "eval_voxel_m": 0.1,
        },
    }

    def validate(self) -> None:
        for name in (
            "tsdf_voxel_length_m",
            "tsdf_sdf_trunc_m",
            "tsdf_depth_trunc_m",
            "fscore_threshold_m",
            "eval_voxel_m",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"EvalPreset.{name} must be > 0, got {getattr(self, name)!r}")
        if self.num_sample_points < 1:
            raise ConfigError(f"EvalPreset.num_sample_points must be >= 1, got {self.num_sample_points}")
        if self.fusion_hw is not None and min(self.fusion_hw) < 1:
            raise ConfigError(f"EvalPreset.fusion_hw must be positive (height, width), got {self.fusion_hw}")
        if self.crop_margin_m is not None and self.crop_margin_m < 0:
            raise ConfigError(f"EvalPreset.crop_margin_m must be >= 0, got {self.crop_margin_m}")


DATASETS: tuple[str, ...] = ("7scenes", "eth3d", "scannetpp", "hiroom", "synthetic", "synthetic-outdoor")
"""Preset names; the first four are the DA3 benchmark datasets of the paper's tables."""


def get_preset(name: str, **overrides: Any) -> EvalPreset:
    """The preset of dataset ``name`` (e.g. ``num_sample_points=20_000`` for a quick run)."""
    return EvalPreset.preset(name, **overrides)
