"""Evaluate stage: DA3-protocol metrics of the scene's prediction sets against a reference.

Sources (``EvaluateConfig.sources``) and their method names in the metric table: ``baseline``
(frozen model), ``predict`` (``self-geometry``, the adapted model), ``export`` (``export``, the
cameras of the exported COLMAP model: the adapted cameras after bundle adjustment) and
``colmap_reference`` (``colmap``, classical SfM). References: ``gt`` (the manifest's GT),
``colmap`` (the colmap_reference stage's poses, for scenes without GT) or ``auto`` (GT when the
manifest has GT poses, else COLMAP).

The modes follow the GT there is: ``recon_unposed`` / ``recon_posed`` need GT geometry (a mesh or
points) and ``depth`` GT depth; a mode without its GT is left out with a note, never failing the
stage. Pose-only cases (a COLMAP model has no depth; a COLMAP reference has no depth or geometry)
compute ``pose`` and ``sim3`` only.

A reconstruction (``colmap_reference``, ``export``) may leave views unregistered. Its ``pose`` row
scores every view pair and counts a pair with an unregistered view as failed (the DA3 protocol's
rule for a missing prediction: its error becomes 1e6 deg); ``pose_registered`` beside it scores the
registered views only, ``registration`` (``num_views``, ``num_registered``, ``ratio``) says how many
there are; ``sim3`` uses the registered views. Under a COLMAP reference, predictions are scored on
the views the reference registered (``reference_coverage``: ``num_views``,
``num_reference_views``, ``ratio``) and the ``colmap`` source is left out (it is the reference).

Output: ``<scene>/evaluate/metrics.parquet`` (schema ``metrics``, long format) and ``notes.json``
(how numbers were made; notes of one method only are prefixed ``[method]``). The preset comes
from the manifest (``SceneGT.eval_preset``) unless the config names one; the ``dataset`` column
is the manifest's preset when it names one (DA3 datasets, outdoor synthetic scenes), else the
loader's dataset (``strecha``, ``middlebury``, ``folder``, ``colmap``, ...).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from selfgeom.artifacts.colmap_reference import read_colmap_reference
from selfgeom.artifacts.evaluate import write_scene_metrics
from selfgeom.artifacts.export import read_exported_model
from selfgeom.artifacts.ingest import read_manifest
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.errors import ArtifactError, BadInputError, ConfigError, GeometryError
from selfgeom.eval.gt import ground_truth_from_manifest, read_gt_geometry
from selfgeom.eval.pose import DEFAULT_AUC_THRESHOLDS_DEG, auc_key, evaluate_poses, pose_auc_da3
from selfgeom.eval.presets import EvalPreset, get_preset
from selfgeom.eval.reference import (
    ReconstructionPoses,
    ground_truth_from_reconstruction,
    predictions_from_reconstruction,
)
from selfgeom.eval.scene import MODES, GroundTruthScene, PredictedScene, evaluate_scene
from selfgeom.eval.tables import MetricRow, metric_rows
from selfgeom.geometry.camera import camera_centers
from selfgeom.geometry.sim3 import align_poses_umeyama
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest

logger = logging.getLogger(__name__)

__all__ = [
    "CODE_VERSION",
    "METHOD_NAMES",
    "EvaluateConfig",
    "dataset_label",
    "evaluate",
    "pose_auc_with_unregistered",
    "resolve_reference",
]

CODE_VERSION = "evaluate-3"

EvalSource = Literal["baseline", "predict", "export", "colmap_reference"]
METHOD_NAMES: dict[str, str] = {
    "baseline": "baseline",
    "predict": "self-geometry",
    "export": "export",
    "colmap_reference": "colmap",
}
"""Method name in the metric table of each source stage."""

_POSE_ONLY_MODES = ("pose", "sim3")
_RECON_MODES = ("recon_unposed", "recon_posed")
_RECONSTRUCTIONS = ("export", "colmap_reference")
"""Sources that are COLMAP models (poses only, possibly not of every view)."""
AUC01_NOTE = "auc01 (AUC@1) is an extension: DA3 reports auc03/05/15/30; same formula, = P(e <= 1 deg)"
"""The note :func:`~selfgeom.eval.scene.evaluate_scene` adds to its pose metrics, added to pose-only ones too."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvaluateConfig(StageConfig):
    preset: str | None = dataclasses.field(
        default=None, metadata={"help": "metric constants (default: the scene's own eval_preset)"}
    )
    num_sample_points: int | None = dataclasses.field(
        default=None, metadata={"help": "points sampled from fused/GT meshes (protocol: 1,000,000)"}
    )
    modes: tuple[str, ...] = dataclasses.field(
        default=MODES, metadata={"help": "metric groups to compute (those without their GT are left out, noted)"}
    )
    sources: tuple[EvalSource, ...] = dataclasses.field(
        default=("baseline", "predict", "export", "colmap_reference"),
        metadata={"help": "prediction sets to score (each must have run; the pipeline drops failed ones)"},
    )
    reference: Literal["gt", "colmap", "auto"] = dataclasses.field(
        default="auto", metadata={"help": "score against GT, the COLMAP reference, or GT when the scene has it"}
    )

    def validate(self) -> None:
        if not self.sources or len(set(self.sources)) != len(self.sources):
            raise ConfigError(f"EvaluateConfig.sources must be non-empty and distinct, got {list(self.sources)}")
        unknown = set(self.modes) - set(MODES)
        if unknown:
            raise ConfigError(f"EvaluateConfig.modes: unknown {sorted(unknown)}; choose from {list(MODES)}")


