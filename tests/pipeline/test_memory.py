"""Peak memory of a block: each block reports its own RSS high-water mark."""

from __future__ import annotations

import sys

import pytest

from selfgeom.pipeline.memory import peak_memory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM reset is Linux-only")
def test_each_block_reports_its_own_peak() -> None:
    with peak_memory() as big:
        block = bytearray(200 * 2**20)
        block[:: 4096] = b"x" * len(block[:: 4096])  # touch every page
        del block
    with peak_memory() as small:
        pass
    assert big["rss_scope"] == small["rss_scope"] == "stage"
    assert big["peak_rss_mb"] - small["peak_rss_mb"] > 150, (big, small)
    assert "cuda_peak_allocated_mb" not in small or small["cuda_peak_allocated_mb"] >= 0
