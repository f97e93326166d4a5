"""Configuration of the TTA loop (paper Supp. hyper-parameter table) and its presets.

``TTAConfig`` nests the LoRA, loss, DWA, FAN, optimiser, re-filter and guard settings. Presets:

- ``paper``: the paper's values exactly (T = 50, AdamW lr 5e-5, wd 0.05, cosine with 5 % warm-up
  to 1e-8, clip 5, LoRA r = alpha = 64, dropout 0.1, all five losses with lambda 1, Huber, DWA
  T = 1 clamped to [0.5, 2], EC-preserving GD, FAN 15 deg GRV sequential, EC+MVC re-filter).
- ``sg-tiny``: what works for the small CPU model; deviations are listed on the preset.
- ``smoke``: ``sg-tiny`` with 4 iterations, for tests.
- ablations (on top of ``paper``): ``no-mvc``, ``no-ec``, ``gd-none``, ``gd-mvc-preserving``,
  ``gd-bidirectional``, ``fixed-target``, ``dynamic-target``, ``bin30``, ``bin45``, ``order-asc``,
  ``order-desc``, ``no-refilter``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

from selfgeom.errors import ConfigError
from selfgeom.matching.filtering import FilterConfig
from selfgeom.models.lora import LoRAConfig
from selfgeom.schemas.config import StageConfig
from selfgeom.tta.fan import FANConfig
from selfgeom.tta.gd import GDMode
from selfgeom.tta.peers.free_geometry import config as free_geometry
from selfgeom.tta.peers.free_geometry.config import FreeGeometryConfig
from selfgeom.tta.peers.tco import config as tco
from selfgeom.tta.peers.tco.config import TCOConfig

__all__ = ["DWAConfig", "GuardConfig", "LossConfig", "ObjectiveName", "OptimConfig", "TTAConfig"]

ObjectiveName = Literal["self-geometry", "free-geometry", "tco"]
"""Objectives the loop can run (see :mod:`selfgeom.tta.objectives`)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class LossConfig(StageConfig):
    """Which Self-Geometry losses are on, their static weights ``lambda_k`` and robustification."""

    use_mvc: bool = True
    """Multi-view consistency: reprojection of the filtered matches through depth and poses (paper Eq. mvc)."""
    use_ec: bool = True
    """Epipolar consistency: Sampson distance of the filtered matches under the predicted poses and intrinsics."""
    use_pc: bool = True
    """Photometric consistency: Monodepth2 SSIM + L1 error of each source image warped into the target view."""
    use_eds: bool = True
    """Edge-aware depth smoothness."""
    use_bdc: bool = True
    """Baseline depth consistency: the adapted depth stays near the frozen model's on its confident pixels
    (scale-aligned)."""
    lambda_mvc: float = 1.0
    """Static weight of MVC (multiplies the DWA weight)."""
    lambda_ec: float = 1.0
    """Static weight of EC."""
    lambda_pc: float = 1.0
    """Static weight of the photometric term."""
    lambda_eds: float = 1.0
    """Static weight of the smoothness term."""
    lambda_bdc: float = 1.0
    """Static weight of the baseline-depth term."""
    huber: bool = True
    """Huber-robustify MVC, EC, PC and BDC (EDS is always plain)."""
    huber_drop_top: float = 0.1
    """Share of the largest baseline residuals ignored when the MVC/EC deltas are fixed."""
    delta_mode: Literal["baseline", "reestimate"] = "baseline"
    """MVC/EC Huber deltas: ``baseline`` (paper) fixed once from the baseline's residuals on the
    training matches; ``reestimate`` from the current residuals of every iteration (as the PC and
    BDC deltas), so they shrink as the predictions improve and outliers stay in the linear part."""
    bdc_q: float = 0.5
    """BDC uses the top-``q`` share of the baseline's confidence."""
    pc_alpha: float = 0.85
    """SSIM weight of the photometric loss."""
    min_matches: int = 16
    """An iteration whose target-source matches (after re-filtering) are fewer is skipped."""

    def validate(self) -> None:
        if not (self.use_mvc or self.use_ec or self.use_pc or self.use_eds or self.use_bdc):
            raise ConfigError("LossConfig: at least one loss must be on")
        for name in ("mvc", "ec", "pc", "eds", "bdc"):
            if getattr(self, f"lambda_{name}") < 0:
                raise ConfigError(f"LossConfig.lambda_{name} must be >= 0")
        if not 0.0 <= self.huber_drop_top < 1.0 or not 0.0 < self.bdc_q <= 1.0 or not 0.0 <= self.pc_alpha <= 1.0:
            raise ConfigError("LossConfig: need 0 <= huber_drop_top < 1, 0 < bdc_q <= 1, 0 <= pc_alpha <= 1")
        if self.min_matches < 1:
            raise ConfigError(f"LossConfig.min_matches must be >= 1, got {self.min_matches}")

    def enabled(self) -> tuple[str, ...]:
        """Names of the losses that are on, in the fixed order mvc, ec, pc, eds, bdc."""
        return tuple(n for n in ("mvc", "ec", "pc", "eds", "bdc") if getattr(self, f"use_{n}"))