def resolve_reference(config: EvaluateConfig, manifest: SceneManifest) -> Literal["gt", "colmap"]:
    """``gt`` or ``colmap``: ``auto`` is GT when every view has GT pose and intrinsics."""
    if config.reference != "auto":
        return config.reference
    has_gt = manifest.has_gt_poses and all(v.gt is not None and v.gt.K is not None for v in manifest.views)
    return "gt" if has_gt else "colmap"


def _scored_sources(config: EvaluateConfig, reference: str) -> tuple[str, ...]:
    sources = tuple(s for s in config.sources if not (reference == "colmap" and s == "colmap_reference"))
    if not sources:
        raise ConfigError("EvaluateConfig: against the COLMAP reference, 'colmap_reference' cannot be scored")
    return sources


def _reconstruction_poses(layout: RunLayout, scene: str, source: str, names: tuple[str, ...]) -> ReconstructionPoses:
    if source == "export":
        return predictions_from_reconstruction(read_exported_model(layout, scene), names)
    return predictions_from_reconstruction(read_colmap_reference(layout, scene).reconstruction, names)


def pose_auc_with_unregistered(poses: ReconstructionPoses, gt_cam_from_world: np.ndarray) -> dict[str, float]:
    """AUC over every pair of the N views, a pair with an unregistered view counting as failed.

    The registered pairs' errors are :func:`evaluate_poses`'s; the others are set to 1e6 deg, the
    DA3 protocol's value for a missing (non-finite) prediction. Equals :func:`evaluate_poses` when
    every view is registered.
    """
    n = len(poses.view_names)
    if n < 2:
        raise GeometryError(f"pose AUC needs 2 views, got {n}")
    num_pairs = n * (n - 1) // 2
    errors = np.full(num_pairs, 1e6, dtype=np.float32)
    if poses.num_registered >= 2:
        gt_registered = np.asarray(gt_cam_from_world)[poses.indices]
        registered = evaluate_poses(poses.cam_from_world, gt_registered).errors.max_deg
        errors[: len(registered)] = registered
    return {auc_key(int(T)): pose_auc_da3(errors, int(T)) for T in DEFAULT_AUC_THRESHOLDS_DEG}


