"""Progress of long loops inside stages (TTA iterations, matched pairs, COLMAP mapping, training).

Library code calls :func:`report` (cheap, and a no-op unless someone listens); a front end (the
CLI's rich display) listens with :func:`listening`. The listener is process-wide, not per
thread, so stages that Prefect runs in worker threads reach it too; stages in other processes
(Dask workers) report to nobody.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["Progress", "ProgressSink", "listening", "listening_now", "report"]


@dataclasses.dataclass(frozen=True)
class Progress:
    """``done`` of ``total`` steps of ``task`` (e.g. ``"adapt"``) of ``scene``; ``info``: e.g. the current losses."""

    task: str
    done: int
    total: int | None
    scene: str | None = None
    info: str = ""


ProgressSink = Callable[[Progress], None]

_sinks: list[ProgressSink] = []
_lock = threading.Lock()


@contextmanager
def listening(sink: ProgressSink) -> Iterator[None]:
    """Send every :func:`report` of this process to ``sink`` while the block runs."""
    with _lock:
        _sinks.append(sink)
    try:
        yield
    finally:
        with _lock:
            _sinks.remove(sink)


def listening_now() -> bool:
    """Whether anyone listens (to skip work that only serves a progress display)."""
    return bool(_sinks)


def report(task: str, done: int, total: int | None, *, scene: str | None = None, info: str = "") -> None:
    """Tell the listeners (if any) that ``done`` of ``total`` steps of ``task`` are finished."""
    if not _sinks:
        return
    event = Progress(task, done, total, scene, info)
    with _lock:
        sinks = list(_sinks)
    for sink in sinks:
        sink(event)
