"""Peak memory of a block of work: the process's resident set (RSS) and CUDA's allocator.

RSS: a background thread samples ``/proc/self/statm`` every ``interval_s`` during the block; when
the block raised the process's own high-water mark (``getrusage``), that exact value is used. The
process's counters are only read, never reset, so ``/usr/bin/time`` and other tools still see
the whole run's peak. Without ``/proc`` (not Linux) only the high-water mark is known
(``rss_scope`` then says ``"process"``). CUDA's peak (``max_memory_allocated``, tensors only, not
the allocator's cache) is reported when CUDA was initialised; its peak statistic is reset per
block. Both are process-wide: with several scenes in one process at once (the Prefect engine's
threads) a stage's peak covers whatever ran beside it.
"""

from __future__ import annotations

import contextlib
import os
import resource
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = ["peak_memory"]

_STATM = Path("/proc/self/statm")
_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20 if hasattr(os, "sysconf") else 0.0


def _rss_mb() -> float | None:
    try:
        return int(_STATM.read_text().split()[1]) * _PAGE_MB
    except (OSError, IndexError, ValueError):
        return None


def _hwm_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def _cuda() -> object | None:
    torch = sys.modules.get("torch")  # never import torch just to measure
    if torch is None or not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return None
    return torch.cuda


@contextlib.contextmanager
def peak_memory(interval_s: float = 0.05) -> Iterator[dict[str, float | str]]:
    """Yields a dict that holds, after the block, ``peak_rss_mb``, ``rss_scope`` (``"stage"`` or
    ``"process"``) and, with CUDA in use, ``cuda_peak_allocated_mb``."""
    out: dict[str, float | str] = {}
    hwm_before = _hwm_mb()
    first = _rss_mb()
    sampled = [first or 0.0]
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(interval_s):
            rss = _rss_mb()
            if rss is not None and rss > sampled[0]:
                sampled[0] = rss

    sampler = threading.Thread(target=sample, name="peak-rss", daemon=True) if first is not None else None
    if sampler is not None:
        sampler.start()
    cuda = _cuda()
    if cuda is not None:
        cuda.reset_peak_memory_stats()  # type: ignore[attr-defined]
    try:
        yield out
    finally:
        stop.set()
        if sampler is not None:
            sampler.join()
        last = _rss_mb()
        hwm_after = _hwm_mb()
        if first is None:
            out.update(peak_rss_mb=round(hwm_after, 1), rss_scope="process")
        else:
            peak = max(sampled[0], last or 0.0, hwm_after if hwm_after > hwm_before else 0.0)
            out.update(peak_rss_mb=round(peak, 1), rss_scope="stage")
        cuda = cuda or _cuda()
        if cuda is not None:
            out["cuda_peak_allocated_mb"] = round(cuda.max_memory_allocated() / 2**20, 1)  # type: ignore[attr-defined]
