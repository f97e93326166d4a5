"""Adapt stage: per-scene test-time adaptation of the model's LoRA (:func:`selfgeom.tta.loop.run_tta`).

Inputs: the ingested images, the baseline predictions, the filter stage's matches (every match of
the usable pairs, moved to model-input px with ``u' = (u + 0.5) s - 0.5``, with the filter's
``keep``) and the ``select_views`` target. Output (``<scene>/adapt/``): ``lora/`` (peft format,
the best state), ``history.parquet`` (one row per iteration, :data:`~selfgeom.schemas.artifacts.HISTORY_SCHEMA`) and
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
import logging
import math
from collections.abc import Mapping
from typing import Any, ClassVar

from selfgeom import progress
from selfgeom.artifacts.adapt import AdaptRecord, write_adapt_result, write_history
from selfgeom.artifacts.filter import read_filtered
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.artifacts.select_views import read_selected_views
from selfgeom.models.registry import model_code_version, weights_path
from selfgeom.models.runtime import (
    ModelRunConfig,
    canonical_model_options,
    keyed_config,
    parse_model_options,
    resolve_device,
)
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.lock import SceneLock, scene_lock
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, open_resumable
from selfgeom.stages.model_inputs import load_scene_inputs, match_pairs
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.loop import FileCheckpoint, TTAResult, run_tta
from selfgeom.tta.objectives import TTAScene

logger = logging.getLogger(__name__)


def _losses(row: Mapping[str, Any]) -> str:
    """The finite ``loss_*`` terms of a history row, for a progress display."""
    terms = [(k[5:], v) for k, v in row.items() if k.startswith("loss_") and isinstance(v, float) and math.isfinite(v)]
    return " ".join(f"{k}={v:.3g}" for k, v in terms) or str(row.get("skipped") or "")


__all__ = ["CODE_VERSION", "SPEC", "AdaptConfig", "run_adapt"]

CODE_VERSION = "adapt-3"


@dataclasses.dataclass(frozen=True, kw_only=True)
class AdaptConfig(ModelRunConfig):
    """The model to adapt and the TTA settings (presets: those of :class:`TTAConfig`)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        name: {"tta": dict(over)}
        for name, over in TTAConfig.PRESETS.items()  # type: ignore[arg-type]
    }

    tta: TTAConfig = dataclasses.field(default_factory=TTAConfig)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def run_adapt(config: AdaptConfig, layout: RunLayout, scene: str, *, lock: SceneLock | None = None) -> StageResult:
    """Adapt the model to ``scene`` (resumable; see the module docstring)."""
    if lock is None:
        with scene_lock(layout, scene) as held:
            return run_adapt(config, layout, scene, lock=held)
    weights = weights_path(config.model, config.weights)
    key = make_stage_key(
        "adapt", f"{CODE_VERSION}+{model_code_version(config.model)}", keyed_config(config, config.model),
        upstream_keys=SPEC.upstream_keys(layout, scene),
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
    baseline = read_predictions(layout, scene, "baseline").to_output(device)
    pairs = match_pairs(read_filtered(layout, scene), inputs.input_hw, inputs.original_hw)
    target = read_selected_views(layout, scene).target
    tta_scene = TTAScene(scene=scene, view_names=names, pairs=tuple(pairs), images=images.to(device), target=target)
    ckpt = FileCheckpoint(work.dir)
    result: TTAResult = run_tta(
        adapter, inputs, tta_scene, config.tta, baseline=baseline, checkpoint=ckpt,
        on_iteration=lambda done, total, row: progress.report("adapt", done, total, scene=scene, info=_losses(row)),
    )  # fmt: skip
    save_lora(adapter.module, layout.lora_dir(scene, within=work.dir))
    write_history(
        layout.adapt_history(scene, within=work.dir), result.history, stage_key=key.digest, config_json=config.to_json()
    )
    record = AdaptRecord(
        scene=scene, model=config.model, weights=None if weights is None else str(weights), target=result.target,
        best_iteration=result.best_iteration, best_metric=_finite_or_none(result.best_metric),
        stop_reason=result.stop_reason, train_pairs=[list(p) for p in result.train_pairs],
        holdout_pairs=[list(p) for p in result.holdout_pairs], guard_note=result.guard_note,
        lora_targets=list(result.lora_targets), timings=result.timings, iterations=len(result.history),
        model_options=canonical_model_options(config.model_options),
    )  # fmt: skip
    write_adapt_result(layout.adapt_result(scene, within=work.dir), record, stage_key=key.digest)
    ckpt.remove()
    logger.info(
        "scene %s: adapted %d iterations, best %s, stop %s", scene, len(result.history), result.best_iteration,
        result.stop_reason,
    )  # fmt: skip
    return work.finalize({k: float(v) for k, v in result.timings.items()})


SPEC = StageSpec(
    "adapt", "adapt", run_adapt, AdaptConfig, ("ingest", "baseline", "filter", "select_views"), long=True,
    outputs=("history.parquet", "lora", "result.json"),
)  # fmt: skip
