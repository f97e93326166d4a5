"""The evaluate stage's metric table (schema ``metrics``, :mod:`selfgeom.eval.tables`) and its notes."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from selfgeom.eval.tables import MetricRow, read_metrics, write_metrics
from selfgeom.pipeline.layout import RunLayout

__all__ = ["read_scene_metrics", "write_scene_metrics"]


def write_scene_metrics(
    layout: RunLayout, scene: str, rows: Sequence[MetricRow], notes: Sequence[str], *, within: Path,
    stage_key: str, config_json: str,
) -> None:  # fmt: skip
    """Store the metric rows and the notes on how they were made in the stage directory ``within``."""
    write_metrics(layout.metrics(scene, within=within), rows, stage_key=stage_key, config_json=config_json)
    layout.metric_notes(scene, within=within).write_text(json.dumps(list(notes), indent=1), encoding="utf-8")


def read_scene_metrics(layout: RunLayout, scene: str) -> tuple[list[MetricRow], list[str]]:
    """The metric rows and notes the evaluate stage wrote for ``scene``."""
    notes_path = layout.metric_notes(scene)
    notes = json.loads(notes_path.read_text(encoding="utf-8")) if notes_path.is_file() else []
    return read_metrics(layout.metrics(scene)), notes
