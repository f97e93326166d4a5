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
``scene_slots`` at a time, and each scene task runs ``scene_flow``'s body (its stage tasks nest
under the scene task). A scene that fails is recorded (its stage and error) and never stops the
others.

Flow parameters are JSON (``RunConfig.to_dict()``), so a deployment can carry them.

:func:`run_prefect_batch` (the CLI's ``--engine prefect``) runs the batch against the server that
``PREFECT_API_URL`` names, after checking that it answers, or else against a temporary local
server it starts itself (:func:`prefect_api`; one this process already runs is reused):
start-up is retried with longer waits within a bounded budget (a server still starting is
waited on, not restarted), the server's own output goes to ``<work_dir>/_logs/prefect-server.log``,
and client events are flushed before it is stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture, as_completed

from selfgeom.errors import PrefectStartupError, SelfGeomError
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.dask import gpu_annotation, make_task_runner, scene_slots
from selfgeom.pipeline.faults import typed_storage_error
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
)
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.stages import call_stage, get_spec
from selfgeom.pipeline.store import StageResult
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest

__all__ = ["PrefectAPI", "batch_flow", "prefect_api", "run_prefect_batch", "scene_flow", "scene_task", "stage_task"]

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
    layout = RunLayout(root)
    try:
        return call_stage(get_spec(stage), config, layout, scene, manifest), attempt
    except Exception as raw:
        exc = typed_storage_error(raw, layout, scene=scene, where=layout.stage_dir(scene, stage)) or raw  # type: ignore[arg-type]
        exc.attempts = attempt  # type: ignore[attr-defined]
        if exc is raw:
            raise
        raise exc from raw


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
    delays = retry_delays(cfg)
    stage = stage_task.with_options(retries=len(delays), retry_delay_seconds=delays or 0)

    def call(spec: StageSpec, stage_config: StageConfig) -> tuple[StageResult, int]:
        state = stage(
            spec.name, stage_config, str(layout.root), sid, manifest if spec.takes_manifest else None, return_state=True
        )
        if state.is_completed():
            return state.result()
        exc = state.result(raise_on_failure=False)
        if isinstance(exc, Exception):
            raise exc
        raise RuntimeError(f"stage task ended in state {state.type.value}: {state.message}")

    return SceneRun(cfg, layout, sid, skip=skip).execute(call).to_dict()


@task(name="scene", task_run_name="scene-{scene}", cache_policy=NO_CACHE)
def scene_task(config: dict[str, Any], scene: str) -> dict[str, Any]:
    """``scene_flow``'s body as a task, so a task runner (threads, Dask) can run scenes side by side.

    The stage tasks nest under this task; a sub-flow run per scene would cost one more round of
    API calls per scene (the server's flow-run creation dominated a cached batch).
    """
    return scene_flow.fn(config, scene)


@flow(name="selfgeom-scenes", validate_parameters=False)
def _scenes_flow(config: dict[str, Any], scenes: list[str]) -> dict[str, Any]:
    """Submit one scene task per scene, keeping at most ``scene_slots`` in flight.

    The flow holds the slots itself rather than through a Prefect tag concurrency limit: a scene
    task that dies holding a tag slot keeps it until the server reclaims its lease, and the batch
    after it waits on that slot; here a finished or crashed scene frees its slot at once, on every
    runner.
    """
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


@dataclasses.dataclass(frozen=True)
class PrefectAPI:
    """The Prefect API a batch reports to: ``started`` (a temporary server of this process) or not."""

    url: str
    started: bool
    seconds: float
    log: Path | None = None
    source: str = "PREFECT_API_URL"
    """Where a server not started here comes from."""

    def describe(self) -> str:
        if not self.started:
            return f"Prefect: using the running server at {self.url} ({self.source})"
        return (
            f"Prefect: started a temporary server at {self.url} in {self.seconds:.1f} s (its log: {self.log}); "
            "set PREFECT_API_URL to reuse a running server (docs/pipeline.md)"
        )


STARTUP_TIMEOUTS_S: tuple[float, ...] = (30.0, 60.0, 90.0)
"""Waits for a temporary server to answer, one per attempt (the retry budget)."""

RETRY_PAUSE_S = 2.0
"""Pause between two health checks of the server ``PREFECT_API_URL`` names."""

_FIX = (
    "start one server and reuse it: `prefect server start` in another shell, then "
    "`export PREFECT_API_URL=http://127.0.0.1:4200/api` (docs/pipeline.md); or run with --engine plain"
)


def _check_running(url: str, timeouts: Sequence[float]) -> float:
    import httpx

    t0 = time.monotonic()
    error: Exception | None = None
    for timeout in timeouts:
        try:
            response = httpx.get(url.rstrip("/") + "/health", timeout=timeout)
            if response.status_code == 200:
                return time.monotonic() - t0
            error = RuntimeError(f"HTTP {response.status_code}")
        except httpx.HTTPError as exc:
            error = exc
        time.sleep(RETRY_PAUSE_S)
    raise PrefectStartupError(
        f"the Prefect server at {url} (PREFECT_API_URL) does not answer ({error}) after "
        f"{len(timeouts)} tries in {time.monotonic() - t0:.0f} s.",
        fix="start it (`prefect server start`), correct PREFECT_API_URL, or unset it to use a temporary server",
    )


