"""glibc malloc settings for CPU runs of the large foundation models (VGGT, π3, DA3).

glibc serves an allocation below its mmap threshold from heaps it returns to the OS only from
their top, and it raises that threshold (up to 32 MiB) each time a freed block was mmapped. A
model's activations, tens of MiB each, then land on the heap after the first few, and once freed
they stay resident behind live blocks: on the CPU a train-mode forward's RSS grows far beyond
what its live tensors hold. The ``compact`` settings, M_MMAP_THRESHOLD = M_TRIM_THRESHOLD = 1 MiB
and M_ARENA_MAX = 1 (the same as exporting ``MALLOC_MMAP_THRESHOLD_=1048576
MALLOC_TRIM_THRESHOLD_=1048576 MALLOC_ARENA_MAX=1``), give every block above 1 MiB back when it
is freed, at the cost of page faults on every new one (measured figures: docs/vfm-adapters.md).

They are process-wide and last for the rest of the process: glibc has no way back to its dynamic
threshold. Settings already in the environment win (glibc read them at start-up) and are only
recorded; elsewhere than glibc nothing is changed. Numbers never change with these settings, so
they are not part of any stage key.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import threading
from typing import Literal

__all__ = ["COMPACT", "ENV_VARS", "CpuAllocator", "apply_cpu_allocator"]

logger = logging.getLogger(__name__)

CpuAllocator = Literal["auto", "compact", "default"]

COMPACT = {"mmap_threshold_bytes": 1 << 20, "trim_threshold_bytes": 1 << 20, "arena_max": 1}
"""The ``compact`` values."""

_SETTINGS = {  # name: (glibc's mallopt parameter in malloc.h, its environment variable)
    "mmap_threshold_bytes": (-3, "MALLOC_MMAP_THRESHOLD_"),
    "trim_threshold_bytes": (-1, "MALLOC_TRIM_THRESHOLD_"),
    "arena_max": (-8, "MALLOC_ARENA_MAX"),
}
ENV_VARS = {name: var for name, (_, var) in _SETTINGS.items()}
"""glibc's environment variable for each setting."""

_lock = threading.Lock()
_applied: dict[str, object] | None = None


def _glibc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()
        libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
        return libc
    except (OSError, AttributeError):
        return None


def apply_cpu_allocator(mode: Literal["compact", "default"]) -> dict[str, object]:
    """Apply ``mode`` to this process (``default`` changes nothing) and say what the allocator now runs with.

    Returns ``{"mode", "source", ...}``: ``source`` is ``"selfgeom"`` (set here, now or by an earlier
    call in this process), ``"environment"`` (``MALLOC_*`` variables were set: left as they are),
    ``"glibc default"`` or ``"not glibc"``; the applied values follow the :data:`COMPACT` names.
    """
    global _applied
    env = {name: os.environ[var] for name, var in ENV_VARS.items() if var in os.environ}
    with _lock:
        if _applied is not None:
            return dict(_applied)
        if env:
            return {"mode": mode, "source": "environment", **env}
        if mode == "default":
            return {"mode": mode, "source": "glibc default"}
        libc = _glibc()
        if libc is None:
            return {"mode": mode, "source": "not glibc"}
        failed = [name for name, value in COMPACT.items() if libc.mallopt(_SETTINGS[name][0], value) != 1]
        if failed:
            logger.warning("mallopt refused %s; glibc keeps its own values for them", ", ".join(failed))
        _applied = {"mode": mode, "source": "selfgeom", **{k: v for k, v in COMPACT.items() if k not in failed}}
        logger.info("CPU allocator: %s (freed blocks above 1 MiB go back to the OS)", _applied)
        return dict(_applied)
