"""Adapt stage: per-scene test-time adaptation of the model's LoRA (:func:`selfgeom.tta.loop.run_tta`).

Inputs: the ingested images, the baseline predictions, the filter stage's matches (every match of
the usable pairs, moved to model-input px with ``u' = (u + 0.5) s - 0.5``, with the filter's
``keep``) and the ``select_views`` target. Output (``<scene>/adapt/``): ``lora/`` (peft format,
the best state), ``history.parquet`` (one row per iteration, :data:`HISTORY_SCHEMA`) and
``result.json`` (best iteration, stop reason, guard split, timings, target, model, its options,
LoRA targets).

Resumable: the stage works in ``.adapt.partial`` (:func:`~selfgeom.pipeline.store.open_resumable`)
and the loop checkpoints there every ``tta.checkpoint_every`` iterations
(:class:`~selfgeom.tta.loop.FileCheckpoint`: LoRA, AdamW, DWA, sampler and RNG state, best so far,
history), so a killed run resumes and ends with the same weights and history. The checkpoint files
are removed before the output is published.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from selfgeom import progress
from selfgeom.datasets.images import read_image_rgb
from selfgeom.errors import SchemaError
from selfgeom.models.base import ModelInput, VFMAdapter, VFMOutput
from selfgeom.models.registry import model_code_version
from selfgeom.models.runtime import (
    Precision,
    canonical_model_options,
    keyed_config,
    parse_model_options,
    resolve_device,
)
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.lock import SceneLock, scene_lock
from selfgeom.pipeline.store import StageResult, make_stage_key, open_resumable, upstream_key
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import StageConfig, canonical_json
from selfgeom.stages.baseline import Predictions, read_predictions
from selfgeom.stages.filter import FilteredMatches, original_to_model_px, read_filtered
from selfgeom.stages.ingest import read_manifest
from selfgeom.stages.select_views import read_selected_views
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.loop import FileCheckpoint, TTAResult, run_tta
from selfgeom.tta.objectives import MatchPair, TTAScene

logger = logging.getLogger(__name__)


def _losses(row: Mapping[str, Any]) -> str:
    """The finite ``loss_*`` terms of a history row, for a progress display."""
    terms = [(k[5:], v) for k, v in row.items() if k.startswith("loss_") and isinstance(v, float) and math.isfinite(v)]
    return " ".join(f"{k}={v:.3g}" for k, v in terms) or str(row.get("skipped") or "")


__all__ = [
    "CODE_VERSION",
    "HISTORY_SCHEMA",
    "AdaptConfig",
    "AdaptRecord",
    "baseline_output",
    "load_scene_inputs",
    "match_pairs",
    "read_adapt_result",
    "read_history",
    "run_adapt",
    "weights_path",
]

CODE_VERSION = "adapt-3"
RESULT_FILE = "result.json"
_RESULT_VERSION = 1

_F = pa.float64()
HISTORY_SCHEMA = pa.schema(
    [
        ("iteration", pa.int32()), ("lr", _F), ("target_view", pa.int32()), ("views", pa.string()),
        ("n_matches", pa.int32()),
        ("loss_mvc", _F), ("loss_ec", _F), ("loss_pc", _F), ("loss_eds", _F), ("loss_bdc", _F),
        ("raw_mvc_px", _F), ("raw_ec_px", _F),
        ("w_mvc", _F), ("w_ec", _F), ("w_pc", _F), ("w_eds", _F), ("w_bdc", _F),
        ("delta_mvc", _F), ("delta_ec", _F), ("delta_bdc", _F),
        ("grad_cos", _F), ("grad_norm", _F), ("metric", _F), ("select_metric", _F), ("is_best", pa.bool_()),
        ("skipped", pa.string()), ("time_s", _F), ("terms", pa.string()),
    ]
)  # fmt: skip
"""The adapt history table (contract: one row per iteration; NaN for a term that is off).
``terms``: JSON of a peer objective's own loss terms (null for Self-Geometry)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class AdaptConfig(StageConfig):
    """The model to adapt and the TTA settings (presets: those of :class:`TTAConfig`)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        name: {"tta": dict(over)}
        for name, over in TTAConfig.PRESETS.items()  # type: ignore[arg-type]
    }

    model: str = dataclasses.field(default="sg-tiny", metadata={"help": "model registry name"})
    weights: str | None = dataclasses.field(
        default=None, metadata={"help": "local weights file or directory (None: the shipped sg-tiny weights)"}
    )
    device: str = dataclasses.field(
        default="auto", metadata={"help": "torch device: auto (CUDA when available), cpu, cuda, cuda:N"}
    )
    precision: Precision = dataclasses.field(
        default="auto", metadata={"help": "auto: the official inference precision (bf16 on CUDA for VGGT, π3, DA3)"}
    )
    model_options: tuple[str, ...] = dataclasses.field(
        default=(), metadata={"help": "adapter options KEY=VALUE, e.g. long_side=252 (the baseline's)"}
    )
    tta: TTAConfig = dataclasses.field(default_factory=TTAConfig)

    def validate(self) -> None:
        parse_model_options(self.model_options)


def weights_path(model: str, weights: str | None) -> Path | None:
    """The weights file to load: ``weights``, the shipped sg-tiny weights, or None (no file)."""
    if weights is not None:
        return Path(weights)
    if model == "sg-tiny":
        from selfgeom.models.sg_tiny.adapter import default_weights_path

        return default_weights_path()
    return None


def baseline_output(pred: Predictions, device: str | torch.device = "cpu") -> VFMOutput:
    """The stored baseline predictions as a float32 :class:`VFMOutput` on ``device``."""

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=torch.float32)

    return VFMOutput(cam_from_world=t(pred.cam_from_world), K=t(pred.K), depth=t(pred.depth), depth_conf=t(pred.conf))


def match_pairs(
    filtered: FilteredMatches, input_hw: tuple[int, int], original_hw: tuple[tuple[int, int], ...]
) -> list[MatchPair]:
    """Every match of the usable pairs in model-input px, with the filter's ``keep``."""
    out = []
    for p in filtered.usable_pairs():
        uv_i = original_to_model_px(p.uv_i, original_hw[p.i], input_hw)
        uv_j = original_to_model_px(p.uv_j, original_hw[p.j], input_hw)
        out.append(
            MatchPair(
                i=p.i,
                j=p.j,
                uv_i=torch.from_numpy(uv_i).float(),
                uv_j=torch.from_numpy(uv_j).float(),
                keep=torch.from_numpy(np.asarray(p.keep, dtype=bool)),
            )
        )
    return out


