"""Content-keyed, atomic, crash-safe stage outputs.

A stage's output directory ``layout.stage_dir(scene, stage)`` is complete iff it holds
``_SUCCESS.json`` with the expected key. :func:`run_stage` writes a new output into a temporary
sibling, fsyncs every file and directory, writes the marker last, and renames the directory into
place, so readers only ever see a complete output or none. Any leftover of a killed run (a
``.tmp-*`` or ``.old-*`` sibling, a directory without marker or with another key) is removed and
recomputed on the next run. :func:`open_resumable` is the variant for long stages: the stage
writes straight into ``.<stage>.partial`` (which survives crashes, together with its progress,
e.g. a Zarr ``done`` mask) and :meth:`ResumableStage.finalize` publishes it the same way.

Every entry point runs under the scene lock: pass the held :class:`~selfgeom.pipeline.lock.SceneLock`
(a flow that holds it for all stages of a scene), or :func:`run_stage` takes it for the call.

Key: sha256 over the stage name, the stage's code version, the canonical JSON of its config, the
sorted keys of its upstream stages and the (path, size, sha256) of raw input files (the content:
a file copied back unchanged keeps the key; :mod:`~selfgeom.pipeline.digests` caches digests by
stat so unchanged files are not reread). Downstream stages key on upstream keys, so a
recomputation cascades. The marker records all of it, so :mod:`~selfgeom.pipeline.status` can
tell whether a published output is still current.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import importlib.metadata
import json
import logging
import os
import platform
import re
import shutil
import socket
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

from selfgeom.errors import ArtifactError, BadInputError, ConfigError, MissingUpstreamError
from selfgeom.pipeline.digests import file_sha256
from selfgeom.pipeline.layout import MARKER_NAME, RunLayout, StageName, check_stage
from selfgeom.pipeline.lock import LockMode, SceneLock, scene_lock
from selfgeom.schemas.artifacts import atomic_write_bytes, fsync_dir, fsync_tree
from selfgeom.schemas.config import StageConfig, canonical_json

__all__ = [
    "MARKER_SCHEMA_VERSION",
    "MismatchPolicy",
    "ResumableStage",
    "StageKey",
    "StageMarker",
    "StageResult",
    "WARNINGS_NAME",
    "fingerprint_inputs",
    "is_complete",
    "make_stage_key",
    "open_resumable",
    "read_marker",
    "read_stage_warnings",
    "run_stage",
    "upstream_key",
    "write_stage_warnings",
]

logger = logging.getLogger(__name__)

MARKER_SCHEMA_VERSION = 1
WARNINGS_NAME = "_WARNINGS.json"
"""A stage output's warnings (a JSON list of strings): it is complete, but something in it is doubtful."""
_WORK_NAME = "_WORK.json"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
# Leftovers of writes killed inside a resumable directory: zarr's LocalStore temporary files
# (``<name>.<uuid4 hex>.partial``) and our own atomic-write siblings (``.<name>.tmp-<12 hex>``).
_STRAY_FILE = re.compile(r"(\.[0-9a-f]{32}\.partial|^\..+\.tmp-[0-9a-f]{12})$")

MismatchPolicy = Literal["recompute", "fail"]
WriteFn = Callable[[Path], "Mapping[str, float] | None"]


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------


def fingerprint_inputs(paths: Iterable[str | Path]) -> tuple[tuple[str, int, str], ...]:
    """``(absolute path, size, sha256)`` of each file; directories contribute all files below them."""
    out: list[tuple[str, int, str]] = []
    for raw in paths:
        p = Path(raw).expanduser().absolute()
        if p.is_dir():
            files = sorted(q for q in p.rglob("*") if q.is_file())
        elif p.is_file():
            files = [p]
        else:
            raise BadInputError("raw input does not exist", path=p, fix="check the dataset path")
        for f in files:
            size, digest = file_sha256(f)
            out.append((str(f), size, digest))
    return tuple(sorted(set(out)))


def _config_json(config: StageConfig | Mapping[str, Any] | None) -> str:
    if isinstance(config, StageConfig):
        return canonical_json({"type": type(config).__name__, "config": config.to_dict()})
    return canonical_json({} if config is None else dict(config))