@contextlib.contextmanager
def _child_output_to(path: Path) -> Iterator[None]:
    """Processes started in the block write their stdout and stderr to ``path`` (fds 1 and 2 are redirected)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab") as log:
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def _flush_clients() -> None:
    """Send queued events and logs while the server still answers (else it logs errors as it stops)."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (EventsWorker, APILogWorker):
        try:
            worker.drain_all(timeout=10)
        except Exception as exc:  # noqa: BLE001 - shutting down; nothing to recover
            logger.debug("draining %s failed: %s", worker.__name__, exc)


def _healthy_within(url: str, seconds: float) -> bool:
    import httpx

    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/health", timeout=max(1.0, deadline - time.monotonic())).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    return False


def _start_server(log: Path, timeouts_s: Sequence[float]) -> Any:
    """A started temporary server (Prefect's ``SubprocessASGIServer``), or None after ``len(timeouts_s)`` tries.

    A server that is still starting when a wait ends is given the next wait (a loaded machine is slow,
    and a restart would begin again); one whose process died is started again.
    """
    from prefect.server.api.server import SubprocessASGIServer

    server = None
    for attempt, timeout in enumerate(timeouts_s, 1):
        process = None if server is None else server.server_process
        if process is not None and process.poll() is None:  # still starting: wait on it
            if _healthy_within(server.api_url, timeout):
                server.running = True
                return server
            error = f"no answer from {server.api_url} within {timeout:.0f} s more"
        else:
            if server is not None:
                server.stop()
            server = SubprocessASGIServer()
            try:
                with _child_output_to(log):
                    server.start(timeout=int(timeout))
                return server
            except RuntimeError as exc:
                error = str(exc).split(" stdout:")[0]
        logger.warning("Prefect server start-up: try %d of %d failed: %s", attempt, len(timeouts_s), error)
    if server is not None:
        server.stop()
    return None


@contextlib.contextmanager
def prefect_api(layout: RunLayout, *, timeouts_s: Sequence[float] | None = None) -> Iterator[PrefectAPI]:
    """The Prefect API for one batch: ``PREFECT_API_URL`` when set (checked), else a temporary local server.

    The temporary server is started with one wait per ``timeouts_s`` entry (default
    :data:`STARTUP_TIMEOUTS_S`) before giving up with :class:`~selfgeom.errors.PrefectStartupError`;
    it is stopped when the block ends.
    """
    from prefect.settings import PREFECT_API_URL, temporary_settings

    timeouts_s = STARTUP_TIMEOUTS_S if timeouts_s is None else timeouts_s
    url = PREFECT_API_URL.value()
    if url:
        yield PrefectAPI(str(url), started=False, seconds=_check_running(str(url), (10.0, 20.0, 30.0)))
        return

    from prefect.server.api.server import SubprocessASGIServer

    current = SubprocessASGIServer()  # Prefect keeps one temporary server per process
    if current.running:  # started before in this process: use it and leave it running
        yield PrefectAPI(current.api_url, started=False, seconds=0.0, source="this process's temporary server")
        return
    log = layout.run_logs() / "prefect-server.log"
    t0 = time.monotonic()
    server = _start_server(log, timeouts_s)
    if server is None:
        raise PrefectStartupError(
            f"a temporary Prefect server did not start in {len(timeouts_s)} tries "
            f"({time.monotonic() - t0:.0f} s; its log: {log}).",
            fix=_FIX,
        )
    info = PrefectAPI(server.api_url, started=True, seconds=time.monotonic() - t0, log=log)
    try:
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            yield info
            _flush_clients()
    finally:
        server.stop()


def run_prefect_batch(
    config: RunConfig, *, display: Callable[[PrefectAPI], contextlib.AbstractContextManager[Any]] | None = None
) -> BatchReport:
    """:func:`batch_flow` over ``config``'s scenes, as a :class:`~selfgeom.pipeline.scene.BatchReport`.

    ``display(api)`` (e.g. a progress display) is entered once the Prefect API is ready (a temporary
    server writes to the terminal's file descriptors while it starts) and left when the batch ends.
    """
    from selfgeom.pipeline.scene import check_work_dir_writable, folders_without_scene

    layout = config.layout()
    check_work_dir_writable(layout)
    skipped = folders_without_scene(config)
    with prefect_api(layout) as api:
        logger.info("%s", api.describe())
        with display(api) if display is not None else contextlib.nullcontext():
            report = BatchReport.from_dict(batch_flow(config.to_dict()))
    report.folders_without_scene = skipped
    return report