def _pose_only_metrics(
    pred_cam_from_world: np.ndarray, gt_cam_from_world: np.ndarray, modes: tuple[str, ...], notes: list[str]
) -> dict[str, dict[str, float]]:
    """``pose`` and (if asked) ``sim3`` exactly as :func:`evaluate_scene` computes them."""
    if len(gt_cam_from_world) < 2:
        notes.append(f"only {len(gt_cam_from_world)} posed view(s): pose metrics need 2")
        return {}
    metrics: dict[str, dict[str, float]] = {"pose": dict(evaluate_poses(pred_cam_from_world, gt_cam_from_world).auc)}
    notes.append(AUC01_NOTE)
    if "sim3" in modes:
        gt_w2c = torch.as_tensor(np.asarray(gt_cam_from_world, dtype=np.float64))
        try:
            aligned, s, _, _ = align_poses_umeyama(
                gt_w2c, torch.as_tensor(np.asarray(pred_cam_from_world, dtype=np.float64)), ransac=True, random_state=42
            )
        except GeometryError as exc:
            notes.append(f"Sim(3) alignment failed ({exc}); sim3 not computed")
        else:
            residual = camera_centers(aligned) - camera_centers(gt_w2c)
            metrics["sim3"] = {"scale": float(s), "centre_rmse_m": float(torch.sqrt((residual**2).sum(-1).mean()))}
    skipped = [m for m in modes if m not in _POSE_ONLY_MODES]
    if skipped:
        notes.append(f"modes {skipped} not computed: poses only (no depth or no GT geometry)")
    return metrics


def _score(
    config: EvaluateConfig,
    layout: RunLayout,
    scene: str,
    manifest: SceneManifest,
    source: str,
    reference: str,
    preset: EvalPreset,
    manifest_gt: Callable[[], GroundTruthScene],
) -> tuple[dict[str, dict[str, float]], list[str]]:
    """Metrics and notes of one source; ``manifest_gt()`` gives the manifest's full GT (read once)."""
    notes: list[str] = []
    n = len(manifest.views)
    modes = tuple(config.modes)
    if reference == "colmap":
        gt_ref, idx = ground_truth_from_reconstruction(
            read_colmap_reference(layout, scene).reconstruction, manifest.view_names
        )
        if source == "export":
            poses = _reconstruction_poses(layout, scene, source, manifest.view_names)
            missing = sorted(set(idx.tolist()) - set(poses.indices.tolist()))
            if missing:
                raise ArtifactError(f"scene {scene!r}: the exported model lacks views {missing}; re-run export")
            cam_from_world = np.empty((n, 4, 4))
            cam_from_world[poses.indices] = poses.cam_from_world
        else:
            cam_from_world = read_predictions(layout, scene, source).cam_from_world
        metrics = _pose_only_metrics(cam_from_world[idx], gt_ref.cam_from_world, modes, notes)
        metrics["reference_coverage"] = {"num_views": n, "num_reference_views": len(idx), "ratio": len(idx) / n}
        notes.append(f"reference: COLMAP poses; scored on the {len(idx)} of {n} views the reference registered")
        return metrics, notes
    if source in _RECONSTRUCTIONS:
        poses = _reconstruction_poses(layout, scene, source, manifest.view_names)
        gt_poses = manifest_gt().cam_from_world
        metrics = _pose_only_metrics(poses.cam_from_world, gt_poses[poses.indices], modes, notes)
        if "pose" in metrics:
            metrics["pose_registered"] = metrics["pose"]
        metrics["pose"] = pose_auc_with_unregistered(poses, gt_poses)
        metrics["registration"] = {
            "num_views": n,
            "num_registered": poses.num_registered,
            "ratio": poses.registration_ratio,
        }
        missing = n - poses.num_registered
        notes.append(
            f"pose: all {n} views registered"
            if missing == 0
            else f"pose: all {n} views, a pair with one of the {missing} unregistered views counting as failed (as "
            f"DA3 scores a missing prediction); pose_registered and sim3: the {poses.num_registered} registered views"
        )
        return metrics, notes
    gt = manifest_gt()
    if gt.points is None and gt.mesh is None and any(m in _RECON_MODES for m in modes):
        notes.append(f"modes {[m for m in modes if m in _RECON_MODES]} not computed: the scene has no GT geometry")
        modes = tuple(m for m in modes if m not in _RECON_MODES)
    pred = read_predictions(layout, scene, source)
    result = evaluate_scene(
        PredictedScene(cam_from_world=pred.cam_from_world, K=pred.K, depth=pred.depth), gt, preset, modes=modes,
    )  # fmt: skip
    return result.metrics, [*notes, *result.notes]


