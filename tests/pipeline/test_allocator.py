"""The CPU allocator settings: freed large blocks go back to the OS, the environment wins, ``auto`` resolves per model."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from selfgeom.pipeline.allocator import ENV_VARS, _glibc
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import SceneRun

needs_glibc = pytest.mark.skipif(_glibc() is None, reason="the settings are glibc's")

# Frees 32 blocks of 8 MiB that lie between small live blocks, after one freed 8 MiB block raised glibc's
# dynamic mmap threshold (as a model's first activations do), and prints the RSS they leave behind.
_RESIDUE = r"""
import ctypes, json, sys
from selfgeom.pipeline.allocator import apply_cpu_allocator
record = apply_cpu_allocator(sys.argv[1])
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
libc.memset.argtypes = (ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t)
page_mb = __import__("os").sysconf("SC_PAGE_SIZE") / 2**20
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * page_mb
big = 8 << 20
libc.free(libc.malloc(big))
before = rss()
blocks, pins = [], []
for _ in range(32):
    p = libc.malloc(big)
    libc.memset(p, 1, big)
    blocks.append(p)
    pins.append(libc.malloc(256 << 10))
for p in blocks:
    libc.free(p)
print(json.dumps({"record": record, "residue_mb": rss() - before}))
"""


def _residue(mode: str, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in ENV_VARS.values()}
    out = subprocess.run(
        [sys.executable, "-c", _RESIDUE, mode], env={**clean, **env}, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@needs_glibc
def test_compact_returns_freed_large_blocks_that_glibc_keeps_by_default() -> None:
    default = _residue("default")
    compact = _residue("compact")
    assert default["record"] == {"mode": "default", "source": "glibc default"}
    assert compact["record"] == {
        "mode": "compact",
        "source": "selfgeom",
        "mmap_threshold_bytes": 1 << 20,
        "trim_threshold_bytes": 1 << 20,
        "arena_max": 1,
    }
    assert default["residue_mb"] > 200, default  # 31-32 freed blocks of 8 MiB stay resident
    assert compact["residue_mb"] < 40, compact  # only the 256 KiB pins (8 MiB) and noise


@needs_glibc
def test_settings_in_the_environment_win_and_are_recorded() -> None:
    env = _residue("compact", MALLOC_ARENA_MAX="2")
    assert env["record"] == {"mode": "compact", "source": "environment", "arena_max": "2"}
    assert env["residue_mb"] > 200, env  # nothing was set: glibc's dynamic threshold keeps the blocks
    both = _residue("compact", MALLOC_MMAP_THRESHOLD_="1048576", MALLOC_TRIM_THRESHOLD_="1048576")
    assert both["record"]["source"] == "environment" and both["residue_mb"] < 40, both


@pytest.mark.parametrize(
    ("changes", "mode"),
    [
        ({}, "default"),  # sg-tiny
        ({"model": "vggt", "device": "cpu"}, "compact"),
        ({"model": "da3-small"}, "compact"),  # auto device on a machine without CUDA
        ({"model": "pi3", "device": "cpu", "cpu_allocator": "default"}, "default"),
        ({"cpu_allocator": "compact"}, "compact"),
        ({"model": "vggt", "device": "cpu", "stages": ("ingest", "match")}, "default"),  # no model stage planned
    ],
)
def test_auto_is_compact_only_where_a_large_model_runs_on_the_cpu(tmp_path, changes, mode) -> None:
    if "model" in changes and "device" not in changes and torch.cuda.is_available():
        pytest.skip("auto resolves to CUDA here")
    run = SceneRun(RunConfig(work_dir=str(tmp_path), **changes), RunLayout(tmp_path), "s1")
    assert run.allocator_mode() == mode
