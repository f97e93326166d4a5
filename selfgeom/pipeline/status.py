"""Where every scene of a work directory stands, per stage, derived from the stage keys.

Read from the stage markers (``_SUCCESS.json``: the truth about outputs and the key inputs they
were made from) and the scenes' ``_logs/run.json`` (what the last run did, and why a stage
failed). A stage is

- ``failed`` if the latest record says so (with the error type, message, fix and the file at fault);
- ``running`` if a live process on this host recorded that it started it;
- ``done`` if its output is published and its key is still what a run would compute from what is
  on disk now: the same code version, the same upstream outputs (recorded upstream keys equal
  the upstream markers' keys, and those are current) and the same raw input files (content
  digests, see :mod:`~selfgeom.pipeline.digests`), with the ``warnings`` its output recorded, if any;
- ``stale`` if its output is published but one of those changed (``reason`` says which); the
  next run recomputes it;
- ``interrupted`` if a process recorded that it started the stage and is gone (a killed run: the
  next run resumes there);
- ``blocked`` if the last run could not run it because an upstream failed or has no output
  (``blocked_by``; ``cause`` names the failed stage at the root);
- ``pending`` otherwise (never requested).

A changed *option* is not seen here: only the run that uses it computes the new key (the config
of a run is given on its command line).
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import socket
from typing import Any, Literal

from selfgeom.errors import ArtifactError, BadInputError
from selfgeom.pipeline.layout import RunLayout, StageName
from selfgeom.pipeline.scene import read_run_record
from selfgeom.pipeline.stages import STAGE_ORDER, get_spec
from selfgeom.pipeline.store import StageMarker, fingerprint_inputs, read_marker, read_stage_warnings

__all__ = ["BAD_STATES", "SceneStatus", "StageStatus", "StatusState", "scene_status", "work_dir_status"]

StatusState = Literal["done", "stale", "failed", "blocked", "running", "interrupted", "pending"]
BAD_STATES: frozenset[str] = frozenset({"stale", "failed", "blocked", "interrupted"})
"""States that make ``selfgeom status`` exit non-zero."""


@dataclasses.dataclass(frozen=True)
class StageStatus:
    stage: str
    state: StatusState
    error_type: str | None = None
    message: str | None = None
    fix: str | None = None
    path: str | None = None
    """The file that caused a failure (or, for ``stale``, the input file that changed)."""
    reason: str | None = None
    """Why a ``stale`` stage is stale."""
    blocked_by: tuple[str, ...] = ()
    cause: str | None = None
    """For ``blocked``: the root of the block, e.g. ``"ingest failed"`` or ``"match not run"``."""
    seconds: float | None = None
    warnings: tuple[str, ...] = ()
    """What a ``done`` output recorded as doubtful (e.g. an export whose bundle adjustment was rejected)."""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["blocked_by"] = list(self.blocked_by)
        d["warnings"] = list(self.warnings)
        return d


@dataclasses.dataclass(frozen=True)
class SceneStatus:
    scene: str
    stages: dict[str, StageStatus]
    last_run: dict[str, Any] | None

    @property
    def failed(self) -> list[StageStatus]:
        return [s for s in self.stages.values() if s.state == "failed"]

    @property
    def warned(self) -> list[StageStatus]:
        return [s for s in self.stages.values() if s.warnings]

    @property
    def stale(self) -> list[StageStatus]:
        return [s for s in self.stages.values() if s.state == "stale"]

    @property
    def complete(self) -> bool:
        return all(s.state == "done" for s in self.stages.values())

    @property
    def ok(self) -> bool:
        """No stage failed, blocked, stale or interrupted (stages never requested are fine)."""
        return not any(s.state in BAD_STATES for s in self.stages.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "scene": self.scene,
            "ok": self.ok,
            "last_run": self.last_run,
            "stages": {k: v.to_dict() for k, v in self.stages.items()},
        }


def _alive(pid: int | None, host: str | None) -> bool:
    """Whether the recorded process still runs (one on another host cannot be checked: assume so)."""
    if host is not None and host != socket.gethostname():
        return True
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _code_version(stage: StageName, marker: StageMarker) -> str | None:
    """The code version the stage would key on now (None: cannot tell, e.g. an unknown model)."""
    recorded = marker.code_version
    if recorded is None:
        return None
    module = importlib.import_module(get_spec(stage).module)
    version = str(module.CODE_VERSION)
    if "+" not in recorded:
        return version
    from selfgeom.models.registry import model_code_version

    try:
        model = marker.config["config"]["model"]
        return f"{version}+{model_code_version(model)}"
    except (KeyError, TypeError, ValueError, LookupError, BadInputError):
        return None


def _raw_inputs_changed(marker: StageMarker) -> tuple[str, str] | None:
    """``(reason, path)`` of the first raw input that is gone or has other content now."""
    for path, size, digest in marker.raw_inputs or ():
        try:
            ((_, now_size, now_digest),) = fingerprint_inputs([path])
        except (BadInputError, OSError, ValueError):
            return f"input file {path} is gone", path
        if (now_size, now_digest) != (size, digest):
            return f"input file {path} changed", path
    return None


def _staleness(
    stage: StageName, marker: StageMarker, keys: dict[str, str], stale: set[str]
) -> tuple[str, str | None] | None:
    """Why ``marker`` is not what a run would compute now (``(reason, path)``), or None if it is."""
    now = _code_version(stage, marker)
    if now is not None and now != marker.code_version:
        return f"code version {marker.code_version} -> {now}", None
    by_key = {k: s for s, k in keys.items()}
    for up in marker.upstream_keys or ():
        source = by_key.get(up)
        if source is None:
            return "an upstream output changed since (recomputed or removed)", None
        if source in stale:
            return f"upstream {source} is stale", None
    return _raw_inputs_changed(marker)


def _cause(
    stage: str, stages: dict[str, StageStatus], records: dict[str, Any], seen: frozenset[str] = frozenset()
) -> str:
    """The root of a block: the failed (or never run) stage the chain of ``blocked_by`` ends at."""
    causes = []
    for up in (records.get(stage) or {}).get("blocked_by", ()):
        st = stages.get(up)
        if up in seen or st is None:
            continue
        if st.state == "blocked":
            causes.append(_cause(up, stages, records, seen | {stage}))
        elif st.state in ("failed", "interrupted", "stale"):
            causes.append(f"{up} {st.state}")
        elif st.state == "pending":
            causes.append(f"{up} not run")
    return ", ".join(dict.fromkeys(c for c in causes if c)) or "upstream not done"


def scene_status(layout: RunLayout, scene: str) -> SceneStatus:
    """The status of every stage of ``scene`` (in :data:`STAGE_ORDER`, so upstreams come first)."""
    record = read_run_record(layout, scene) or {}
    records: dict[str, Any] = record.get("stages", {})
    markers: dict[str, StageMarker | None] = {}
    unreadable: dict[str, str] = {}
    for stage in STAGE_ORDER:
        try:
            markers[stage] = read_marker(layout, scene, stage)
        except ArtifactError as exc:
            markers[stage], unreadable[stage] = None, str(exc)
    keys = {s: m.key for s, m in markers.items() if m is not None}
    stale: set[str] = set()
    out: dict[str, StageStatus] = {}
    for stage in STAGE_ORDER:
        rec = records.get(stage) or {}
        state = rec.get("state")
        marker = markers[stage]
        kw: dict[str, Any] = {"seconds": rec.get("seconds")}
        running = state == "running" and _alive(rec.get("pid"), rec.get("host"))
        if state == "failed":
            st = StageStatus(
                stage, "failed", error_type=rec.get("error_type"), message=rec.get("message"), fix=rec.get("fix"),
                path=rec.get("path"), **kw,
            )  # fmt: skip
        elif running:
            st = StageStatus(stage, "running", **kw)
        elif stage in unreadable:
            st = StageStatus(stage, "stale", reason=unreadable[stage], **kw)
            stale.add(stage)
        elif marker is not None:
            why = _staleness(stage, marker, keys, stale)
            if why is None:
                st = StageStatus(stage, "done", warnings=read_stage_warnings(layout, scene, stage), **kw)
            else:
                st = StageStatus(stage, "stale", reason=why[0], path=why[1], **kw)
                stale.add(stage)
        elif state == "running":
            st = StageStatus(stage, "interrupted", **kw)
        elif state == "blocked":
            by = tuple(rec.get("blocked_by", ()))
            st = StageStatus(stage, "blocked", blocked_by=by, cause=_cause(stage, out, records), **kw)
        else:
            st = StageStatus(stage, "pending", **kw)
        out[stage] = st
    return SceneStatus(scene=scene, stages=out, last_run=record.get("last_run"))


def work_dir_status(layout: RunLayout) -> list[SceneStatus]:
    """:func:`scene_status` of every scene directory under the run root."""
    return [scene_status(layout, s) for s in layout.scene_ids()]