@dataclasses.dataclass(frozen=True)
class StageKey:
    """Everything a stage's output depends on; :attr:`digest` is the key stored in its marker."""

    stage: StageName
    code_version: str
    config_json: str
    upstream_keys: tuple[str, ...]
    raw_inputs: tuple[tuple[str, int, str], ...]

    @property
    def digest(self) -> str:
        payload = {
            "stage": self.stage,
            "code_version": self.code_version,
            "config": self.config_json,
            "upstream": list(self.upstream_keys),
            "raw_inputs": [list(r) for r in self.raw_inputs],
        }
        return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()


def make_stage_key(
    stage: StageName,
    code_version: str,
    config: StageConfig | Mapping[str, Any] | None,
    upstream_keys: Iterable[str] = (),
    raw_inputs: Iterable[str | Path] = (),
) -> StageKey:
    """The key inputs of a stage run. ``upstream_keys`` are the digests of the stages it reads."""
    check_stage(stage)
    if not isinstance(code_version, str) or not code_version:
        raise ConfigError(f"stage {stage!r}: code_version must be a non-empty string")
    ups = tuple(sorted(set(upstream_keys)))
    bad = [u for u in ups if not isinstance(u, str) or not _HEX64.match(u)]
    if bad:
        raise ConfigError(f"stage {stage!r}: upstream keys must be sha256 hex digests, got {bad}")
    return StageKey(
        stage=stage,
        code_version=code_version,
        config_json=_config_json(config),
        upstream_keys=ups,
        raw_inputs=fingerprint_inputs(raw_inputs),
    )


# --------------------------------------------------------------------------------------------
# Markers
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StageMarker:
    """Contents of ``_SUCCESS.json``. ``code_version``/``config``/``upstream_keys`` are None when
    the stage was run with a bare key string."""

    key: str
    stage: str
    scene: str
    code_version: str | None
    config: Any
    upstream_keys: tuple[str, ...] | None
    started_at: str
    finished_at: str
    duration_s: float
    timings: dict[str, float]
    versions: dict[str, str | None]
    host: str
    pid: int
    schema_version: int = MARKER_SCHEMA_VERSION
    raw_inputs: tuple[tuple[str, int, str], ...] | None = None
    """``(path, size, sha256)`` of the raw input files in the key (None: markers written before)."""

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True, indent=1, ensure_ascii=False)

    @classmethod
    def from_json(cls, text: str, *, path: Path) -> StageMarker:
        try:
            data = json.loads(text)
            if data.get("schema_version") != MARKER_SCHEMA_VERSION:
                raise ArtifactError(f"{path}: marker schema_version {data.get('schema_version')!r}")
            ups, raw = data["upstream_keys"], data.get("raw_inputs")
            return cls(
                **{
                    **data,
                    "upstream_keys": None if ups is None else tuple(ups),
                    "raw_inputs": None if raw is None else tuple(tuple(r) for r in raw),
                }
            )
        except ArtifactError:
            raise
        except (json.JSONDecodeError, AttributeError, KeyError, TypeError) as exc:
            raise ArtifactError(f"{path}: unreadable stage marker ({exc!r})") from exc