@dataclasses.dataclass(frozen=True, kw_only=True)
class DWAConfig(StageConfig):
    """Dynamic Weight Averaging (paper Eq. dwa)."""

    enabled: bool = True
    """Off: every loss weight is 1 (times its ``lambda``)."""
    temperature: float = 1.0
    """Softmax temperature ``T`` over the losses' descent ratios."""
    ratio_clamp: tuple[float, float] = (0.5, 2.0)
    """Bounds ``(lo, hi)`` of each loss's ratio of its last two values before the softmax."""

    def validate(self) -> None:
        lo, hi = self.ratio_clamp
        if self.temperature <= 0 or not 0 < lo <= hi:
            raise ConfigError("DWAConfig: need temperature > 0 and 0 < ratio_clamp[0] <= ratio_clamp[1]")


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimConfig(StageConfig):
    """AdamW with a linear warm-up then cosine decay (see :mod:`selfgeom.tta.schedule`)."""

    iterations: int = 50
    """AdamW steps (paper: 50)."""
    lr: float = 5e-5
    """Peak learning rate of the LoRA parameters (paper: 5e-5)."""
    weight_decay: float = 0.05
    """AdamW weight decay."""
    warmup: float = 0.05
    """Share of the iterations spent in linear warm-up (rounded up to whole iterations)."""
    final_lr: float = 1e-8
    """Learning rate at the end of the cosine decay."""
    clip: float = 5.0
    """Global L2 norm the combined gradient is clipped to (0: no clipping)."""

    def validate(self) -> None:
        if self.iterations < 1 or self.lr <= 0 or self.weight_decay < 0 or self.final_lr < 0 or self.clip < 0:
            raise ConfigError("OptimConfig: need iterations >= 1, lr > 0, weight_decay >= 0, final_lr >= 0, clip >= 0")
        if not 0.0 <= self.warmup < 1.0:
            raise ConfigError(f"OptimConfig.warmup must be in [0, 1), got {self.warmup}")
        if self.final_lr > self.lr:
            raise ConfigError(f"OptimConfig.final_lr {self.final_lr} exceeds lr {self.lr}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class GuardConfig(StageConfig):
    """No-regression guard (beyond the paper; :mod:`selfgeom.tta.guard`)."""

    enabled: bool = True
    """Hold out pairs and keep the baseline when adaptation does not lower their residuals (off: the kept state is
    used as is)."""
    holdout_fraction: float = 0.2
    """Share of the usable pairs held out of training (whole pairs, at least one)."""
    min_usable_pairs: int = 3
    """Below this many usable pairs nothing is held out and the guard is off (reason recorded)."""
    min_train_pairs_per_view: int = 0
    """A pair is not held out when that would leave one of its views with fewer training pairs than
    this (a view whose every pair is held out gets no supervision, and its pose drifts); the next
    pair of the seeded order is taken instead, so fewer may be held out. 0 (default, and the sg-tiny
    preset's): any pair may be held out. The demo presets set 1 (RunConfig presets ``demo``, ``fast``):
    on the sample scene with ALIKED + LightGlue (20 usable pairs) the two of six TTA seeds whose hold-out
    starved a view went from AUC@30 0.232 / 0.158 (kept / dropped) to 0.523 / 0.460 (both kept; six-seed
    mean 0.381 -> 0.470, benchmarks/bench_demo_matchers.py). It stays 0 in the sg-tiny preset as the
    rule is mixed with SIFT (the one changed demo seed fell from 0.488 to 0.302; the three changed
    held-out suite scenes, unguarded, moved 0.115 -> 0.130, 0.097 -> 0.090, 0.022 -> 0.016) and leaves
    the real scenes' splits as they are (every view keeps several training pairs)."""

    def validate(self) -> None:
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ConfigError(f"GuardConfig.holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if self.min_usable_pairs < 2:
            raise ConfigError("GuardConfig.min_usable_pairs must be >= 2 (one pair must stay for training)")
        if self.min_train_pairs_per_view < 0:
            raise ConfigError(f"GuardConfig.min_train_pairs_per_view must be >= 0, got {self.min_train_pairs_per_view}")


_SG_TINY: dict[str, Any] = {
    # Deviations from the paper for sg-tiny, each measured in benchmarks/RESULTS.md ("Quality" and
    # "What the recipe fixes" there): sg-tiny solves its cameras from the views it is given, so
    # every iteration shows it all views (views_per_bin covers every bin member) and MVC / EC
    # supervise every training pair among them (supervision), the kept state is the one that is
    # most consistent on one fixed all-view batch (select), the MVC / EC Huber deltas follow the
    # current residuals (delta_mode), and 100 iterations at lr 3e-3 with LoRA rank 16 (the paper:
    # 50 at 5e-5, rank 64; at 50 iterations the kept state was the last one on most scenes).
    "lora": {"r": 16, "alpha": 16.0},
    "optim": {"lr": 3e-3, "iterations": 100},
    "fan": {"views_per_bin": 64},
    "supervision": "all_pairs",
    "select": "fixed_batch",
    "losses": {"delta_mode": "reestimate"},
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class TTAConfig(StageConfig):
    """Everything :func:`selfgeom.tta.loop.run_tta` needs besides the model and the scene."""

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "paper": {},
        "sg-tiny": _SG_TINY,
        "smoke": {
            **_SG_TINY,
            "optim": {**_SG_TINY["optim"], "iterations": 4},
            "checkpoint_every": 2,
            "select_every": 2,
        },
        "no-mvc": {"losses": {"use_mvc": False}},
        "no-ec": {"losses": {"use_ec": False}},
        "gd-none": {"gd": "none"},
        "gd-mvc-preserving": {"gd": "mvc_preserving"},
        "gd-bidirectional": {"gd": "bidirectional"},
        "fixed-target": {"fan": {"target": "fixed0"}},
        "dynamic-target": {"fan": {"target": "dynamic"}},
        "bin30": {"fan": {"bin_width_deg": 30.0}},
        "bin45": {"fan": {"bin_width_deg": 45.0}},
        "order-asc": {"fan": {"order": "asc_matches"}},
        "order-desc": {"fan": {"order": "desc_matches"}},
        "no-refilter": {"refilter": False},
        **free_geometry.TTA_PRESETS,  # free-geometry, free-geometry-smoke
        **tco.TTA_PRESETS,  # tco, tco-smoke
    }

    objective: ObjectiveName = "self-geometry"
    """``self-geometry`` (this package's method) or a peer's test-time objective (``free-geometry``, ``tco``)."""
    lora: LoRAConfig = dataclasses.field(default_factory=LoRAConfig)
    losses: LossConfig = dataclasses.field(default_factory=LossConfig)
    dwa: DWAConfig = dataclasses.field(default_factory=DWAConfig)
    gd: GDMode = "ec_preserving"
    """Gradient Disentanglement of (MVC, EC); the paper projects MVC orthogonal to EC."""
    gd_scope: Literal["mvc", "mvc_aux"] = "mvc"
    """``mvc`` (paper): only the MVC gradient is disentangled, the auxiliary terms' gradient is added
    after; ``mvc_aux``: the auxiliary terms are summed with MVC before GD (one backward pass fewer)."""
    supervision: Literal["target", "all_pairs"] = "target"
    """Which matched pairs of an iteration's views MVC and EC supervise: ``target`` (paper) the
    target-source pairs; ``all_pairs`` every training pair among the sampled views (both
    orientations), so no sampled view is placed only through the model's own cross-view links."""
    fan: FANConfig = dataclasses.field(default_factory=FANConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    select: Literal["train_batch", "fixed_batch"] = "train_batch"
    """How the kept (best) LoRA state is chosen: ``train_batch`` (paper) the lowest checkpoint
    metric of the training forwards, each on the iteration's own views; ``fixed_batch`` the lowest
    consistency of one fixed batch (all views, every training pair's filter-kept matches,
    ``sqrt(median EC * median MVC)``), measured without gradient every ``select_every``
    iterations and after the last, so every candidate is scored on the same views and matches."""
    select_every: int = 5
    """Iterations between ``fixed_batch`` evaluations."""
    refilter: bool = True
    """Re-filter the sampled target-source matches (EC then MVC) with the current predictions
    before every iteration (paper); off: use the filter stage's decision throughout."""
    filter: FilterConfig = dataclasses.field(default_factory=FilterConfig)
    """Thresholds of the per-iteration re-filter."""
    guard: GuardConfig = dataclasses.field(default_factory=GuardConfig)
    seed: int = 0
    """Seeds the torch RNG of the loop (LoRA dropout) and the view sampler."""
    checkpoint_every: int = 10
    """Iterations between resumable checkpoints (with a checkpoint writer)."""
    free_geometry: FreeGeometryConfig = dataclasses.field(default_factory=FreeGeometryConfig)
    """Settings of ``objective = "free-geometry"`` (the objective in :mod:`selfgeom.tta.peers.free_geometry.objective`)."""
    tco: TCOConfig = dataclasses.field(default_factory=TCOConfig)
    """Settings of ``objective = "tco"`` (the objective in :mod:`selfgeom.tta.peers.tco.objective`)."""

    def validate(self) -> None:
        if self.checkpoint_every < 1:
            raise ConfigError(f"TTAConfig.checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.seed < 0:
            raise ConfigError(f"TTAConfig.seed must be >= 0, got {self.seed}")
        if self.select_every < 1:
            raise ConfigError(f"TTAConfig.select_every must be >= 1, got {self.select_every}")
