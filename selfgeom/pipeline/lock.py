"""Per-scene exclusive lock, so two runs on one work directory never write the same scene at once.

The lock is ``fcntl.flock(LOCK_EX)`` on ``layout.lock(scene)``. The kernel drops it when the
holder's file descriptor closes, including on SIGKILL, so a crashed run never leaves a stale lock.
The holder writes ``{pid, host, acquired_at, argv}`` into the file for error messages only; the
file itself is never deleted (deleting a locked file would let a second run lock a new inode).
Locks taken through separate :func:`scene_lock` calls exclude each other across processes *and*
threads. flock is reliable on local filesystems; on NFS use a local work directory.
"""

from __future__ import annotations

import dataclasses
import datetime
import fcntl
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

from selfgeom.errors import ConfigError, LockedError
from selfgeom.pipeline.layout import RunLayout

__all__ = ["LockMode", "SceneLock", "read_lock_owner", "scene_lock"]

logger = logging.getLogger(__name__)

LockMode = Literal["wait", "fail"]


@dataclasses.dataclass
class SceneLock:
    """A held scene lock (valid inside its ``with scene_lock(...)`` block)."""

    layout: RunLayout
    scene: str
    path: Path
    fd: int | None

    @property
    def held(self) -> bool:
        return self.fd is not None

    def check(self, layout: RunLayout, scene: str) -> None:
        """Raise :class:`LockedError` unless this handle holds the lock of ``(layout.root, scene)``."""
        if not self.held or self.layout.root != layout.root or self.scene != scene:
            raise LockedError(
                f"the lock passed is for scene {self.scene!r} under {self.layout.root} "
                f"({'held' if self.held else 'released'}), not for scene {scene!r} under {layout.root}"
            )


def read_lock_owner(layout: RunLayout, scene: str) -> dict[str, Any] | None:
    """The owner record of the scene's lock file, or None if empty/absent (may be stale)."""
    try:
        text = layout.lock(scene).read_text(encoding="utf-8")
    except OSError:
        return None
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        return None
    return data if isinstance(data, dict) else None


def _describe(owner: dict[str, Any] | None) -> str:
    if not owner:
        return "an unknown process (it has not written its owner record yet)"
    return f"pid {owner.get('pid')} on host {owner.get('host')} since {owner.get('acquired_at')} ({owner.get('argv')})"


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


@contextmanager
def scene_lock(
    layout: RunLayout,
    scene: str,
    *,
    mode: LockMode = "wait",
    timeout_s: float = 3600.0,
    poll_s: float = 0.05,
) -> Iterator[SceneLock]:
    """Hold the exclusive lock of ``scene`` for the ``with`` block.

    ``mode="fail"``: raise :class:`LockedError` naming the holder at once if the lock is taken.
    ``mode="wait"``: poll until free, at most ``timeout_s`` seconds, then raise :class:`LockedError`.
    """
    if mode not in ("wait", "fail"):
        raise ConfigError(f"lock mode must be 'wait' or 'fail', got {mode!r}")
    path = layout.lock(scene)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        start = time.monotonic()
        logged = False
        while not _try_lock(fd):
            owner = read_lock_owner(layout, scene)
            waited = time.monotonic() - start
            if mode == "fail":
                raise LockedError(
                    f"scene {scene!r} under {layout.root} is locked by {_describe(owner)}; "
                    "wait for that run, or use lock mode 'wait'"
                )
            if waited >= timeout_s:
                raise LockedError(
                    f"scene {scene!r} under {layout.root} still locked by {_describe(owner)} "
                    f"after waiting {waited:.1f} s"
                )
            if not logged:
                logger.info("scene %r is locked by %s; waiting up to %.0f s", scene, _describe(owner), timeout_s)
                logged = True
            time.sleep(min(poll_s, max(timeout_s - waited, 0.0)))
        owner_record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "acquired_at": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "argv": " ".join(sys.argv)[:500],
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(owner_record).encode("utf-8"), 0)
        handle = SceneLock(layout=layout, scene=scene, path=path, fd=fd)
        try:
            yield handle
        finally:
            handle.fd = None
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing the descriptor releases the flock
