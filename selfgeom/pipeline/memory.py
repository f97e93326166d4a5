"""Peak memory of a block of work: the process's resident set (RSS) and CUDA's allocator.

On Linux the RSS high-water mark (``VmHWM``) is reset before the block (``/proc/self/clear_refs``),
so each stage reports its own peak; where that is not possible the value is the process's peak
so far (``getrusage``) and ``rss_scope`` says ``"process"``. CUDA's peak (``max_memory_allocated``,
tensors only, not the allocator's cache) is reported when CUDA was initialised. Both are
process-wide: with several scenes in one process at once (the Prefect engine's threads) a stage's
peak covers whatever ran beside it.
"""

from __future__ import annotations

import contextlib
import gc
import re
import resource
import sys
from collections.abc import Iterator
from pathlib import Path

__all__ = ["peak_memory"]

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _hwm_mb() -> float | None:
    try:
        match = re.search(r"^VmHWM:\s+(\d+)\s+kB", _STATUS.read_text(), re.MULTILINE)
    except OSError:
        return None
    return int(match.group(1)) / 1024 if match else None


def _reset_hwm() -> bool:
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def _cuda() -> object | None:
    torch = sys.modules.get("torch")  # never import torch just to measure
    if torch is None or not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return None
    return torch.cuda


@contextlib.contextmanager
def peak_memory() -> Iterator[dict[str, float | str]]:
    """Yields a dict that holds, after the block, ``peak_rss_mb``, ``rss_scope`` (``"stage"`` or
    ``"process"``) and, with CUDA in use, ``cuda_peak_allocated_mb``."""
    out: dict[str, float | str] = {}
    gc.collect()  # what an earlier stage left in reference cycles would count as this stage's
    scoped = _reset_hwm() and _hwm_mb() is not None
    cuda = _cuda()
    if cuda is not None:
        cuda.reset_peak_memory_stats()  # type: ignore[attr-defined]
    try:
        yield out
    finally:
        hwm = _hwm_mb() if scoped else None
        if hwm is not None:
            out.update(peak_rss_mb=round(hwm, 1), rss_scope="stage")
        else:
            kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB on Linux
            out.update(peak_rss_mb=round(kb / 1024, 1), rss_scope="process")
        cuda = cuda or _cuda()
        if cuda is not None:
            out["cuda_peak_allocated_mb"] = round(cuda.max_memory_allocated() / 2**20, 1)  # type: ignore[attr-defined]
