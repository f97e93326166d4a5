"""Select-views stage: the FAN target view by GRV on the baseline rotations (Algorithm 1, line 4).

Rotations are the baseline's ``cam_from_world[:, :3, :3]``; bins, GRV and ties as in
:mod:`selfgeom.tta.fan`. With ``target="fixed0"`` the target is view 0 and the GRV scores are
still recorded; ``"dynamic"`` starts from the GRV target (the adapt stage re-runs GRV).

Output: ``<scene>/select_views/selection.json`` (read back with :func:`read_selected_views`):
target, GRV candidates, bin width and count, per view the active bins and the entropy it would
have as the target, the target's sources per bin, every view's bin and angle (deg) to the target.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from selfgeom.errors import ArtifactError, BadInputError, GeometryError, SchemaError
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage, upstream_key
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import StageConfig, canonical_json
from selfgeom.stages.baseline import read_predictions
from selfgeom.tta.fan import FANConfig, TargetMode, grv_select, num_bins

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "SelectViewsConfig", "SelectedViews", "read_selected_views", "run_select_views"]

CODE_VERSION = "select_views-1"
_SELECTION_VERSION = 1


@dataclasses.dataclass(frozen=True, kw_only=True)
class SelectViewsConfig(StageConfig):
    """The FAN settings that decide the target (the same fields as :class:`~selfgeom.tta.fan.FANConfig`)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "bin30": {"bin_width_deg": 30.0},
        "bin45": {"bin_width_deg": 45.0},
        "fixed-target": {"target": "fixed0"},
    }

    bin_width_deg: float = dataclasses.field(default=15.0, metadata={"help": "SO(3) angle bin width, deg"})
    target: TargetMode = dataclasses.field(
        default="grv", metadata={"help": "grv (paper), fixed0 (view 0) or dynamic (GRV start, re-run while adapting)"}
    )

    def validate(self) -> None:
        FANConfig(bin_width_deg=self.bin_width_deg, target=self.target)  # same rules


@dataclasses.dataclass(frozen=True)
class SelectedViews:
    """The stored selection. Per view ``v``: ``active_bins[v]`` / ``entropy[v]`` (nats) with ``v``
    as the target, ``bins[v]`` (``-1`` for the target) and ``angles_deg[v]`` to the target;
    ``bin_counts`` sources per bin of the target."""

    scene: str
    view_names: tuple[str, ...]
    target: int
    target_mode: str
    candidates: tuple[int, ...]
    grv_target: int
    bin_width_deg: float
    num_bins: int
    active_bins: tuple[int, ...]
    entropy: tuple[float, ...]
    bins: tuple[int, ...]
    angles_deg: tuple[float, ...]
    bin_counts: tuple[int, ...]

    @property
    def target_name(self) -> str:
        return self.view_names[self.target]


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
    key = make_stage_key("select_views", CODE_VERSION, config, upstream_keys=[upstream_key(layout, scene, "baseline")])

    def write(out: Path) -> dict[str, float]:
        pred = read_predictions(layout, scene, "baseline")
        R = torch.from_numpy(np.ascontiguousarray(pred.cam_from_world[:, :3, :3])).double()
        sel = select_views(R, tuple(pred.image_names), config, scene)
        record = {"selection_version": _SELECTION_VERSION, "stage_key": key.digest, **dataclasses.asdict(sel)}
        atomic_write_bytes(layout.selected_views(scene, within=out), canonical_json(record).encode("utf-8"))
        logger.info(
            "scene %s: target view %s (%s), %d active bins of %d, entropy %.3f",
            scene, sel.target_name, sel.target_mode, sel.active_bins[sel.target], sel.num_bins,
            sel.entropy[sel.target],
        )  # fmt: skip
        return {}

    return run_stage(layout, scene, "select_views", key, write)


def read_selected_views(layout: RunLayout, scene: str) -> SelectedViews:
    """The :class:`SelectedViews` the select_views stage stored for ``scene``."""
    path = layout.selected_views(scene)
    if not path.is_file():
        raise ArtifactError(f"{path} does not exist; run the select_views stage of scene {scene!r}")
    data = json.loads(path.read_text(encoding="utf-8"))
    if data.pop("selection_version", None) != _SELECTION_VERSION:
        raise SchemaError(f"{path}: selection_version is not {_SELECTION_VERSION}; re-run select_views")
    data.pop("stage_key", None)
    fields = {f.name for f in dataclasses.fields(SelectedViews)}
    if set(data) != fields:
        raise SchemaError(f"{path}: keys {sorted(data)} differ from {sorted(fields)}; re-run select_views")
    return SelectedViews(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
