"""Configuration of the synthetic scene generator."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig

__all__ = ["GENERATOR_VERSION", "SyntheticSceneConfig"]

GENERATOR_VERSION = "2"
"""Bumped whenever the same config would render different bytes (part of every cache key)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SyntheticSceneConfig(StageConfig):
    """A procedural scene with exact ground truth; the output is a function of this config only."""

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        # the shipped sample (data/sample_scene) and the demo's default data
        "demo": {
            "kind": "indoor",
            "trajectory": "orbit",
            "n_views": 12,
            "width": 192,
            "height": 144,
            "seed": 2,
            "n_objects": 10,
            "noise_sigma": 1.0,
            "gt_points": 120_000,
        },
        # sg-tiny training scenes (vary seed, kind and trajectory per scene)
        "train": {
            "kind": "indoor",
            "trajectory": "walk",
            "n_views": 16,
            "width": 192,
            "height": 144,
            "n_objects": 12,
            "noise_sigma": 2.0,
            "gt_points": 20_000,
        },
        # accuracy evaluation: 1M GT surface samples, as the DA3 protocol samples its GT meshes
        "eval-indoor": {
            "kind": "indoor",
            "trajectory": "orbit",
            "n_views": 24,
            "width": 256,
            "height": 192,
            "n_objects": 12,
            "gt_points": 1_000_000,
        },
        "eval-outdoor": {
            "kind": "outdoor",
            "trajectory": "orbit",
            "n_views": 24,
            "width": 256,
            "height": 192,
            "n_objects": 14,
            "gt_points": 1_000_000,
        },
    }

    kind: Literal["indoor", "outdoor"] = "indoor"
    """``indoor``: a closed room (every pixel valid). ``outdoor``: ground and buildings under a sky
    whose pixels have invalid depth (0)."""
    trajectory: Literal["walk", "orbit", "look_around"] = "orbit"
    n_views: int = 10
    width: int = 160
    """Image width in pixels."""
    height: int = 120
    fov_deg: float = 60.0
    """Horizontal field of view; square pixels, principal point at the image centre."""
    seed: int = 0
    n_objects: int = 10
    """Furniture pieces (indoor) or buildings and trees (outdoor), besides the room or ground."""
    noise_sigma: float = 0.0
    """Standard deviation of Gaussian image noise, in 8-bit grey levels."""
    texture_scale: float = 1.0
    """Multiplies every texture length scale (below 1: finer textures)."""
    rot_jitter_deg: float = 1.0
    """Hand-held rotation shake per view (standard deviation per axis)."""
    pos_jitter_m: float = 0.01
    """Hand-held position shake per view (indoor; outdoor scales it by 5)."""
    gt_points: int = 100_000
    """Surface samples for the GT point cloud, before the visibility filter of ``gt_coverage``."""
    gt_coverage: Literal["observed", "all"] = "observed"
    """``observed``: keep samples seen (unoccluded, in the frustum) by at least one view, so a
    perfect reconstruction has recall 1; ``all``: every primitive surface."""
    write_normals: bool = False
    """Also write per-view world-frame normals (``normals/*.npy``, float32)."""

    def validate(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ConfigError(f"SyntheticSceneConfig: {message}")

        need(2 <= self.n_views <= 2000, f"n_views must be in [2, 2000], got {self.n_views}")
        need(
            16 <= self.width <= 8192 and 16 <= self.height <= 8192,
            f"width and height must be in [16, 8192], got {self.width}x{self.height}",
        )
        need(
            math.isfinite(self.fov_deg) and 20.0 <= self.fov_deg <= 120.0,
            f"fov_deg must be in [20, 120], got {self.fov_deg}",
        )
        need(0 <= self.seed < 2**63, f"seed must be in [0, 2**63), got {self.seed}")
        need(0 <= self.n_objects <= 64, f"n_objects must be in [0, 64], got {self.n_objects}")
        for name, lo, hi, unit in (
            ("noise_sigma", 0.0, 64.0, " grey levels"),
            ("texture_scale", 0.1, 10.0, ""),
            ("rot_jitter_deg", 0.0, 10.0, ""),
            ("pos_jitter_m", 0.0, 0.1, ""),
        ):
            value = getattr(self, name)
            need(math.isfinite(value) and lo <= value <= hi, f"{name} must be in [{lo:g}, {hi:g}]{unit}, got {value}")
        need(0 <= self.gt_points <= 10_000_000, f"gt_points must be in [0, 1e7], got {self.gt_points}")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (``fx = fy``)."""
        return self.width / (2.0 * math.tan(math.radians(self.fov_deg) / 2.0))
