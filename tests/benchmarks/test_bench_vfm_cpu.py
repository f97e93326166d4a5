"""bench_vfm_cpu at its smallest: DA3-small (the official architecture, random weights) through every stage of
``selfgeom run`` at long_side=252, 2 TTA iterations, and the section make_results renders from it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import bench_vfm_cpu
import make_results

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"


def test_plain_outputs_give_a_da3_checkpoint_with_finite_positive_focals(tmp_path: Path) -> None:
    from selfgeom.models.registry import get_adapter

    ckpt = bench_vfm_cpu._checkpoint(tmp_path, "da3-small")
    assert {p.name for p in ckpt.iterdir()} == {"model.safetensors", "config.json"}
    adapter = get_adapter("da3-small", weights=ckpt, long_side=126)  # strict load of the hub layout
    rng = np.random.default_rng(0)
    with torch.no_grad():
        out = adapter(adapter.preprocess([rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(2)]))
    focal = out.K[:, [0, 1], [0, 1]]
    assert torch.isfinite(focal).all() and (focal > 0).all()
    assert (focal < 10 * 126).all(), focal  # ~1 rad field of view, not the random decoder's ~1e8 px


@pytest.mark.skipif(not (REAL / "fountain-P11" / "images").is_dir(), reason="needs ../shared/data/real")
def test_da3_small_runs_every_stage_and_is_reported(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    args = ["--models", "da3-small", "--sizes", "252", "--threads", "1", "--work", str(tmp_path / "w")]
    assert bench_vfm_cpu.main([*args, "--real", str(REAL), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    (row,) = d["rows"]
    assert row["exit_code"] == 0 and row["iterations"] == 2, row
    assert all(s["state"] == "done" for s in row["stages"].values()), row["stages"]
    assert row["allocator"]["mode"] == "compact"  # a model other than sg-tiny on the CPU
    peaks = {k: s["peak_rss_gb"] for k, s in row["stages"].items()}
    assert 0.2 < peaks["baseline"] < peaks["adapt"] < 8.0, peaks  # the TTA step holds more than a forward
    assert row["adapt_within_goal"] and row["process_max_rss_gb"] >= peaks["adapt"] * 0.9
    text = "\n".join(make_results.vfm_cpu_section(d))
    assert "| da3-small | long_side=252 | yes | 2 |" in text
    again = tmp_path / "again.json"  # --collect reads the same run back without running it
    assert bench_vfm_cpu.main([*args, "--collect", "--out", str(again)]) == 0
    assert json.loads(again.read_text())["rows"][0]["stages"] == row["stages"]