def load_scene_inputs(
    layout: RunLayout, scene: str, adapter: VFMAdapter
) -> tuple[ModelInput, torch.Tensor, tuple[str, ...]]:
    """The ingested views preprocessed for ``adapter``, their RGB ``(N, 3, h, w)`` in [0, 1] at the
    model's resolution, and the view names."""
    from selfgeom.models.preprocess import preprocess_images

    manifest = read_manifest(layout, scene)
    images = [read_image_rgb(manifest.resolve(v.image_path), scene=scene) for v in manifest.views]
    inputs = adapter.preprocess(images)
    rule = adapter.input_rule
    unit = (
        inputs
        if rule.normalisation == "unit"
        else preprocess_images(images, dataclasses.replace(rule, normalisation="unit"))
    )
    return inputs, unit.images[0].clamp(0.0, 1.0), tuple(manifest.view_names)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _history_table(history: list[dict[str, Any]]) -> pa.Table:
    cols = {f.name: [row.get(f.name) for row in history] for f in HISTORY_SCHEMA}
    return pa.table(cols, schema=HISTORY_SCHEMA)


def _write_history(path: Path, history: list[dict[str, Any]], key: str, config_json: str) -> None:
    table = _history_table(history).replace_schema_metadata(
        {"kind": "adapt_history", "schema_version": "2", "stage_key": key, "config": config_json}
    )
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    atomic_write_bytes(path, buf.getvalue())


def read_history(layout: RunLayout, scene: str) -> pa.Table:
    """The adapt history table of ``scene`` (schema checked)."""
    path = layout.adapt_history(scene)
    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    if meta.get(b"kind") != b"adapt_history" or not table.schema.remove_metadata().equals(HISTORY_SCHEMA):
        raise SchemaError(f"{path}: not an adapt history table of schema version 2; re-run the adapt stage")
    return table