@functools.cache
def _versions() -> dict[str, str | None]:
    from selfgeom import __version__

    out: dict[str, str | None] = {"python": platform.python_version(), "selfgeom": __version__}
    for dist in ("torch", "numpy", "pyarrow", "zarr"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat()


def _marker_at(path: Path) -> StageMarker | None:
    marker = path / MARKER_NAME
    try:
        text = marker.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ArtifactError(f"{marker}: cannot read stage marker ({exc})") from exc
    return StageMarker.from_json(text, path=marker)


def read_marker(layout: RunLayout, scene: str, stage: StageName) -> StageMarker | None:
    """The stage's marker, or None if the stage has no complete output. Corrupt: ArtifactError."""
    return _marker_at(layout.stage_dir(scene, stage))


def _digest(key: StageKey | str, stage: StageName) -> str:
    if isinstance(key, StageKey):
        if key.stage != stage:
            raise ConfigError(f"key was made for stage {key.stage!r}, used for {stage!r}")
        return key.digest
    if not isinstance(key, str) or not _HEX64.match(key):
        raise ConfigError(f"stage key must be a sha256 hex digest or a StageKey, got {key!r}")
    return key


_State = Literal["missing", "complete", "mismatch", "partial"]


def _state_of(path: Path, digest: str) -> tuple[_State, StageMarker | None]:
    if not path.exists():
        return "missing", None
    try:
        marker = _marker_at(path)
    except ArtifactError as exc:
        logger.warning("%s; treating the directory as partial", exc)
        return "partial", None
    if marker is None:
        return "partial", None
    return ("complete" if marker.key == digest else "mismatch"), marker


def is_complete(layout: RunLayout, scene: str, stage: StageName, key: StageKey | str) -> bool:
    """True iff the stage's output is published with exactly this key."""
    return _state_of(layout.stage_dir(scene, stage), _digest(key, stage))[0] == "complete"


def upstream_key(layout: RunLayout, scene: str, stage: StageName) -> str:
    """The key of a completed upstream stage (to pass in ``upstream_keys``); :class:`MissingUpstreamError` if absent.

    The runners record a stage that stops here as ``blocked`` by ``stage``, not as failed.
    """
    marker = read_marker(layout, scene, stage)
    if marker is None:
        raise MissingUpstreamError(scene, stage)
    return marker.key


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _config_diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in sorted(set(old) | set(new), key=str):
            out += _config_diff(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [f"{prefix.rstrip('.')}: {old!r} -> {new!r}"]


def _mismatch_reason(marker: StageMarker, key: StageKey | str) -> str:
    if not isinstance(key, StageKey) or marker.code_version is None:
        return "key differs"
    parts = []
    if marker.code_version != key.code_version:
        parts.append(f"code_version {marker.code_version!r} -> {key.code_version!r}")
    diff = _config_diff(marker.config, json.loads(key.config_json))
    if diff:
        parts.append("config " + "; ".join(diff[:10]))
    if marker.upstream_keys is not None and tuple(marker.upstream_keys) != key.upstream_keys:
        parts.append("upstream outputs changed")
    return ", ".join(parts) or "raw inputs changed"


def _discard(path: Path, layout: RunLayout, scene: str, stage: StageName) -> None:
    """Remove a directory by first moving it aside (a crash mid-delete leaves only an .old-*)."""
    if not path.exists():
        return
    trash = layout.stage_old(scene, stage, uuid.uuid4().hex[:12])
    os.rename(path, trash)
    shutil.rmtree(trash)


def _clean_stale(layout: RunLayout, scene: str, stage: StageName) -> None:
    for p in layout.stale_siblings(scene, stage):
        logger.info("removing leftover %s of an interrupted run", p)
        shutil.rmtree(p, ignore_errors=True)


def _marker_for(
    key: StageKey | str,
    digest: str,
    scene: str,
    stage: StageName,
    started_at: str,
    t0: float,
    timings: dict[str, float],
) -> StageMarker:
    info = key if isinstance(key, StageKey) else None
    return StageMarker(
        key=digest,
        stage=stage,
        scene=scene,
        code_version=None if info is None else info.code_version,
        config=None if info is None else json.loads(info.config_json),
        upstream_keys=None if info is None else info.upstream_keys,
        started_at=started_at,
        finished_at=_now(),
        duration_s=time.monotonic() - t0,
        timings=dict(timings),
        versions=dict(_versions()),
        host=socket.gethostname(),
        pid=os.getpid(),
        raw_inputs=None if info is None else info.raw_inputs,
    )


def _publish(src: Path, layout: RunLayout, scene: str, stage: StageName) -> Path:
    """Rename a finished ``src`` (with its marker) into the stage directory."""
    out = layout.stage_dir(scene, stage)
    trash = None
    if out.exists():
        trash = layout.stage_old(scene, stage, uuid.uuid4().hex[:12])
        os.rename(out, trash)
    os.rename(src, out)
    fsync_dir(out.parent)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
    partial = layout.stage_partial(scene, stage)
    if partial.exists():  # a resumable attempt superseded by this output
        shutil.rmtree(partial, ignore_errors=True)
    return out


def _seal(work: Path, marker: StageMarker) -> float:
    """fsync ``work``, then write the marker (last). Returns the fsync time."""
    t = time.monotonic()
    fsync_tree(work)
    fsync_s = time.monotonic() - t
    atomic_write_bytes(work / MARKER_NAME, marker.to_json().encode("utf-8"))
    return fsync_s


@contextmanager
def _holding(layout: RunLayout, scene: str, lock: SceneLock | None, mode: LockMode, timeout_s: float) -> Iterator[None]:
    if lock is not None:
        lock.check(layout, scene)
        yield
    else:
        with scene_lock(layout, scene, mode=mode, timeout_s=timeout_s):
            yield


@dataclasses.dataclass(frozen=True)
class StageResult:
    """Reference to a stage output; returned also when the stage was skipped."""

    key: str
    path: Path
    skipped: bool
    timings: dict[str, float]
    memory: dict[str, float | str] = dataclasses.field(default_factory=dict)
    """Peak memory of the call that returned it (:func:`selfgeom.pipeline.memory.peak_memory`)."""
    details: dict[str, Any] = dataclasses.field(default_factory=dict)
    """What a stage reports about its output for the run record (JSON values; the match stage: how its
    pairs and backend were chosen)."""


def _prepare(
    layout: RunLayout,
    scene: str,
    stage: StageName,
    key: StageKey | str,
    digest: str,
    overwrite: bool,
    on_mismatch: MismatchPolicy,
) -> StageResult | None:
    """Clean leftovers; return the skip result if the output is current, else clear the way."""
    t0 = time.monotonic()
    _clean_stale(layout, scene, stage)
    out = layout.stage_dir(scene, stage)
    state, marker = _state_of(out, digest)
    if state == "complete" and not overwrite:
        logger.debug("scene %r stage %r is up to date (key %s)", scene, stage, digest[:12])
        return StageResult(key=digest, path=out, skipped=True, timings={"check_s": time.monotonic() - t0})
    if state == "mismatch" and marker is not None:
        reason = _mismatch_reason(marker, key)
        if on_mismatch == "fail" and not overwrite:
            raise ArtifactError(
                f"scene {scene!r} stage {stage!r}: existing output has key {marker.key[:12]}, requested "
                f"{digest[:12]} ({reason}). Fix: run with overwrite, or on_mismatch='recompute'."
            )
        logger.info("scene %r stage %r: recomputing (%s)", scene, stage, reason)
        _discard(out, layout, scene, stage)
    elif state == "partial":
        logger.info("scene %r stage %r: removing incomplete output %s", scene, stage, out)
        _discard(out, layout, scene, stage)
    return None


def run_stage(
    layout: RunLayout,
    scene: str,
    stage: StageName,
    key: StageKey | str,
    write_fn: WriteFn,
    *,
    overwrite: bool = False,
    on_mismatch: MismatchPolicy = "recompute",
    lock: SceneLock | None = None,
    lock_mode: LockMode = "wait",
    lock_timeout_s: float = 3600.0,
) -> StageResult:
    """Produce ``stage`` of ``scene`` atomically, or skip it if its output has this key.

    ``write_fn(out_dir)`` writes the outputs into ``out_dir`` (a temporary directory: derive file
    names with ``layout.<artifact>(scene, within=out_dir)``) and may return extra timings.
    ``overwrite`` recomputes even a current output (the old one stays until the new one is in
    place). An output with another key is recomputed, or refused with ``on_mismatch="fail"``.
    Without ``lock`` the scene lock is taken for the call (``lock_mode``, ``lock_timeout_s``).
    """
    check_stage(stage)
    digest = _digest(key, stage)
    with _holding(layout, scene, lock, lock_mode, lock_timeout_s):
        started_at, t0 = _now(), time.monotonic()
        skipped = _prepare(layout, scene, stage, key, digest, overwrite, on_mismatch)
        if skipped is not None:
            return skipped
        tmp = layout.stage_tmp(scene, stage, uuid.uuid4().hex[:12])
        tmp.mkdir(parents=True)
        try:
            t = time.monotonic()
            user = dict(write_fn(tmp) or {})
            timings = {**{k: float(v) for k, v in user.items()}, "write_s": time.monotonic() - t}
            marker = _marker_for(key, digest, scene, stage, started_at, t0, timings)
            timings["fsync_s"] = _seal(tmp, marker)
            t = time.monotonic()
            out = _publish(tmp, layout, scene, stage)
            timings["publish_s"] = time.monotonic() - t
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        timings["total_s"] = time.monotonic() - t0
        logger.info("scene %r stage %r written in %.2f s (key %s)", scene, stage, timings["total_s"], digest[:12])
        return StageResult(key=digest, path=out, skipped=False, timings=timings)


def write_stage_warnings(out_dir: Path, warnings: Iterable[str]) -> None:
    """Record the ``warnings`` of the output written in ``out_dir`` (none: no file); ``selfgeom status`` lists them."""
    warnings = [str(w) for w in warnings]
    if warnings:
        atomic_write_bytes(Path(out_dir) / WARNINGS_NAME, json.dumps(warnings, indent=1).encode("utf-8"))


def read_stage_warnings(layout: RunLayout, scene: str, stage: StageName) -> tuple[str, ...]:
    """The warnings a complete output of ``stage`` recorded (empty when none or when it is not complete)."""
    out = layout.stage_dir(scene, stage)
    path = out / WARNINGS_NAME
    if not path.is_file() or not (out / MARKER_NAME).is_file():
        return ()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return ("the stage's warnings file is unreadable",)
    return tuple(str(w) for w in data) if isinstance(data, list) else ()


def _remove_stray_files(root: Path) -> int:
    n = 0
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            if _STRAY_FILE.search(name):
                (Path(dirpath) / name).unlink()
                n += 1
    return n


@dataclasses.dataclass
class ResumableStage:
    """A long stage in progress in ``dir`` (``.<stage>.partial``); see :func:`open_resumable`.

    ``skipped``: the output is already current, ``result`` is set and nothing is to be written.
    ``resumed``: ``dir`` holds the progress of an interrupted attempt with the same key.
    """

    layout: RunLayout
    scene: str
    stage: StageName
    key: StageKey | str
    digest: str
    lock: SceneLock
    dir: Path
    resumed: bool
    skipped: bool
    result: StageResult | None
    started_at: str
    t0: float

    def finalize(self, timings: Mapping[str, float] | None = None) -> StageResult:
        """Seal ``dir`` (fsync, marker last) and rename it into place."""
        if self.result is not None:
            return self.result
        self.lock.check(self.layout, self.scene)
        t = {k: float(v) for k, v in (timings or {}).items()}
        marker = _marker_for(self.key, self.digest, self.scene, self.stage, self.started_at, self.t0, t)
        t["fsync_s"] = _seal(self.dir, marker)
        (self.dir / _WORK_NAME).unlink(missing_ok=True)
        fsync_dir(self.dir)
        s = time.monotonic()
        out = _publish(self.dir, self.layout, self.scene, self.stage)
        t["publish_s"] = time.monotonic() - s
        t["total_s"] = time.monotonic() - self.t0
        self.result = StageResult(key=self.digest, path=out, skipped=False, timings=t)
        return self.result


def open_resumable(
    layout: RunLayout,
    scene: str,
    stage: StageName,
    key: StageKey | str,
    *,
    lock: SceneLock,
    overwrite: bool = False,
    on_mismatch: MismatchPolicy = "recompute",
) -> ResumableStage:
    """Start or resume a long stage that writes straight into ``layout.stage_partial(scene, stage)``.

    The caller holds ``lock`` until :meth:`ResumableStage.finalize`. An exception leaves the
    working directory in place; the next call with the same key resumes it (``resumed=True``),
    a call with another key starts afresh. Temporary files of writes killed mid-way are removed.
    """
    check_stage(stage)
    digest = _digest(key, stage)
    lock.check(layout, scene)
    started_at, t0 = _now(), time.monotonic()
    work = layout.stage_partial(scene, stage)

    def made(resumed: bool, result: StageResult | None) -> ResumableStage:
        return ResumableStage(
            layout,
            scene,
            stage,
            key,
            digest,
            lock,
            work if result is None else result.path,
            resumed,
            result is not None,
            result,
            started_at,
            t0,
        )

    # A previous finalize that was killed after sealing but before the rename: just publish.
    if work.is_dir() and not overwrite and _state_of(work, digest)[0] == "complete":
        _clean_stale(layout, scene, stage)
        (work / _WORK_NAME).unlink(missing_ok=True)
        out = _publish(work, layout, scene, stage)
        return made(False, StageResult(key=digest, path=out, skipped=True, timings={}))
    skipped = _prepare(layout, scene, stage, key, digest, overwrite, on_mismatch)
    if skipped is not None:
        return made(False, skipped)
    if work.is_dir():
        try:
            prior = json.loads((work / _WORK_NAME).read_text(encoding="utf-8")).get("key")
        except (OSError, json.JSONDecodeError, AttributeError):
            prior = None
        if prior == digest and not overwrite:
            n = _remove_stray_files(work)
            logger.info("scene %r stage %r: resuming %s (%d stray temporary files removed)", scene, stage, work, n)
            return made(True, None)
        logger.info("scene %r stage %r: discarding working directory of another key", scene, stage)
        shutil.rmtree(work)
    work.mkdir(parents=True)
    atomic_write_bytes(work / _WORK_NAME, json.dumps({"key": digest, "started_at": started_at}).encode("utf-8"))
    return made(False, None)
