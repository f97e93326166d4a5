"""Peak memory of a block: each block reports its own RSS peak, and the process's counters are
left alone (``/usr/bin/time`` still sees the whole run's peak)."""

from __future__ import annotations

import resource
import sys
import time

import pytest

from selfgeom.pipeline.memory import peak_memory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/statm is Linux-only")
def test_each_block_reports_its_own_peak() -> None:
    with peak_memory() as big:
        block = bytearray(200 * 2**20)
        block[::4096] = b"x" * len(block[::4096])  # touch every page
        time.sleep(0.3)
        del block
    hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with peak_memory() as small:
        pass
    assert big["rss_scope"] == small["rss_scope"] == "stage"
    assert big["peak_rss_mb"] - small["peak_rss_mb"] > 150, (big, small)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 >= hwm >= big["peak_rss_mb"] - 1
    assert "cuda_peak_allocated_mb" not in small or small["cuda_peak_allocated_mb"] >= 0