@dataclasses.dataclass(frozen=True)
class AdaptRecord:
    """``result.json`` of the adapt stage."""

    scene: str
    model: str
    weights: str | None
    target: int
    best_iteration: int | None
    best_metric: float | None
    stop_reason: str | None
    train_pairs: list[list[int]]
    holdout_pairs: list[list[int]]
    guard_note: str
    lora_targets: list[str]
    timings: dict[str, float]
    iterations: int
    model_options: list[str] = dataclasses.field(default_factory=list)
    """The adapter options the LoRA was trained with (:func:`~selfgeom.models.runtime.canonical_model_options`)."""


def read_adapt_result(layout: RunLayout, scene: str) -> AdaptRecord:
    """The adapt stage's ``result.json``."""
    path = layout.stage_file(scene, "adapt", RESULT_FILE)
    data = json.loads(path.read_text(encoding="utf-8"))
    if data.pop("result_version", None) != _RESULT_VERSION:
        raise SchemaError(f"{path}: unknown result_version; re-run the adapt stage")
    data.pop("stage_key", None)
    return AdaptRecord(**data)


def run_adapt(config: AdaptConfig, layout: RunLayout, scene: str, *, lock: SceneLock | None = None) -> StageResult:
    """Adapt the model to ``scene`` (resumable; see the module docstring)."""
    if lock is None:
        with scene_lock(layout, scene) as held:
            return run_adapt(config, layout, scene, lock=held)
    weights = weights_path(config.model, config.weights)
    key = make_stage_key(
        "adapt", f"{CODE_VERSION}+{model_code_version(config.model)}", keyed_config(config, config.model),
        upstream_keys=[upstream_key(layout, scene, s) for s in ("ingest", "baseline", "filter", "select_views")],
        raw_inputs=[] if weights is None else [weights],
    )  # fmt: skip
    work = open_resumable(layout, scene, "adapt", key, lock=lock)
    if work.skipped:
        assert work.result is not None
        return work.result
    from selfgeom.models.lora import save_lora
    from selfgeom.models.registry import get_adapter

    device = resolve_device(config.device)
    adapter = get_adapter(
        config.model, weights=weights, device=device, precision=config.precision,
        **parse_model_options(config.model_options),
    )  # fmt: skip
    inputs, images, names = load_scene_inputs(layout, scene, adapter)
    baseline = baseline_output(read_predictions(layout, scene, "baseline"), device)
    pairs = match_pairs(read_filtered(layout, scene), inputs.input_hw, inputs.original_hw)
    target = read_selected_views(layout, scene).target
    tta_scene = TTAScene(scene=scene, view_names=names, pairs=tuple(pairs), images=images.to(device), target=target)
    ckpt = FileCheckpoint(work.dir)
    result: TTAResult = run_tta(
        adapter, inputs, tta_scene, config.tta, baseline=baseline, checkpoint=ckpt,
        on_iteration=lambda done, total, row: progress.report("adapt", done, total, scene=scene, info=_losses(row)),
    )  # fmt: skip
    save_lora(adapter.module, layout.lora_dir(scene, within=work.dir))
    _write_history(layout.adapt_history(scene, within=work.dir), result.history, key.digest, config.to_json())
    record = AdaptRecord(
        scene=scene, model=config.model, weights=None if weights is None else str(weights), target=result.target,
        best_iteration=result.best_iteration, best_metric=_finite_or_none(result.best_metric),
        stop_reason=result.stop_reason, train_pairs=[list(p) for p in result.train_pairs],
        holdout_pairs=[list(p) for p in result.holdout_pairs], guard_note=result.guard_note,
        lora_targets=list(result.lora_targets), timings=result.timings, iterations=len(result.history),
        model_options=canonical_model_options(config.model_options),
    )  # fmt: skip
    payload = {"result_version": _RESULT_VERSION, "stage_key": key.digest, **dataclasses.asdict(record)}
    atomic_write_bytes(
        layout.stage_file(scene, "adapt", RESULT_FILE, within=work.dir), canonical_json(payload).encode()
    )
    ckpt.remove()
    logger.info(
        "scene %s: adapted %d iterations, best %s, stop %s", scene, len(result.history), result.best_iteration,
        result.stop_reason,
    )  # fmt: skip
    return work.finalize({k: float(v) for k, v in result.timings.items()})
