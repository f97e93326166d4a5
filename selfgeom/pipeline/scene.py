"""The plain scene runner: a scene's stages in dependency order, with a per-scene run record.

:func:`run_scene` calls each planned stage (the store skips it when its key is current) and
records what happened in ``<root>/<scene>/_logs/run.json``: per stage its seconds, peak memory
(``memory``: RSS and, with CUDA, the allocator's peak) and ``done`` (computed), ``skipped``
(current), ``failed`` (error type, message, fix, the file at fault), ``blocked`` (an upstream
failed, or has no output: a stage that stops with :class:`~selfgeom.errors.MissingUpstreamError`
is blocked, not failed) or ``running`` (written before the call, so a killed run shows where it
stopped); ``last_run`` holds the process's CPU allocator settings (:mod:`selfgeom.pipeline.allocator`).
A failed stage blocks only the stages that read it; published outputs of earlier stages are never
touched. Transient errors (:func:`is_transient`) are retried with the config's delays; a
full disk or a read-only work directory becomes a typed error (:mod:`selfgeom.pipeline.faults`)
and is not retried.

:class:`SceneRun` is that bookkeeping and the stage loop (:meth:`SceneRun.execute`), shared with
the Prefect flows (:mod:`selfgeom.pipeline.flows`), which only replace the stage call by a Prefect task.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

from selfgeom.errors import ConfigError, LockedError, MissingUpstreamError, SelfGeomError
from selfgeom.models.registry import DEFAULT_MODEL
from selfgeom.models.runtime import ModelRunConfig, resolve_device
from selfgeom.pipeline.allocator import apply_cpu_allocator
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.faults import check_work_dir_writable, typed_storage_error
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.stages import STAGE_ORDER, call_stage, narrow_config, plan_stages
from selfgeom.pipeline.store import StageResult
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest, sanitize_scene_id

__all__ = [
    "RUN_RECORD_NAME",
    "BatchReport",
    "SceneRun",
    "SceneRunReport",
    "StageCall",
    "StageEvent",
    "StageRecord",
    "StageState",
    "batch_scene_names",
    "check_work_dir_writable",
    "folders_without_scene",
    "is_transient",
    "load_scene_manifest",
    "read_run_record",
    "record_load_failure",
    "record_scene_crash",
    "retry_delays",
    "run_batch",
    "run_scene",
    "torch_threads",
]

logger = logging.getLogger(__name__)

RUN_RECORD_NAME = "run.json"
RUN_RECORD_VERSION = 1
StageState = Literal["done", "skipped", "failed", "blocked", "running"]


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def is_transient(exc: BaseException) -> bool:
    """Worth retrying: a held scene lock, an OS error (I/O, a lost file system), CUDA running out of memory.

    Other selfgeom errors (bad input, bad config, a schema or geometry problem) are not: the
    same inputs fail the same way.
    """
    if isinstance(exc, LockedError):
        return True
    if isinstance(exc, SelfGeomError):
        return False
    if isinstance(exc, OSError):
        return True
    return isinstance(exc, RuntimeError) and "out of memory" in str(exc).lower()


def retry_delays(config: RunConfig) -> list[float]:
    """One delay per retry: ``retry_delay_s`` with its last value repeated."""
    d = list(config.retry_delay_s)
    return [d[min(i, len(d) - 1)] for i in range(config.retries)]


@dataclasses.dataclass
class StageRecord:
    """What one run did with one stage."""

    stage: str
    state: StageState
    started_at: str | None = None
    seconds: float | None = None
    key: str | None = None
    attempts: int = 0
    error_type: str | None = None
    message: str | None = None
    fix: str | None = None
    path: str | None = None
    """The file (or directory) that caused a failure, when known."""
    blocked_by: tuple[str, ...] = ()
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    memory: dict[str, float | str] = dataclasses.field(default_factory=dict)
    """Peak RSS (and CUDA allocation) of the stage call (:func:`selfgeom.pipeline.memory.peak_memory`)."""
    details: dict[str, Any] = dataclasses.field(default_factory=dict)
    pid: int = dataclasses.field(default_factory=os.getpid)
    host: str = dataclasses.field(default_factory=socket.gethostname)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["blocked_by"] = list(self.blocked_by)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StageRecord:
        names = {f.name for f in dataclasses.fields(cls)}
        data = {k: v for k, v in d.items() if k in names}
        data["blocked_by"] = tuple(data.get("blocked_by", ()))
        return cls(**data)


@dataclasses.dataclass
class SceneRunReport:
    """One run of one scene: a record per planned stage, in plan order."""

    scene: str
    stages: dict[str, StageRecord]
    started_at: str
    finished_at: str | None = None
    pid: int = dataclasses.field(default_factory=os.getpid)
    host: str = dataclasses.field(default_factory=socket.gethostname)
    cuda_visible_devices: str | None = dataclasses.field(default_factory=lambda: os.environ.get("CUDA_VISIBLE_DEVICES"))
    """The GPUs the process that ran the scene could see (a Dask worker's pinned device)."""
    allocator: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The process's malloc settings while the scene ran (:func:`selfgeom.pipeline.allocator.apply_cpu_allocator`)."""

    @property
    def ok(self) -> bool:
        return all(r.state in ("done", "skipped") for r in self.stages.values())

    def failed(self) -> list[StageRecord]:
        return [r for r in self.stages.values() if r.state == "failed"]

    def states(self) -> dict[str, str]:
        return {name: r.state for name, r in self.stages.items()}

    def to_dict(self) -> dict[str, Any]:
        return {
            "scene": self.scene,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "pid": self.pid,
            "host": self.host,
            "cuda_visible_devices": self.cuda_visible_devices,
            "allocator": dict(self.allocator),
            "stages": {k: r.to_dict() for k, r in self.stages.items()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneRunReport:
        return cls(
            scene=d["scene"],
            started_at=d["started_at"],
            finished_at=d.get("finished_at"),
            pid=d.get("pid", 0),
            host=d.get("host", ""),
            cuda_visible_devices=d.get("cuda_visible_devices"),
            allocator=dict(d.get("allocator") or {}),
            stages={k: StageRecord.from_dict(v) for k, v in d["stages"].items()},
        )


@dataclasses.dataclass(frozen=True)
class StageEvent:
    """Passed to a runner's observer when a stage starts (``record.state == "running"``) and ends."""

    scene: str
    index: int
    total: int
    spec: StageSpec
    record: StageRecord


Observer = Callable[[StageEvent], None]
StageCall = Callable[[StageSpec, StageConfig], tuple[StageResult, int]]
"""Runs one stage under its config: the result and the attempt that gave it, or raises (with ``attempts``)."""


def read_run_record(layout: RunLayout, scene: str) -> dict[str, Any] | None:
    """The scene's ``run.json`` (``{"version", "scene", "last_run", "stages": {stage: record}}``), or None."""
    path = layout.logs(scene) / RUN_RECORD_NAME
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("stages"), dict) else None


class SceneRun:
    """The bookkeeping of one scene run: plan, blocking, config narrowing, and ``run.json``.

    ``run.json`` keeps, per stage, the latest record of any run; stages this run does not plan
    keep their previous record.
    """

    def __init__(
        self,
        config: RunConfig,
        layout: RunLayout,
        scene: str,
        *,
        stages: Sequence[str] | None = None,
        with_upstream: bool = True,
        skip: Sequence[str] = (),
        observer: Observer | None = None,
    ) -> None:
        self.config = config
        self.layout = layout
        self.scene = scene
        configs = {name: config.stage_config(name) for name in STAGE_ORDER}
        self._configs = configs
        planned = plan_stages(config.stages if stages is None else stages, configs, with_upstream=with_upstream)
        self.plan = [s for s in planned if s.name not in skip]
        self.observer = observer
        self.report = SceneRunReport(scene=scene, stages={}, started_at=_now())
        prior = read_run_record(layout, scene) or {}
        self._prior: dict[str, Any] = dict(prior.get("stages", {}))
        self._record_failed = False

    # ---- decisions --------------------------------------------------------------------------

    def blocked_by(self, spec: StageSpec) -> tuple[str, ...]:
        """Upstream stages of ``spec`` that failed or were blocked in this run."""
        return tuple(
            u
            for u in spec.upstream_for(self._configs[spec.name])
            if u in self.report.stages and self.report.stages[u].state in ("failed", "blocked")
        )

    def usable(self) -> set[str]:
        """Stages whose outputs a downstream stage may read now."""
        out = {n for n, r in self.report.stages.items() if r.state in ("done", "skipped")}
        planned = {s.name for s in self.plan}
        for spec in self.plan:
            for up in spec.optional_upstream:
                if up not in planned and self.layout.marker(self.scene, up).is_file():  # type: ignore[arg-type]
                    out.add(up)
        return out

    def config_for(self, spec: StageSpec) -> StageConfig:
        return narrow_config(spec, self.config.stage_config(spec.name), self.usable())

    # ---- records ----------------------------------------------------------------------------

    def _emit(self, spec: StageSpec, record: StageRecord) -> None:
        self.report.stages[spec.name] = record
        self._write()
        if self.observer is not None:
            self.observer(StageEvent(self.scene, self.plan.index(spec), len(self.plan), spec, record))

    def start(self, spec: StageSpec) -> None:
        self._emit(spec, StageRecord(spec.name, "running", started_at=_now()))

    def finish(self, spec: StageSpec, result: StageResult, seconds: float, attempts: int = 1) -> None:
        state: StageState = "skipped" if result.skipped else "done"
        started = self.report.stages[spec.name].started_at if spec.name in self.report.stages else None
        rec = StageRecord(
            spec.name,
            state,
            started_at=started,
            seconds=seconds,
            key=result.key,
            attempts=attempts,
            timings={k: float(v) for k, v in result.timings.items()},
            memory=dict(result.memory),
            details=dict(result.details),
        )
        logger.info(
            "scene=%s stage=%s state=%s seconds=%.2f peak_rss_mb=%s", self.scene, spec.name, state, seconds,
            result.memory.get("peak_rss_mb"),
        )  # fmt: skip
        self._emit(spec, rec)

    def fail(self, spec: StageSpec, exc: BaseException, seconds: float, attempts: int = 1) -> None:
        """Record ``exc``; a missing upstream output blocks the stage instead (it did not fail itself)."""
        if isinstance(exc, MissingUpstreamError):
            self.block(spec, (exc.stage,))
            return
        exc = (
            typed_storage_error(exc, self.layout, scene=self.scene, where=self.layout.stage_dir(self.scene, spec.name))
            or exc
        )
        started = self.report.stages[spec.name].started_at if spec.name in self.report.stages else _now()
        rec = StageRecord(
            spec.name,
            "failed",
            started_at=started,
            seconds=seconds,
            attempts=attempts,
            error_type=type(exc).__name__,
            message=str(exc),
            fix=getattr(exc, "fix", None),
            path=_fault_path(exc),
        )
        logger.warning(
            "scene=%s stage=%s state=failed error=%s: %s",
            self.scene,
            spec.name,
            type(exc).__name__,
            exc,
            exc_info=not isinstance(exc, SelfGeomError),
        )
        self._emit(spec, rec)

    def block(self, spec: StageSpec, by: Sequence[str]) -> None:
        logger.info("scene=%s stage=%s state=blocked by=%s", self.scene, spec.name, ",".join(by))
        self._emit(spec, StageRecord(spec.name, "blocked", blocked_by=tuple(by)))

    def close(self) -> SceneRunReport:
        self.report.finished_at = _now()
        self._write()
        return self.report

    def allocator_mode(self) -> Literal["compact", "default"]:
        """``config.cpu_allocator`` resolved: ``auto`` is compact when a planned baseline or adapt stage
        runs a model other than sg-tiny on the CPU."""
        if self.config.cpu_allocator != "auto":
            return self.config.cpu_allocator
        for spec in self.plan:
            cfg = self._configs[spec.name]
            if spec.name in ("baseline", "adapt") and isinstance(cfg, ModelRunConfig) and cfg.model != DEFAULT_MODEL:
                try:
                    on_cpu = resolve_device(cfg.device).type == "cpu"
                except ConfigError:
                    continue  # the stage itself reports the bad device
                if on_cpu:
                    return "compact"
        return "default"

    def execute(self, call: StageCall) -> SceneRunReport:
        """Run the plan with ``call`` (under ``config.torch_threads`` and the resolved CPU allocator
        mode) and close the run.

        A stage with a failed or blocked upstream is blocked; any error of a stage (its config
        included) is recorded and the scene goes on. Both engines run scenes through this loop.
        """
        self.report.allocator = apply_cpu_allocator(self.allocator_mode())
        with torch_threads(self.config.torch_threads):
            for spec in self.plan:
                by = self.blocked_by(spec)
                if by:
                    self.block(spec, by)
                    continue
                self.start(spec)
                t0 = time.monotonic()
                try:
                    result, attempts = call(spec, self.config_for(spec))
                except Exception as exc:  # noqa: BLE001 - any stage error is recorded; the scene goes on
                    self.fail(spec, exc, time.monotonic() - t0, getattr(exc, "attempts", 1))
                    continue
                self.finish(spec, result, time.monotonic() - t0, attempts)
        return self.close()

    def _write(self) -> None:
        """Write ``run.json``; a full disk or read-only directory is logged once (the report keeps the records)."""
        stages = {**self._prior, **{k: r.to_dict() for k, r in self.report.stages.items()}}
        data = {
            "version": RUN_RECORD_VERSION,
            "scene": self.scene,
            "last_run": {k: v for k, v in self.report.to_dict().items() if k != "stages"},
            "stages": stages,
        }
        path = self.layout.logs(self.scene) / RUN_RECORD_NAME
        try:
            atomic_write_bytes(path, json.dumps(data, indent=1, ensure_ascii=False).encode())
        except OSError as exc:
            typed = typed_storage_error(exc, self.layout, scene=self.scene, where=path)
            if typed is None:
                raise
            if not self._record_failed:
                logger.error("scene=%s cannot record the run in %s: %s", self.scene, path, typed)
            self._record_failed = True


def _fault_path(exc: BaseException) -> str | None:
    """The file an error names: ``path`` of selfgeom's errors, ``filename`` of an OSError."""
    path = getattr(exc, "path", None)
    if path is None and isinstance(exc, OSError) and exc.filename:
        path = exc.filename
    return None if path is None else str(path)


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """``torch.set_num_threads(n)`` for the block (nothing when ``n`` is None)."""
    if n is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _call_with_retries(
    spec: StageSpec,
    config: StageConfig,
    layout: RunLayout,
    scene: str,
    manifest: SceneManifest | None,
    delays: Sequence[float],
) -> tuple[StageResult, int]:
    attempt = 0
    while True:
        attempt += 1
        try:
            return call_stage(spec, config, layout, scene, manifest), attempt
        except Exception as raw:
            exc = typed_storage_error(raw, layout, scene=scene, where=layout.stage_dir(scene, spec.name)) or raw
            if attempt > len(delays) or not is_transient(exc):
                exc.attempts = attempt  # type: ignore[attr-defined]
                if exc is raw:
                    raise
                raise exc from raw
            logger.warning(
                "scene=%s stage=%s transient error (%s: %s); retry %d in %.1f s",
                scene,
                spec.name,
                type(exc).__name__,
                exc,
                attempt,
                delays[attempt - 1],
            )
            time.sleep(delays[attempt - 1])


def run_scene(
    config: RunConfig,
    layout: RunLayout,
    manifest: SceneManifest,
    *,
    stages: Sequence[str] | None = None,
    with_upstream: bool = True,
    skip: Sequence[str] = (),
    observer: Observer | None = None,
) -> SceneRunReport:
    """Run the planned stages of ``manifest``'s scene (``stages`` default ``config.stages``).

    ``skip``: stages left out of the plan even if upstream of a requested one (their outputs
    must exist). Never raises for a failing stage: the report (and ``run.json``) say why.
    """
    scene = manifest.scene_id
    run = SceneRun(config, layout, scene, stages=stages, with_upstream=with_upstream, skip=skip, observer=observer)
    delays = retry_delays(config)
    return run.execute(lambda spec, cfg: _call_with_retries(spec, cfg, layout, scene, manifest, delays))


def record_load_failure(config: RunConfig, layout: RunLayout, name: str, exc: BaseException) -> SceneRunReport:
    """A scene whose manifest could not be loaded: ``ingest`` failed, every other planned stage blocked."""
    run = SceneRun(config, layout, sanitize_scene_id(name))
    for spec in run.plan:
        if spec.name == "ingest":
            run.fail(spec, exc, 0.0)
        else:
            run.block(spec, run.blocked_by(spec))  # every other stage reads ingest, directly or not
    return run.close()


def record_scene_crash(config: RunConfig, layout: RunLayout, name: str, exc: BaseException) -> SceneRunReport:
    """A scene run that died outside any stage call's error handling (its worker was lost, say).

    The stage its ``run.json`` shows as running (else the first planned stage) is recorded as
    failed with ``exc``; the other records stay as they were.
    """
    scene = sanitize_scene_id(name)
    prior = (read_run_record(layout, scene) or {}).get("stages", {})
    run = SceneRun(config, layout, scene)
    running = [s for s in run.plan if prior.get(s.name, {}).get("state") == "running"]
    run.fail(running[0] if running else run.plan[0], exc, 0.0)
    return run.close()


@dataclasses.dataclass
class BatchReport:
    """Every scene's run report, and the dataset folders that held no scene (see :func:`folders_without_scene`)."""

    scenes: list[SceneRunReport]
    folders_without_scene: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.scenes)

    def failed_scenes(self) -> list[str]:
        return [s.scene for s in self.scenes if not s.ok]

    def to_dict(self) -> dict[str, Any]:
        return {"scenes": [s.to_dict() for s in self.scenes], "folders_without_scene": self.folders_without_scene}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BatchReport:
        return cls([SceneRunReport.from_dict(s) for s in d["scenes"]], list(d.get("folders_without_scene", ())))


def load_scene_manifest(config: RunConfig, layout: RunLayout, name: str) -> tuple[SceneManifest, tuple[str, ...]]:
    """The manifest of scene ``name`` and the stages to leave out of its plan.

    With a dataset: loaded from it (nothing left out). Without: the manifest stored by an
    earlier ingest under ``work_dir`` (``ingest`` left out: it is done and must stay as it is).
    """
    from selfgeom.artifacts.ingest import read_manifest
    from selfgeom.datasets.registry import load_from_config

    if config.dataset is not None:
        return load_from_config(config.dataset, name), ()
    return read_manifest(layout, name), ("ingest",)


def batch_scene_names(config: RunConfig, layout: RunLayout) -> list[str]:
    """The scenes of the run: every scene the dataset lists now (so new ones are picked up), or,
    without a dataset, the scenes already ingested under ``work_dir``."""
    from selfgeom.datasets.registry import scene_names

    if config.dataset is not None:
        return scene_names(config.dataset)
    return [s for s in layout.scene_ids() if layout.marker(s, "ingest").is_file()]


def folders_without_scene(config: RunConfig) -> list[str]:
    """Sub-folders of a dataset directory of scenes that the loader found no scene in (empty ones, say).

    Empty when the dataset root is itself one scene, or lists its scenes (``dataset.scenes``, DA3 kinds).
    """
    from selfgeom.datasets.registry import DA3_KINDS, scene_names

    ds = config.dataset
    if ds is None or ds.scenes or ds.kind in DA3_KINDS:
        return []
    root = Path(ds.root)
    names = scene_names(ds)
    if names and not all((root / n).is_dir() for n in names):
        return []  # the root is one scene; its sub-folders are its images, GT ...
    found = set(names)
    return sorted(
        d.name for d in root.iterdir() if d.is_dir() and not d.name.startswith((".", "_")) and d.name not in found
    )


def run_batch(config: RunConfig, *, observer: Observer | None = None) -> BatchReport:
    """Every scene of the run, one after another, with :func:`run_scene` (a bad scene never stops the rest).

    A work directory that cannot be written raises :class:`~selfgeom.errors.WorkDirNotWritableError` first.
    """
    layout = config.layout()
    check_work_dir_writable(layout)
    skipped = folders_without_scene(config)
    for name in skipped:
        logger.warning("dataset folder %s holds no %s scene; skipped", name, config.dataset.kind)  # type: ignore[union-attr]
    reports = []
    for name in batch_scene_names(config, layout):
        try:
            manifest, skip = load_scene_manifest(config, layout, name)
        except (SelfGeomError, OSError) as exc:
            reports.append(record_load_failure(config, layout, name, exc))
            continue
        reports.append(run_scene(config, layout, manifest, skip=skip, observer=observer))
    return BatchReport(reports, skipped)
