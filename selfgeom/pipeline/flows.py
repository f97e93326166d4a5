"""Prefect 3 flows over the stages: ``scene_flow`` (one task per stage) and ``batch_flow`` (scenes fanned out).

The flows are a thin layer over :class:`selfgeom.pipeline.scene.SceneRun`: the same plan,
blocking, config narrowing and ``run.json`` as the plain runner; only the stage call becomes a
Prefect task, which retries transient errors (:func:`~selfgeom.pipeline.scene.is_transient`:
OSError, CUDA out-of-memory, a held scene lock) with the config's delays and never retries
bad input or config. The stage store is the cache (tasks use ``NO_CACHE``; a rerun skips
every stage whose key is current, so it resumes each scene at its first incomplete stage).
Tasks return small values only (keys, timings), never arrays.

``batch_flow(config, dataset)`` lists the dataset's scenes at each run, then runs a sub-flow
whose task runner comes from the config (threads, a local Dask cluster, or a Dask scheduler,
see :mod:`selfgeom.pipeline.dask`); it submits one ``scene`` task per scene, at most
``scene_slots`` at a time, and each scene task runs ``scene_flow``. A scene that fails is
recorded (its stage and error) and never stops the others.

Flow parameters are JSON (``RunConfig.to_dict()``), so a deployment can carry them.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture, as_completed

from selfgeom.errors import SelfGeomError
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.dask import gpu_annotation, make_task_runner, scene_slots
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import (
    BatchReport,
    SceneRun,
    batch_scene_names,
    is_transient,
    load_scene_manifest,
    record_load_failure,
    record_scene_crash,
    retry_delays,
    torch_threads,
)
from selfgeom.pipeline.stages import call_stage, get_spec
from selfgeom.pipeline.store import StageResult
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest

__all__ = ["batch_flow", "run_prefect_batch", "scene_flow", "scene_task", "stage_task"]

logger = logging.getLogger(__name__)


def _retry_transient(task: Any, task_run: Any, state: Any) -> bool:
    """Prefect retry condition: retry only transient errors."""
    exc = state.result(raise_on_failure=False)
    return isinstance(exc, BaseException) and is_transient(exc)


@task(name="stage", task_run_name="{scene}:{stage}", cache_policy=NO_CACHE, retry_condition_fn=_retry_transient)
def stage_task(
    stage: str, config: StageConfig, root: str, scene: str, manifest: SceneManifest | None
) -> tuple[StageResult, int]:
    """One stage of one scene; returns its result and the attempt number that produced it."""
    from prefect.runtime import task_run

    attempt = int(task_run.run_count or 1)
    try:
        return call_stage(get_spec(stage), config, RunLayout(root), scene, manifest), attempt
    except Exception as exc:
        exc.attempts = attempt  # type: ignore[attr-defined]
        raise


def _as_config(config: RunConfig | dict[str, Any]) -> RunConfig:
    return config if isinstance(config, RunConfig) else RunConfig.from_dict(config)


def _absolute_paths(config: RunConfig) -> RunConfig:
    """Work dir and dataset root as absolute paths, so workers with another cwd find the same files."""
    config = config.replace(work_dir=str(config.layout().root))
    if config.dataset is not None:
        config = config.replace(dataset={"root": str(Path(config.dataset.root).expanduser().absolute())})
    return config


@flow(name="selfgeom-scene", flow_run_name="scene-{scene}", validate_parameters=False)
def scene_flow(config: dict[str, Any], scene: str) -> dict[str, Any]:
    """Every planned stage of ``scene`` (a dataset scene name, or an ingested scene id without a dataset).

    Returns the scene's run report as a dict (:class:`~selfgeom.pipeline.scene.SceneRunReport`).
    """
    cfg = _as_config(config)
    layout = cfg.layout()
    try:
        manifest, skip = load_scene_manifest(cfg, layout, scene)
    except (SelfGeomError, OSError) as exc:
        return record_load_failure(cfg, layout, scene, exc).to_dict()
    sid = manifest.scene_id
    run = SceneRun(cfg, layout, sid, skip=skip)
    delays = retry_delays(cfg)
    stage = stage_task.with_options(retries=len(delays), retry_delay_seconds=delays or 0)
    with torch_threads(cfg.torch_threads):
        for spec in run.plan:
            by = run.blocked_by(spec)
            if by:
                run.block(spec, by)
                continue
            run.start(spec)
            t0 = time.monotonic()
            try:
                stage_config = run.config_for(spec)
            except SelfGeomError as exc:
                run.fail(spec, exc, 0.0)
                continue
            state = stage(
                spec.name,
                stage_config,
                str(layout.root),
                sid,
                manifest if spec.takes_manifest else None,
                return_state=True,
            )
            if state.is_completed():
                result, attempts = state.result()
                run.finish(spec, result, time.monotonic() - t0, attempts)
            else:
                exc = state.result(raise_on_failure=False)
                if not isinstance(exc, BaseException):
                    exc = RuntimeError(f"stage task ended in state {state.type.value}: {state.message}")
                run.fail(spec, exc, time.monotonic() - t0, getattr(exc, "attempts", 1))
    return run.close().to_dict()


@task(name="scene", task_run_name="scene-{scene}", cache_policy=NO_CACHE)
def scene_task(config: dict[str, Any], scene: str) -> dict[str, Any]:
    """``scene_flow`` as a task, so a task runner (threads, Dask) can run scenes side by side."""
    return scene_flow(config, scene)


@flow(name="selfgeom-scenes", validate_parameters=False)
def _scenes_flow(config: dict[str, Any], scenes: list[str]) -> dict[str, Any]:
    """Submit one scene task per scene, keeping at most ``scene_slots`` in flight."""
    cfg = _as_config(config)
    layout = cfg.layout()
    slots = scene_slots(cfg, len(scenes))
    todo = list(scenes)
    in_flight: list[tuple[PrefectFuture[Any], str]] = []
    reports: dict[str, dict[str, Any]] = {}
    while todo or in_flight:
        while todo and len(in_flight) < slots:
            name = todo.pop(0)
            with gpu_annotation(cfg):
                in_flight.append((scene_task.submit(cfg.to_dict(), name), name))
        finished = next(as_completed([f for f, _ in in_flight]))
        name = next(n for f, n in in_flight if f is finished)
        in_flight = [(f, n) for f, n in in_flight if f is not finished]
        result = finished.result(raise_on_failure=False)  # waits until the task's final state is known
        if isinstance(result, dict):
            reports[name] = result
        else:
            exc = result if isinstance(result, BaseException) else RuntimeError(f"scene task returned {result!r}")
            logger.warning("scene=%s crashed outside its stages: %s", name, exc)
            reports[name] = record_scene_crash(cfg, layout, name, exc).to_dict()
    return {"scenes": [reports[n] for n in scenes]}


@flow(name="selfgeom-batch", validate_parameters=False)
def batch_flow(config: dict[str, Any], dataset: dict[str, Any] | None = None) -> dict[str, Any]:
    """All scenes of ``dataset`` (default ``config["dataset"]``; a dict of ``DatasetConfig`` fields).

    The scenes are listed at each run, so a scheduled deployment picks up new scenes; finished
    ones skip every stage. Returns ``BatchReport.to_dict()``.
    """
    cfg = _as_config(config)
    if dataset is not None:
        cfg = cfg.replace(dataset=dataset)
    cfg = _absolute_paths(cfg)
    names = batch_scene_names(cfg, cfg.layout())
    if not names:
        logger.warning("no scenes to run (dataset %s, work dir %s)", cfg.dataset, cfg.work_dir)
        return {"scenes": []}
    runner = make_task_runner(cfg, len(names))
    return _scenes_flow.with_options(task_runner=runner)(cfg.to_dict(), names)


def run_prefect_batch(config: RunConfig) -> BatchReport:
    """:func:`batch_flow` over ``config``'s scenes, as a :class:`~selfgeom.pipeline.scene.BatchReport`."""
    return BatchReport.from_dict(batch_flow(config.to_dict()))
