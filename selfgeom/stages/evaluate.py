"""Evaluate stage: DA3-protocol metrics of a prediction set against the scene's ground truth.

Output: ``<scene>/evaluate/metrics.parquet`` (schema ``metrics``, long format) plus the notes of
how numbers were made (``notes.json``). The preset comes from the manifest (``SceneGT.eval_preset``)
unless the config names one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Literal

from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.presets import get_preset
from selfgeom.eval.scene import MODES, PredictedScene, evaluate_scene
from selfgeom.eval.tables import MetricRow, metric_rows, read_metrics, write_metrics
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage, upstream_key
from selfgeom.schemas.config import StageConfig
from selfgeom.stages.baseline import read_predictions
from selfgeom.stages.ingest import read_manifest

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "EvaluateConfig", "evaluate", "read_scene_metrics"]

CODE_VERSION = "evaluate-1"


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvaluateConfig(StageConfig):
    preset: str | None = dataclasses.field(
        default=None, metadata={"help": "metric constants (default: the scene's own eval_preset)"}
    )
    num_sample_points: int | None = dataclasses.field(
        default=None, metadata={"help": "points sampled from fused/GT meshes (protocol: 1,000,000)"}
    )
    modes: tuple[str, ...] = dataclasses.field(default=MODES, metadata={"help": "metric groups to compute"})
    prediction_stage: Literal["baseline", "predict"] = dataclasses.field(
        default="baseline", metadata={"help": "which prediction set to score"}
    )
    method: str = dataclasses.field(default="baseline", metadata={"help": "method name in the metric table"})


def evaluate(config: EvaluateConfig, layout: RunLayout, scene: str) -> StageResult:
    """Score the ``prediction_stage`` predictions of ``scene`` and write its metric table."""
    manifest = read_manifest(layout, scene)
    key = make_stage_key(
        "evaluate", CODE_VERSION, config,
        upstream_keys=[upstream_key(layout, scene, "ingest"), upstream_key(layout, scene, config.prediction_stage)],
    )

    def write(out: Path) -> dict[str, float]:
        name = config.preset or (manifest.gt.eval_preset if manifest.gt else None) or "synthetic"
        overrides = {} if config.num_sample_points is None else {"num_sample_points": config.num_sample_points}
        preset = get_preset(name, **overrides)
        pred = read_predictions(layout, scene, config.prediction_stage)
        gt = ground_truth_from_manifest(manifest)
        result = evaluate_scene(
            PredictedScene(cam_from_world=pred.cam_from_world, K=pred.K, depth=pred.depth), gt, preset,
            modes=config.modes,
        )
        rows = metric_rows(preset.dataset, scene, config.method, result)
        write_metrics(layout.metrics(scene, within=out), rows, stage_key=key.digest, config_json=key.config_json)
        layout.stage_file(scene, "evaluate", "notes.json", within=out).write_text(
            json.dumps(list(result.notes), indent=1), encoding="utf-8"
        )
        return {}

    return run_stage(layout, scene, "evaluate", key, write)


def read_scene_metrics(layout: RunLayout, scene: str) -> tuple[list[MetricRow], list[str]]:
    """The metric rows and notes the evaluate stage wrote for ``scene``."""
    notes_path = layout.stage_file(scene, "evaluate", "notes.json")
    notes = json.loads(notes_path.read_text(encoding="utf-8")) if notes_path.is_file() else []
    return read_metrics(layout.metrics(scene)), notes
