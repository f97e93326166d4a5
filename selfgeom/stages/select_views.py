"""Select-views stage: the FAN target view by GRV on the baseline rotations (Algorithm 1, line 4).

Rotations are the baseline's ``cam_from_world[:, :3, :3]``; bins, GRV and ties as in
:mod:`selfgeom.tta.fan`. With ``target="fixed0"`` the target is view 0 and the GRV scores are
still recorded; ``"dynamic"`` starts from the GRV target (the adapt stage re-runs GRV).

Output: ``<scene>/select_views/selection.json`` (:mod:`selfgeom.artifacts.select_views`):
target, GRV candidates, bin width and count, per view the active bins and the entropy it would
have as the target, the target's sources per bin, every view's bin and angle (deg) to the target.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from selfgeom.artifacts.predictions import read_predictions
from selfgeom.artifacts.select_views import SelectedViews, write_selected_views
from selfgeom.errors import BadInputError, GeometryError
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage
from selfgeom.schemas.config import StageConfig
from selfgeom.tta.fan import FANConfig, TargetMode, grv_select, num_bins

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "SPEC", "SelectViewsConfig", "run_select_views", "select_views"]

CODE_VERSION = "select_views-1"


@dataclasses.dataclass(frozen=True, kw_only=True)
class SelectViewsConfig(StageConfig):
    """The FAN settings that decide the target (the same fields as :class:`~selfgeom.tta.fan.FANConfig`, and
    its presets of them)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        name: FANConfig.PRESETS[name] for name in ("paper", "bin30", "bin45", "fixed-target")
    }

    bin_width_deg: float = dataclasses.field(default=15.0, metadata={"help": "SO(3) angle bin width, deg"})
    target: TargetMode = dataclasses.field(
        default="grv", metadata={"help": "grv (paper), fixed0 (view 0) or dynamic (GRV start, re-run while adapting)"}
    )

    def validate(self) -> None:
        FANConfig(bin_width_deg=self.bin_width_deg, target=self.target)  # same rules


def select_views(R: torch.Tensor, view_names: tuple[str, ...], config: SelectViewsConfig, scene: str) -> SelectedViews:
    """GRV on rotations ``R`` ``(N, 3, 3)`` and the record of the chosen target."""
    try:
        grv = grv_select(R, math.radians(config.bin_width_deg))
    except GeometryError as exc:
        raise BadInputError(str(exc), scene=scene, fix="the scene needs at least two views; ingest more views") from exc
    target = 0 if config.target == "fixed0" else grv.target
    bins = grv.bins(target)
    return SelectedViews(
        scene=scene,
        view_names=tuple(view_names),
        target=target,
        target_mode=config.target,
        candidates=grv.candidates,
        grv_target=grv.target,
        bin_width_deg=config.bin_width_deg,
        num_bins=num_bins(grv.bin_width_rad),
        active_bins=tuple(int(a) for a in grv.active_bins),
        entropy=tuple(float(e) for e in grv.entropy),
        bins=tuple(int(b) for b in bins),
        angles_deg=tuple(float(a) for a in torch.rad2deg(grv.angles_rad[target])),
        bin_counts=tuple(int(c) for c in grv.bin_counts[target]),
    )


def run_select_views(config: SelectViewsConfig, layout: RunLayout, scene: str) -> StageResult:
    """Select the target view of ``scene`` from its baseline rotations and store the selection."""
    key = make_stage_key("select_views", CODE_VERSION, config, upstream_keys=SPEC.upstream_keys(layout, scene))

    def write(out: Path) -> dict[str, float]:
        pred = read_predictions(layout, scene, "baseline")
        R = torch.from_numpy(np.ascontiguousarray(pred.cam_from_world[:, :3, :3])).double()
        sel = select_views(R, tuple(pred.image_names), config, scene)
        write_selected_views(layout.selected_views(scene, within=out), sel, stage_key=key.digest)
        logger.info(
            "scene %s: target view %s (%s), %d active bins of %d, entropy %.3f",
            scene, sel.target_name, sel.target_mode, sel.active_bins[sel.target], sel.num_bins,
            sel.entropy[sel.target],
        )  # fmt: skip
        return {}

    return run_stage(layout, scene, "select_views", key, write)


SPEC = StageSpec(
    "select_views", "select_views", run_select_views, SelectViewsConfig, ("baseline",), outputs=("selection.json",)
)
