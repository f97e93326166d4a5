"""Smoke run of benchmarks/bench_peers.py's core at the smallest size (one tiny scene, the methods'
smoke presets): every method's stages run and its rows come out; no quality figures are checked."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import _common as C
import bench_peers

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = {"preset": "eval-indoor", "trajectory": "orbit", "seed": C.BENCH_SEED0 + 1, "n_views": 5,
        "width": 128, "height": 96, "gt_points": 5000}  # fmt: skip


def test_every_method_runs_and_gives_a_row(tmp_path: Path) -> None:
    manifest = C.synthetic_manifest(TINY, tmp_path / "scenes")
    res = bench_peers.run_scene_methods(manifest, tmp_path / "work", dict(bench_peers.SMALL_METHODS), 2000)
    assert res["baseline"] is not None and 0.0 <= res["baseline"]["pose/auc30"] <= 1.0
    for name, rec in res["methods"].items():
        assert rec["ok"], (name, rec["stages"])
        assert rec["stages"]["adapt"]["state"] == "done" and rec["adapt_s"] > 0
        assert rec["metrics"]["depth/abs_rel"] > 0
    methods = list(bench_peers.SMALL_METHODS)
    rows = bench_peers.table_rows(bench_peers.summarise([res], methods), methods)
    assert [r[0] for r in rows] == ["sg-tiny (baseline)", "+Self-Geometry", "+TCO (GT-free)", "+Free-Geometry"]