def dataset_label(manifest: SceneManifest, preset: EvalPreset) -> str:
    """The ``dataset`` column: the manifest's own evaluation preset, else the loader's dataset."""
    if manifest.gt is not None and manifest.gt.eval_preset:
        return manifest.gt.eval_preset
    return manifest.dataset or preset.dataset


def _manifest_gt(manifest: SceneManifest, with_geometry: bool) -> GroundTruthScene:
    """The manifest's GT; a GT geometry file that cannot be read is logged and left out (no recon modes)."""
    gt = ground_truth_from_manifest(manifest, with_geometry=False)
    if not with_geometry:
        return gt
    try:
        points, mesh = read_gt_geometry(manifest)
    except BadInputError as exc:
        logger.warning("scene %s: %s; reconstruction metrics left out", manifest.scene_id, exc)
        return gt
    return dataclasses.replace(gt, points=points, mesh=mesh)


def _merge_notes(per_method: dict[str, list[str]]) -> list[str]:
    """Notes every method has, once; the rest prefixed ``[method]``."""
    lists = list(per_method.values())
    common = [note for note in dict.fromkeys(lists[0]) if all(note in other for other in lists[1:])] if lists else []
    out = list(common)
    for method, notes in per_method.items():
        out += [f"[{method}] {note}" for note in dict.fromkeys(notes) if note not in common]
    return out


def evaluate(config: EvaluateConfig, layout: RunLayout, scene: str) -> StageResult:
    """Score every source of ``config.sources`` of ``scene`` and write one metric table."""
    manifest = read_manifest(layout, scene)
    reference = resolve_reference(config, manifest)
    sources = _scored_sources(config, reference)
    upstream = ["ingest", *sources, *(["colmap_reference"] if reference == "colmap" else [])]
    key = make_stage_key(
        "evaluate", CODE_VERSION, {"evaluate": config.to_dict(), "reference": reference},
        upstream_keys=SPEC.upstream_keys(layout, scene, stages=dict.fromkeys(upstream)),
    )  # fmt: skip

    def write(out: Path) -> dict[str, float]:
        name = config.preset or (manifest.gt.eval_preset if manifest.gt else None) or "synthetic"
        overrides = {} if config.num_sample_points is None else {"num_sample_points": config.num_sample_points}
        preset = get_preset(name, **overrides)
        recon = any(m in _RECON_MODES for m in config.modes)
        manifest_gt = functools.cache(functools.partial(_manifest_gt, manifest, recon))
        rows: list[MetricRow] = []
        notes: dict[str, list[str]] = {}
        for source in sources:
            method = METHOD_NAMES[source]
            metrics, notes[method] = _score(config, layout, scene, manifest, source, reference, preset, manifest_gt)
            rows += metric_rows(dataset_label(manifest, preset), scene, method, metrics)
        write_scene_metrics(
            layout, scene, rows, _merge_notes(notes), within=out, stage_key=key.digest, config_json=key.config_json
        )
        return {}

    return run_stage(layout, scene, "evaluate", key, write)


def _narrow(config: EvaluateConfig, usable: Collection[str]) -> EvaluateConfig:
    """``sources`` without the optional upstreams that failed or were not run."""
    kept = tuple(s for s in config.sources if s not in SPEC.optional_upstream or s in usable)
    if not kept:
        raise ConfigError(f"stage 'evaluate': none of the sources {list(config.sources)} is available")
    return config if kept == tuple(config.sources) else config.replace(sources=kept)


SPEC = StageSpec(
    "evaluate",
    "evaluate",
    evaluate,
    EvaluateConfig,
    ("ingest", "baseline"),
    optional_upstream=("predict", "export", "colmap_reference"),
    narrow=_narrow,
    outputs=("metrics.parquet", "notes.json"),
)
