"""Where every scene of a work directory stands: per stage done / failed (why) / blocked / running / pending.

Read from the stage markers (``_SUCCESS.json``: the truth about outputs) and the scenes'
``_logs/run.json`` (what the last run did, and why a stage failed). A stage is

- ``failed`` if the latest record says so (a failed recompute leaves no marker: the store removes
  an outdated output before writing the new one);
- ``done`` if its marker exists (with the ``warnings`` its output recorded, if any);
- ``running`` if a live process on this host recorded that it started it, ``interrupted`` if that
  process is gone (a killed run: the next run resumes there);
- ``blocked`` if the last run did not run it because an upstream failed;
- ``pending`` otherwise.

Whether a ``done`` output is *current* depends on the config a run would use; the next run's
keys decide that (it skips current stages).
"""

from __future__ import annotations

import dataclasses
import os
import socket
from typing import Any, Literal

from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import read_run_record
from selfgeom.pipeline.stages import STAGE_ORDER
from selfgeom.pipeline.store import read_stage_warnings

__all__ = ["SceneStatus", "StageStatus", "StatusState", "scene_status", "work_dir_status"]

StatusState = Literal["done", "failed", "blocked", "running", "interrupted", "pending"]


@dataclasses.dataclass(frozen=True)
class StageStatus:
    stage: str
    state: StatusState
    error_type: str | None = None
    message: str | None = None
    fix: str | None = None
    blocked_by: tuple[str, ...] = ()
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
    def complete(self) -> bool:
        return all(s.state == "done" for s in self.stages.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "scene": self.scene,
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


def scene_status(layout: RunLayout, scene: str) -> SceneStatus:
    """The status of every stage of ``scene``."""
    record = read_run_record(layout, scene) or {}
    records: dict[str, Any] = record.get("stages", {})
    out: dict[str, StageStatus] = {}
    for stage in STAGE_ORDER:
        rec = records.get(stage) or {}
        state = rec.get("state")
        marker = layout.marker(scene, stage).is_file()
        kw: dict[str, Any] = {"seconds": rec.get("seconds")}
        if state == "failed":
            st = StageStatus(
                stage, "failed", error_type=rec.get("error_type"), message=rec.get("message"), fix=rec.get("fix"), **kw
            )
        elif marker:
            st = StageStatus(stage, "done", warnings=read_stage_warnings(layout, scene, stage), **kw)
        elif state == "running":
            alive = _alive(rec.get("pid"), rec.get("host"))
            st = StageStatus(stage, "running" if alive else "interrupted", **kw)
        elif state == "blocked":
            st = StageStatus(stage, "blocked", blocked_by=tuple(rec.get("blocked_by", ())), **kw)
        else:
            st = StageStatus(stage, "pending", **kw)
        out[stage] = st
    return SceneStatus(scene=scene, stages=out, last_run=record.get("last_run"))


def work_dir_status(layout: RunLayout) -> list[SceneStatus]:
    """:func:`scene_status` of every scene directory under the run root."""
    return [scene_status(layout, s) for s in layout.scene_ids()]
