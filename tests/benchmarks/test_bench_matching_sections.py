"""The real-scene matching and long-capture benchmarks' scoring and their RESULTS.md sections, on
handmade inputs (the benchmarks themselves take minutes)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import _common as C  # noqa: E402
import bench_matching  # noqa: E402
import bench_pairs  # noqa: E402
import make_results  # noqa: E402


def _two_views() -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[1, 0, 3] = -0.5  # the second camera 0.5 to the right: epipolar lines are image rows
    return K, T


def test_pair_rows_count_epipolar_inliers_and_wide_pairs():
    K, T = _two_views()
    kp0 = np.array([[100.0, 50.0], [200.0, 80.0], [300.0, 90.0]], np.float32)
    kp1 = np.array([[80.0, 50.0], [150.0, 95.0], [10.0, 90.5]], np.float32)  # rows 0, 2 on their line
    pairs = [(0, 1, np.array([0, 1, 2]), np.array([0, 1, 2]))]
    rows = bench_matching._pair_rows([kp0, kp1], pairs, K, T, [2.0, 2.0], ring=False)
    assert rows == [{"i": 0, "j": 1, "gap": 1, "matches": 3, "correct": 2, "min_keypoints": 3}]
    s = bench_matching._summary(rows)
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == pytest.approx(2 / 3)
    assert s["pairs_100_correct"] == 0 and bench_matching._gap(0, 15, 16, ring=True) == 1


def test_subset_auc_counts_unregistered_views_as_misses():
    T = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    T[:, 0, 3] = torch.tensor([0.0, 1.0, 2.0])
    poses = {n: T[k].numpy() for k, n in enumerate("abc")}
    assert bench_pairs._subset_auc(poses, list("abc"), T)["auc30"] == pytest.approx(1.0)
    partial = bench_pairs._subset_auc({k: poses[k] for k in "ab"}, list("abc"), T)
    assert partial["registered"] == 2 and partial["auc30"] == pytest.approx(1 / 3)


def _matcher_entry(s_per_pair: float) -> dict:
    summary = {
        "pairs": 3,
        "matches_per_pair": 500.0,
        "correct_per_pair": 400.0,
        "precision": 0.8,
        "recall": 0.2,
        "pairs_100_correct": 3,
    }
    return {
        "keypoints_mean": 2048.0,
        "extract_s_per_image": 1.5,
        "match_s_per_pair": s_per_pair - 1.0,
        "s_per_pair": s_per_pair,
        "cpu": {"extract_s_per_image": 1.0, "match_s_per_pair": 1.1, "s_per_pair": 1.2},
        "all": summary,
        "wide": summary,
    }


def test_results_sections_render():
    machine = C.machine_record()
    real = {
        "config": {
            "keypoints": 2048,
            "max_side_px": 1024,
            "threshold_px_at_extraction_resolution": 2.0,
            "wide_gap": 4,
            "goal_s_per_pair": 1.0,
        },
        "machine": machine,
        "rows": [{"scene": "fountain-P11", "matchers": {"aliked_lightglue": _matcher_entry(2.5)}}],
    }
    text = "\n".join(make_results.matching_real_section(real))
    assert "## Matching on real scenes" in text and "ALIKED + LightGlue (default)" in text
    assert "1.20 s of CPU per pair (LightGlue 1.10 s per pair" in text and "goal is not met" in text
    assert "2 torch threads" not in text  # a record without the two-thread row
    real["rows"][0]["matchers"]["aliked_lightglue_2_threads"] = _matcher_entry(0.9)
    text = "\n".join(make_results.matching_real_section(real))
    assert "ALIKED + LightGlue (default), 2 threads" in text  # its table row
    assert "On both cores (2 torch threads): 0.90 s wall clock per pair" in text and "goal is met on this" in text
    sel = {"auc05": 0.9, "auc15": 0.95, "auc30": 0.97, "registered": 20}
    pairs = {
        "machine": {**machine, "torch_threads": 1},  # as bench_pairs pins by default
        "row": {
            "n_views": 100,
            "image_hw": [480, 640],
            "preset": None,
            "selection": {
                "pairs": {
                    "mode": "sequential+retrieval",
                    "reason": "100 views > 30",
                    "n_pairs": 700,
                    "n_pairs_all": 4950,
                }
            },
            "selection_recall": {"recall": 0.5},
            "pairs_true": 900,
            "match_stage_s": 280.0,
            "goal_s": 300.0,
            "subset": list(range(20)),
            "selected": sel,
            "all_pairs": {**sel, "n_pairs": 190},
        },
    }
    text = "\n".join(make_results.pairs_section(pairs))
    assert "## Long captures (bench_pairs, matcher config: default)" in text and "700 of 4950 pairs" in text and "280 s" in text


@pytest.mark.parametrize("name", ["bench_matching_real", "bench_matching"])
def test_printed_tables_read_every_column_of_the_stored_results(name: str) -> None:
    import json

    d = json.loads((BENCH / "results" / f"{name}.json").read_text())
    records, columns = (
        (bench_matching.real_records(d["rows"]), bench_matching.REAL_COLUMNS)
        if name == "bench_matching_real"
        else (d["rows"], bench_matching.COLUMNS)
    )
    rows = bench_matching.table(records, columns)
    assert rows and all(len(r) == len(columns) for r in rows)
    assert all(c != "-" for r in rows for c in r[:3])  # names and counts are always present
