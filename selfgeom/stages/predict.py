"""Predict stage: the adapted model's predictions for every view, or the baseline's if the guard rejects.

The model, weights and adapter options are the adapt stage's (its ``result.json``); its best LoRA is loaded from
``adapt/lora`` and :func:`selfgeom.tta.loop.predict_all_views` runs all views (chunks of
``chunk_size`` that each contain view 0). The no-regression guard (:mod:`selfgeom.tta.guard`)
compares baseline and adapted predictions on the adapt stage's held-out pairs (all their verified
matches in model px) by ``guard_rule``; when it rejects, the baseline predictions are written instead.
Pose-agreement signals decide before the held-out residuals, in this order:

- ``guard_signal="consensus"`` (default): the filter stage's kept matches are triangulated and
  bundle-adjusted twice, as the export does (:func:`~selfgeom.export.colmap.build_model`, default
  options), once from the baseline's and once from the adapted model's cameras. Where both reach
  the same cameras (mutual pose AUC@30 at least ``guard_consensus_min_auc`` on the views both
  adjusted, at least ``guard_min_registered`` of them) the matches determine the cameras and the
  model that agrees better with them is kept (:func:`~selfgeom.tta.guard.consensus_decision`).
- ``"reference"`` (and ``consensus`` where the adjustments disagree): the colmap_reference stage's
  poses where COLMAP registered at least ``guard_min_registered`` of the views (pose agreement,
  AUC@30, of baseline vs adapted; :func:`~selfgeom.tta.guard.reference_decision`).
- ``consensus`` where neither decided but both adjustments ran: the adjustment that kept more
  observations of the matches is the reference, and the model that agrees better with it is kept
  (:func:`~selfgeom.tta.guard.support_decision`).
- ``"holdout"`` (and the others where they do not decide): the held-out residuals.

colmap_reference is an optional upstream: without its output (failed, not run, or the
stage called on its own) it does not decide, and the stage key says which was read.
On the held-out synthetic suite the pose signals were right more often than the held-out one
alone (benchmarks/RESULTS.md, "guard vs GT"). With the guard off in
this config, or no held-out pairs (a scene with too few usable pairs), the adapted predictions are
written and ``guard.json`` says why nothing was checked.

Output (``<scene>/predict/``): ``predictions.zarr`` (the baseline's ``view_predictions`` schema,
at the model's input resolution, attribute ``source`` = ``adapted`` or ``baseline``) and
``guard.json`` (decision, held-out medians, reason).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any, Literal

from selfgeom.artifacts.adapt import read_adapt_result
from selfgeom.artifacts.filter import FilteredMatches, read_filtered
from selfgeom.artifacts.match import read_matches
from selfgeom.artifacts.predictions import read_predictions, write_predictions
from selfgeom.errors import ConfigError
from selfgeom.models.base import VFMOutput
from selfgeom.models.inputs import ModelInput
from selfgeom.models.runtime import AllViewsConfig, keyed_config, parse_model_options, resolve_device
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import canonical_json
from selfgeom.stages.model_inputs import load_scene_inputs, match_pairs
from selfgeom.tta.guard import (
    GuardDecision,
    GuardRule,
    consensus_decision,
    guard_decision,
    reference_decision,
    support_decision,
)
from selfgeom.tta.loop import predict_all_views

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "SPEC", "PredictConfig", "run_predict"]

CODE_VERSION = "predict-3"


@dataclasses.dataclass(frozen=True, kw_only=True)
class PredictConfig(AllViewsConfig):
    """The adapted all-view forward and the no-regression guard."""

    guard: bool = dataclasses.field(
        default=True, metadata={"help": "keep the baseline if held-out residuals get worse"}
    )
    guard_rule: GuardRule = dataclasses.field(
        default="combined",
        metadata={"help": "combined: sqrt(MVC * EC) of the held-out medians must drop; both: neither may rise"},
    )
    guard_signal: Literal["holdout", "reference", "consensus"] = dataclasses.field(
        default="consensus",
        metadata={
            "help": "consensus: agreement with the matches' bundle adjustments from both models' cameras where they "
            "agree, then reference: with the COLMAP reference where it registered enough views, then (consensus) "
            "with the adjustment that kept more observations, then the held-out residuals"
        },
    )
    guard_min_registered: float = dataclasses.field(
        default=0.8, metadata={"help": "pose signals: the share of views COLMAP must register / BA must adjust"}
    )
    guard_consensus_min_auc: float = dataclasses.field(
        default=0.9, metadata={"help": "consensus signal: the two bundle adjustments' mutual pose AUC@30"}
    )

    def validate(self) -> None:
        if not 0.0 < self.guard_min_registered <= 1.0:
            raise ConfigError(f"PredictConfig.guard_min_registered must be in (0, 1], got {self.guard_min_registered}")
        if not 0.0 < self.guard_consensus_min_auc <= 1.0:
            raise ConfigError(
                f"PredictConfig.guard_consensus_min_auc must be in (0, 1], got {self.guard_consensus_min_auc}"
            )
        super().validate()


def run_predict(config: PredictConfig, layout: RunLayout, scene: str) -> StageResult:
    """Write the adapted (or, rejected by the guard, the baseline) predictions of ``scene``."""
    from selfgeom.models.lora import load_lora
    from selfgeom.models.registry import get_adapter

    use_reference = (
        config.guard
        and config.guard_signal in ("reference", "consensus")
        and layout.marker(scene, "colmap_reference").is_file()
    )
    stages = (*SPEC.upstream, "colmap_reference") if use_reference else SPEC.upstream
    upstream = SPEC.upstream_keys(layout, scene, stages=stages)
    record = read_adapt_result(layout, scene)
    key = make_stage_key("predict", CODE_VERSION, keyed_config(config, record.model), upstream_keys=upstream)

    def write(out: Path) -> dict[str, float]:
        device = resolve_device(config.device)
        adapter = get_adapter(
            record.model, weights=record.weights, device=device, precision=config.precision,
            **parse_model_options(record.model_options),
        )  # fmt: skip
        load_lora(adapter.module, layout.lora_dir(scene))
        inputs, _, names = load_scene_inputs(layout, scene, adapter)
        adapted = predict_all_views(adapter, inputs, chunk_size=config.chunk_size)
        baseline = read_predictions(layout, scene, "baseline").to_output(device)
        hold_ids = {tuple(p) for p in record.holdout_pairs}
        filtered = read_filtered(layout, scene)
        pairs = match_pairs(filtered, inputs.input_hw, inputs.original_hw)
        holdout = [p for p in pairs if (p.i, p.j) in hold_ids]
        info: dict[str, Any]
        if not config.guard:
            use, info = adapted, {"checked": False, "accepted": True, "reason": "guard disabled by config"}
        else:
            decision = guard_decision(holdout, baseline, adapted, rule=config.guard_rule) if holdout else None
            consensus, support, note = (
                _bundle_decisions(config, layout, scene, filtered, inputs, baseline, adapted, decision)
                if config.guard_signal == "consensus"
                else (None, None, "")
            )
            if consensus is not None:
                decision = consensus
            else:
                if use_reference:
                    decision = _reference_decision(config, layout, scene, names, baseline, adapted, decision)
                if support is not None and (decision is None or decision.signal == "holdout"):
                    decision = support(holdout=decision)
                if note and decision is not None:  # why the consensus did not decide
                    decision = dataclasses.replace(decision, reason=f"{decision.reason}; {note}")
            if decision is None:
                use, info = (
                    adapted,
                    {"checked": False, "accepted": True, "reason": f"no held-out pairs ({record.guard_note})"},
                )
            else:
                use = adapted if decision.accepted else baseline
                info = {"checked": True, **decision.to_dict()}
        source = "adapted" if use is adapted else "baseline"
        info.update(source=source, holdout_pairs=[list(p) for p in sorted(hold_ids)], stage_key=key.digest)
        write_predictions(
            layout.predictions(scene, "predict", within=out), use, names, model=record.model, stage_key=key.digest,
            extra_attrs={"source": source},
        )  # fmt: skip
        atomic_write_bytes(layout.guard(scene, within=out), canonical_json(_json_ready(info)).encode("utf-8"))
        logger.info("scene %s: predictions from the %s model (%s)", scene, source, info.get("reason"))
        return {}

    return run_stage(layout, scene, "predict", key, write)


def _bundle_decisions(
    config: PredictConfig,
    layout: RunLayout,
    scene: str,
    filtered: FilteredMatches,
    inputs: ModelInput,
    baseline: VFMOutput,
    adapted: VFMOutput,
    holdout: GuardDecision | None,
) -> tuple[GuardDecision | None, Callable[..., GuardDecision] | None, str]:
    """The consensus verdict of the two bundle adjustments (module docstring; None where it does not
    decide), the support verdict to build where it decides (called with ``holdout=``, the held-out
    verdict to record beside it, so that only a deciding verdict is logged; None where one adjustment
    did not run, the observation counts tie or the better-supported one refined too few views), and
    why the consensus did not decide (empty when it did)."""
    import numpy as np
    import torch

    from selfgeom.export.colmap import ExportDegenerateError, build_model, intrinsics_at_original_size

    keypoints = read_matches(layout, scene).keypoints_px
    kept = filtered.kept_keypoint_matches()
    names = filtered.view_names
    image_hw, input_hw = list(inputs.original_hw), inputs.input_hw
    adjusted: list[tuple[np.ndarray, np.ndarray]] = []
    observations: list[int] = []
    for model, out in (("baseline", baseline), ("adapted", adapted)):
        K = intrinsics_at_original_size(out.K.detach().double().cpu().numpy(), input_hw, image_hw)
        try:
            built = build_model(
                names, image_hw, K, out.cam_from_world.detach().double().cpu().numpy(), keypoints, kept, scene=scene
            )
        except ExportDegenerateError as exc:
            logger.info("scene %s: no bundle adjustment from the %s cameras (%s)", scene, model, exc)
            return None, None, f"no bundle adjustment from the {model} cameras ({type(exc).__name__})"
        if not built.refined:
            return None, None, f"the bundle adjustment from the {model} cameras was rejected ({built.rejected})"
        adjusted.append(built.adjusted_poses())
        observations.append(int(built.reconstruction.compute_num_observations()))
    n_base, n_adapted = observations
    (T_b, ok_b), (T_a, ok_a) = adjusted
    enough = max(2, math.ceil(config.guard_min_registered * len(names)))
    support: Callable[..., GuardDecision] | None = None
    if n_base != n_adapted:
        T_s, ok_s = adjusted[int(n_adapted > n_base)]  # the better-supported adjustment
        views = np.flatnonzero(ok_s)
        if len(views) >= enough:
            support = functools.partial(
                support_decision, T_s[views], views, baseline, adapted, observations_base=n_base,
                observations_adapted=n_adapted,
            )  # fmt: skip

    both = np.flatnonzero(ok_b & ok_a)
    if len(both) < enough:
        return None, support, f"the bundle adjustments refined {len(both)} of {len(names)} views in common"
    with torch.no_grad():
        verdict = consensus_decision(
            T_b[both], T_a[both], both, baseline, adapted, min_consensus=config.guard_consensus_min_auc,
            holdout=holdout,
        )  # fmt: skip
    if verdict is None:
        note = f"the bundle adjustments from the two models' cameras disagree (AUC@30 < {config.guard_consensus_min_auc:g})"
        return None, support, note
    return dataclasses.replace(verdict, ba_observations_base=n_base, ba_observations_adapted=n_adapted), support, ""


def _reference_decision(
    config: PredictConfig,
    layout: RunLayout,
    scene: str,
    names: tuple[str, ...],
    baseline: VFMOutput,
    adapted: VFMOutput,
    holdout: GuardDecision | None,
) -> GuardDecision | None:
    """The COLMAP-agreement verdict where the reference registered enough views, else ``holdout``'s
    (its reason then says why the reference did not decide)."""
    import torch

    from selfgeom.artifacts.colmap_reference import read_colmap_reference
    from selfgeom.eval.reference import predictions_from_reconstruction

    poses = predictions_from_reconstruction(read_colmap_reference(layout, scene).reconstruction, names)
    if poses.registration_ratio >= config.guard_min_registered:
        with torch.no_grad():
            return reference_decision(poses.cam_from_world, poses.indices, baseline, adapted, holdout=holdout)
    note = (
        f"the COLMAP reference registered {poses.num_registered} of {len(names)} views "
        f"(< {config.guard_min_registered:.0%}): held-out residuals decide"
    )
    logger.info("scene %s: %s", scene, note)
    return None if holdout is None else dataclasses.replace(holdout, reason=f"{holdout.reason}; {note}")


def _narrow(config: PredictConfig, usable: Collection[str]) -> PredictConfig:
    """The held-out signal where the COLMAP reference is not available."""
    if config.guard_signal == "reference" and "colmap_reference" not in usable:
        return config.replace(guard_signal="holdout")
    return config


SPEC = StageSpec(
    "predict",
    "predict",
    run_predict,
    PredictConfig,
    ("adapt", "baseline", "filter", "match", "ingest"),
    optional_upstream=("colmap_reference",),
    narrow=_narrow,
    outputs=("guard.json", "predictions.zarr"),
)


def _json_ready(info: dict[str, Any]) -> dict[str, Any]:
    """Non-finite medians become None: NaN (no matches) and inf (a residual of a point behind a
    camera, e.g. with random weights); canonical JSON has neither."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in info.items()}
