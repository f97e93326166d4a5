"""The one place that derives artifact paths: ``<root>/<scene>/<stage>/...``.

Tree of a run root::

    <root>/_cache/                        generated inputs shared by runs (synthetic scenes)
    <root>/_logs/                         run-level logs (the temporary Prefect server's output)
    <root>/<scene>/.lock                  per-scene lock file (see selfgeom.pipeline.lock)
    <root>/<scene>/_logs/                 per-scene logs
    <root>/<scene>/_report/               the scene's HTML report (selfgeom.report)
    <root>/_report/                       the batch HTML report over all scenes
    <root>/<scene>/<stage>/_SUCCESS.json  completion marker, written last
    <root>/<scene>/.<stage>.tmp-<id>/     a stage being written (removed if stale)
    <root>/<scene>/.<stage>.old-<id>/     a replaced stage being deleted
    <root>/<scene>/.<stage>.partial/      a resumable stage's working directory

Scene ids are :func:`~selfgeom.schemas.manifest.sanitize_scene_id` outputs; such ids never start
with ``.`` or ``_``, so they cannot collide with the names above. Artifact methods take
``within=``: the directory that stands in for the stage directory while a stage is being written
(the temporary or ``.partial`` directory that :mod:`selfgeom.pipeline.store` hands to the stage).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal, get_args

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.schemas.manifest import sanitize_scene_id

__all__ = ["MARKER_NAME", "STAGES", "PredictionStage", "RunLayout", "StageName", "check_scene", "check_stage"]

StageName = Literal[
    "ingest",
    "baseline",
    "match",
    "filter",
    "select_views",
    "adapt",
    "predict",
    "export",
    "evaluate",
    "colmap_reference",
]
STAGES: tuple[StageName, ...] = get_args(StageName)

PredictionStage = Literal["baseline", "predict"]
"""Stages that write per-view predictions: the frozen model (``baseline``) and the adapted one."""

MARKER_NAME = "_SUCCESS.json"


def check_stage(stage: str) -> StageName:
    """``stage`` if it is a known stage name, else :class:`ConfigError`."""
    if stage not in STAGES:
        raise ConfigError(f"unknown stage {stage!r}; stages are {list(STAGES)}")
    return stage  # type: ignore[return-value]


def check_scene(scene: str) -> str:
    """``scene`` if it is already a sanitised scene id, else :class:`BadInputError`."""
    clean = sanitize_scene_id(str(scene))  # raises BadInputError if nothing is left
    if clean != scene:
        raise BadInputError(
            f"scene id {scene!r} is not sanitised",
            fix=f"use sanitize_scene_id({scene!r}) (gives {clean!r}) when creating the manifest",
        )
    return scene


def _check_name(name: str, what: str) -> str:
    if not name or "/" in name or "\\" in name or name in (".", "..") or name.startswith((".", "_")):
        raise BadInputError(f"{what} {name!r} must be one plain path component not starting with '.' or '_'")
    return name


@dataclasses.dataclass(frozen=True)
class RunLayout:
    """Every path of a run root. ``root`` is made absolute; nothing is created on disk here."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root).expanduser().absolute())

    # ---- run level --------------------------------------------------------------------------

    def cache_dir(self) -> Path:
        """Generated inputs shared across scenes and runs (e.g. synthetic scenes)."""
        return self.root / "_cache"

    def run_logs(self) -> Path:
        """Run-level log files (not per scene)."""
        return self.root / "_logs"

    def batch_report_dir(self) -> Path:
        """Default directory of the batch HTML report (``index.html``, one folder per scene)."""
        return self.root / "_report"

    def scene_ids(self) -> list[str]:
        """Scene ids that have a directory under ``root``, sorted."""
        if not self.root.is_dir():
            return []
        out = []
        for p in self.root.iterdir():
            if p.is_dir() and not p.name.startswith((".", "_")) and sanitize_scene_id(p.name) == p.name:
                out.append(p.name)
        return sorted(out)

    # ---- scene level ------------------------------------------------------------------------

    def scene_dir(self, scene: str) -> Path:
        return self.root / check_scene(scene)

    def lock(self, scene: str) -> Path:
        """The scene's lock file (never deleted; the lock is the flock on it, not its existence)."""
        return self.scene_dir(scene) / ".lock"

    def logs(self, scene: str) -> Path:
        """Directory for the scene's log files."""
        return self.scene_dir(scene) / "_logs"

    def report_dir(self, scene: str) -> Path:
        """Default directory of the scene's HTML report (``index.html`` and ``figures/``)."""
        return self.scene_dir(scene) / "_report"

    # ---- stage directories ------------------------------------------------------------------

    def stage_dir(self, scene: str, stage: StageName) -> Path:
        return self.scene_dir(scene) / check_stage(stage)

    def marker(self, scene: str, stage: StageName) -> Path:
        """The stage's ``_SUCCESS.json``; the stage is complete iff it exists with the right key."""
        return self.stage_dir(scene, stage) / MARKER_NAME

    def stage_tmp(self, scene: str, stage: StageName, token: str) -> Path:
        """A temporary sibling where one attempt at ``stage`` is written before the rename."""
        return self.scene_dir(scene) / f".{check_stage(stage)}.tmp-{_check_name(token, 'token')}"

    def stage_old(self, scene: str, stage: StageName, token: str) -> Path:
        """Where a replaced stage directory is moved before it is deleted."""
        return self.scene_dir(scene) / f".{check_stage(stage)}.old-{_check_name(token, 'token')}"

    def stage_partial(self, scene: str, stage: StageName) -> Path:
        """The working directory of a resumable stage; survives crashes until finalised."""
        return self.scene_dir(scene) / f".{check_stage(stage)}.partial"

    def stale_siblings(self, scene: str, stage: StageName) -> list[Path]:
        """Existing ``.tmp-*`` / ``.old-*`` leftovers of ``stage`` (not the ``.partial`` dir)."""
        d = self.scene_dir(scene)
        if not d.is_dir():
            return []
        s = check_stage(stage)
        return sorted(p for p in d.iterdir() if p.name.startswith((f".{s}.tmp-", f".{s}.old-")))

    def _in(self, scene: str, stage: StageName, within: Path | None) -> Path:
        return self.stage_dir(scene, stage) if within is None else Path(within)

    def stage_file(self, scene: str, stage: StageName, name: str, *, within: Path | None = None) -> Path:
        """Any other file or directory ``name`` of a stage (one plain component)."""
        if name == MARKER_NAME:
            raise BadInputError(f"{MARKER_NAME} is written by the stage runner, not by stages")
        return self._in(scene, stage, within) / _check_name(name, "artifact name")

    # ---- artifacts --------------------------------------------------------------------------

    def manifest(self, scene: str, *, within: Path | None = None) -> Path:
        """Scene manifest JSON, written by ``ingest``."""
        return self._in(scene, "ingest", within) / "manifest.json"

    def images(self, scene: str, *, within: Path | None = None) -> Path:
        """Zarr ``view_images`` group: the views at model resolution, written by ``ingest``."""
        return self._in(scene, "ingest", within) / "images.zarr"

    def keypoints(self, scene: str, *, within: Path | None = None) -> Path:
        """Parquet ``keypoints`` table, written by ``match``."""
        return self._in(scene, "match", within) / "keypoints.parquet"

    def matches(self, scene: str, *, within: Path | None = None) -> Path:
        """Parquet ``matches`` table as matched (all ``inlier`` True), written by ``match``."""
        return self._in(scene, "match", within) / "matches.parquet"

    def filtered_matches(self, scene: str, *, within: Path | None = None) -> Path:
        """Parquet ``filtered_matches`` table (keep flags, baseline residuals), written by ``filter``."""
        return self._in(scene, "filter", within) / "matches.parquet"

    def pair_summary(self, scene: str, *, within: Path | None = None) -> Path:
        """Parquet ``filter_pairs`` table (per-pair counts, thresholds, usability), written by ``filter``."""
        return self._in(scene, "filter", within) / "pairs.parquet"

    def filter_info(self, scene: str, *, within: Path | None = None) -> Path:
        """JSON with the filter's views, original and model sizes, config and summary, written by ``filter``."""
        return self._in(scene, "filter", within) / "filter.json"

    def selected_views(self, scene: str, *, within: Path | None = None) -> Path:
        """JSON with the chosen view subset and its scores, written by ``select_views``."""
        return self._in(scene, "select_views", within) / "selection.json"

    def predictions(self, scene: str, stage: PredictionStage = "predict", *, within: Path | None = None) -> Path:
        """Zarr ``view_predictions`` group of the frozen (``baseline``) or adapted (``predict``) model."""
        if stage not in get_args(PredictionStage):
            raise ConfigError(f"predictions are written by {list(get_args(PredictionStage))}, not {stage!r}")
        return self._in(scene, stage, within) / "predictions.zarr"

    def lora_dir(self, scene: str, *, within: Path | None = None) -> Path:
        """LoRA adapter weights (safetensors) and their config, written by ``adapt``."""
        return self._in(scene, "adapt", within) / "lora"

    def adapt_history(self, scene: str, *, within: Path | None = None) -> Path:
        """Per-step loss terms of test-time adaptation, written by ``adapt``."""
        return self._in(scene, "adapt", within) / "history.parquet"

    def adapt_result(self, scene: str, *, within: Path | None = None) -> Path:
        """JSON record of test-time adaptation (best iteration, guard split, timings), written by ``adapt``."""
        return self._in(scene, "adapt", within) / "result.json"

    def guard(self, scene: str, *, within: Path | None = None) -> Path:
        """JSON with the no-regression guard's decision, written by ``predict``."""
        return self._in(scene, "predict", within) / "guard.json"

    def export_dir(self, scene: str, *, within: Path | None = None) -> Path:
        """COLMAP model and point clouds, written by ``export``."""
        return self._in(scene, "export", within) / "colmap"

    def colmap_reference_dir(self, scene: str, *, within: Path | None = None) -> Path:
        """SIFT SfM reference reconstruction, written by ``colmap_reference``."""
        return self._in(scene, "colmap_reference", within) / "sparse"

    def colmap_reference_info(self, scene: str, *, within: Path | None = None) -> Path:
        """JSON summary of the SfM reference (registered views, cameras), written by ``colmap_reference``."""
        return self._in(scene, "colmap_reference", within) / "reference.json"

    def metrics(self, scene: str, *, within: Path | None = None) -> Path:
        """Parquet ``metrics`` table, written by ``evaluate``."""
        return self._in(scene, "evaluate", within) / "metrics.parquet"

    def metric_notes(self, scene: str, *, within: Path | None = None) -> Path:
        """JSON list of notes on how the metrics were made, written by ``evaluate``."""
        return self._in(scene, "evaluate", within) / "notes.json"
