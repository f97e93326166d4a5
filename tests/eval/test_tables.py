"""Metric tables and the paper-layout summary (selfgeom.eval.tables)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from rich.console import Console

from selfgeom.errors import SchemaError
from selfgeom.eval.tables import aggregate, metric_rows, print_summary, read_metrics, summary_tables, write_metrics
from selfgeom.schemas.artifacts import write_table


def _rows() -> list[dict]:
    rows = []
    for method, bump in (("VGGT", 0.0), ("VGGT-Ours", 0.1)):
        for dataset, base in (("eth3d", 0.2), ("7scenes", 0.4)):
            for k, scene in enumerate(("a", "b")):
                metrics = {
                    "pose": {"auc03": base + bump + 0.1 * k, "auc30": 0.8},
                    "recon_unposed": {"fscore": 0.5 + bump},
                    "recon_posed": {"fscore": 0.6},
                    "depth": {"abs_rel": 0.1 - bump / 2},
                }
                rows += metric_rows(dataset, scene, method, metrics)
    return rows


def test_parquet_round_trip(tmp_path: Path) -> None:
    rows = _rows()
    path = write_metrics(tmp_path / "metrics.parquet", rows, stage_key="k1", config_json='{"preset": "eth3d"}')
    back = read_metrics(path)
    assert back == rows
    assert {r["mode"] for r in back} == {"pose", "recon_unposed", "recon_posed", "depth"}
    # A table of another kind is refused.
    import pyarrow as pa

    other = tmp_path / "other.parquet"
    write_table(
        other,
        pa.table(
            {
                "scene": ["s"],
                "image0": ["a"],
                "image1": ["b"],
                "n_matches": [1],
                "n_inliers": [1],
                "inlier_ratio": [1.0],
                "score_mean": [1.0],
            }
        ),
        kind="pair_summary",
        stage_key="k",
        config_json="{}",
    )
    with pytest.raises(SchemaError):
        read_metrics(other)


def test_aggregate_is_mean_over_scenes() -> None:
    agg = aggregate(_rows())
    assert agg[("VGGT", "eth3d")][("pose", "auc03")] == pytest.approx(0.25)
    assert agg[("VGGT-Ours", "7scenes")][("pose", "auc03")] == pytest.approx(0.55)


def test_summary_layout_means_and_deltas() -> None:
    tables = summary_tables(_rows(), baseline_method="VGGT")
    assert [t.title for t in tables] == ["Pose estimation", "Geometry estimation (F1)", "Depth estimation"]
    pose = tables[0]
    headers = [str(c.header) for c in pose.columns]
    assert headers == [
        "Method",
        "7Scenes\nAUC@3",
        "7Scenes\nAUC@30",
        "ETH3D\nAUC@3",
        "ETH3D\nAUC@30",
        "Mean\nAUC@3",
        "Mean\nAUC@30",
    ]
    cells = {str(c.header): list(c._cells) for c in pose.columns}
    assert cells["Method"] == ["VGGT", "VGGT-Ours"]
    assert cells["Mean\nAUC@3"][0] == "0.35"  # mean of 0.45 (7Scenes) and 0.25 (ETH3D)
    assert cells["Mean\nAUC@3"][1] == "0.45 [green](+28.6%)[/green]"
    geometry = {str(c.header): list(c._cells) for c in tables[1].columns}
    assert geometry["ETH3D\nF1 w/o p."] == ["0.50", "0.60 [green](+20.0%)[/green]"]
    assert geometry["ETH3D\nF1 w/ p."][1] == "0.60 [default](+0.0%)[/default]"
    depth = {str(c.header): list(c._cells) for c in tables[2].columns}
    assert depth["Mean\nAbsRel"] == ["0.10", "0.05 [green](-50.0%)[/green]"]  # lower is better
    worse = summary_tables(_rows(), baseline_method="VGGT-Ours")[2]
    assert list(worse.columns[-1]._cells) == ["0.05", "0.10 [red](+100.0%)[/red]"]


def test_print_summary_renders_with_notes() -> None:
    out = io.StringIO()
    print_summary(_rows(), Console(file=out, width=200), notes=["seeded sampling", "seeded sampling"])
    text = out.getvalue()
    for label in ("AUC@3", "AUC@30", "F1 w/o p.", "F1 w/ p.", "AbsRel", "ETH3D", "Mean"):
        assert label in text
    assert text.count("seeded sampling") == 1
