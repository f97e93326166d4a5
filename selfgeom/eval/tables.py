"""Metric tables (Parquet, long format) and the summary in the paper's layout.

Rows follow :data:`selfgeom.schemas.artifacts.METRICS_SCHEMA`: ``dataset, scene, method, mode,
metric, value`` (modes and metric names: :mod:`selfgeom.eval.scene`). Files are written with
:func:`selfgeom.schemas.artifacts.write_table` (atomic, validated, versioned).

Aggregation as DA3: per (method, dataset) the unweighted mean over scenes; the "Mean" column
is the unweighted mean of those per-dataset values over the datasets shown that have the metric
(the paper's Mean spans 7Scenes, ETH3D, ScanNet++ and HiRoom).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from selfgeom.eval.scene import SceneEvaluation
from selfgeom.schemas.artifacts import METRICS_SCHEMA, read_table, write_table

logger = logging.getLogger(__name__)

__all__ = [
    "DATASET_LABELS",
    "DATASET_ORDER",
    "METRIC_COLUMNS",
    "SUMMARY_COLUMNS",
    "MetricRow",
    "aggregate",
    "metric_rows",
    "print_summary",
    "read_metrics",
    "rows_to_table",
    "summary_tables",
    "table_to_rows",
    "write_metrics",
]

MetricRow = dict[str, object]
"""``{"dataset", "scene", "method", "mode", "metric": str, "value": float}``."""

METRIC_COLUMNS: tuple[tuple[str, str, str, bool], ...] = (
    ("AUC@1", "pose", "auc01", True),
    ("AUC@3", "pose", "auc03", True),
    ("AUC@30", "pose", "auc30", True),
    ("F1 w/o p.", "recon_unposed", "fscore", True),
    ("F1 w/ p.", "recon_posed", "fscore", True),
    ("AbsRel", "depth", "abs_rel", False),
    ("AbsRel med.", "depth", "abs_rel_median_scaled", False),
)
"""(label, mode, metric, higher is better) of every headline metric: the summary's and the benchmarks' tables."""

SUMMARY_COLUMNS = tuple(c for c in METRIC_COLUMNS if c[0] in ("AUC@3", "AUC@30", "F1 w/o p.", "F1 w/ p.", "AbsRel"))
"""The :data:`METRIC_COLUMNS` of the summary, in the paper's order."""

DATASET_ORDER: tuple[str, ...] = (
    "7scenes",
    "eth3d",
    "scannetpp",
    "hiroom",
    "strecha",
    "middlebury",
    "colmap",
    "folder",
    "synthetic",
    "synthetic-outdoor",
)
DATASET_LABELS: Mapping[str, str] = {
    "7scenes": "7Scenes",
    "eth3d": "ETH3D",
    "scannetpp": "ScanNet++",
    "hiroom": "HiRoom",
    "strecha": "Strecha",
    "middlebury": "Middlebury",
    "colmap": "COLMAP",
    "folder": "Folder",
    "synthetic": "Synthetic",
    "synthetic-outdoor": "Synthetic (outdoor)",
}

_TABLE_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Pose estimation", ("AUC@3", "AUC@30")),
    ("Geometry estimation (F1)", ("F1 w/o p.", "F1 w/ p.")),
    ("Depth estimation", ("AbsRel",)),
)


def metric_rows(
    dataset: str, scene: str, method: str, result: SceneEvaluation | Mapping[str, Mapping[str, float]]
) -> list[MetricRow]:
    """Long rows of one scene's ``SceneEvaluation`` (or its ``metrics`` mapping), sorted by mode, metric."""
    metrics = result.metrics if isinstance(result, SceneEvaluation) else result
    return [
        {"dataset": dataset, "scene": scene, "method": method, "mode": mode, "metric": name, "value": float(value)}
        for mode in sorted(metrics)
        for name, value in sorted(metrics[mode].items())
    ]


def rows_to_table(rows: Iterable[MetricRow]) -> pa.Table:
    """A ``METRICS_SCHEMA`` table of the rows."""
    rows = list(rows)
    return pa.Table.from_pydict({f.name: [r[f.name] for r in rows] for f in METRICS_SCHEMA}, schema=METRICS_SCHEMA)


def table_to_rows(table: pa.Table) -> list[MetricRow]:
    """Inverse of :func:`rows_to_table`."""
    return table.select(METRICS_SCHEMA.names).to_pylist()


def write_metrics(path: str | Path, rows: Iterable[MetricRow], *, stage_key: str, config_json: str) -> Path:
    """Write rows as a ``metrics`` Parquet table (atomic; footer carries stage key and config)."""
    return write_table(path, rows_to_table(rows), kind="metrics", stage_key=stage_key, config_json=config_json)


def read_metrics(path: str | Path) -> list[MetricRow]:
    """Read and validate a ``metrics`` table."""
    return table_to_rows(read_table(path, "metrics"))


def aggregate(rows: Iterable[MetricRow]) -> dict[tuple[str, str], dict[tuple[str, str], float]]:
    """``{(method, dataset): {(mode, metric): mean over scenes}}`` (unweighted ``np.mean``)."""
    groups: dict[tuple[str, str], dict[tuple[str, str], list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        groups[(str(r["method"]), str(r["dataset"]))][(str(r["mode"]), str(r["metric"]))].append(float(r["value"]))
    return {key: {m: float(np.mean(v)) for m, v in vals.items()} for key, vals in groups.items()}


def _ordered(names: Iterable[str], order: Sequence[str]) -> list[str]:
    names = set(names)
    return [d for d in order if d in names] + sorted(names - set(order))


def _cell(value: float | None, base: float | None, higher_is_better: bool) -> str:
    """``0.45`` or, against a baseline, ``0.45 (+28.6%)`` in green (better) or red (worse)."""
    if value is None:
        return "-"
    text = f"{value:.2f}" if abs(value) < 100 else f"{value:.3g}"
    if base is not None and base != 0 and np.isfinite(base) and np.isfinite(value):
        change = (value - base) / abs(base) * 100
        better = change > 0 if higher_is_better else change < 0
        colour = "green" if better else "red" if change != 0 else "default"
        text += f" [{colour}]({change:+.1f}%)[/{colour}]"
    return text


def summary_tables(
    rows: Iterable[MetricRow],
    *,
    baseline_method: str | None = None,
    methods: Sequence[str] | None = None,
    datasets: Sequence[str] | None = None,
) -> list[Table]:
    """The paper's tables: methods as rows, per dataset and Mean the columns of each group.

    Groups: pose (AUC@3, AUC@30), geometry (F1 w/o p., F1 w/ p.), depth (AbsRel). With
    ``baseline_method`` every other method's cell shows Δ% against it, as in the paper (green
    better, red worse; for AbsRel lower is better). Values print with two decimals.
    """
    agg = aggregate(rows)
    methods = (
        list(methods) if methods is not None else sorted({m for m, _ in agg}, key=lambda m: (m != baseline_method, m))
    )
    datasets = list(datasets) if datasets is not None else _ordered({d for _, d in agg}, DATASET_ORDER)
    columns = {label: (mode, metric) for label, mode, metric, _ in SUMMARY_COLUMNS}
    higher = {label: up for label, _, _, up in SUMMARY_COLUMNS}

    def value(method: str, dataset: str | None, label: str) -> float | None:
        key = columns[label]
        if dataset is not None:
            return agg.get((method, dataset), {}).get(key)
        vals = [agg[(method, d)][key] for d in datasets if key in agg.get((method, d), {})]
        return float(np.mean(vals)) if vals else None

    tables = []
    for title, labels in _TABLE_GROUPS:
        table = Table(title=title, caption="Mean: unweighted over the datasets shown; per dataset: mean over scenes")
        table.add_column("Method", style="bold")
        for dataset in [*datasets, None]:
            name = "Mean" if dataset is None else DATASET_LABELS.get(dataset, dataset)
            for label in labels:
                table.add_column(f"{name}\n{label}", justify="right")
        for method in methods:
            cells = []
            for dataset in [*datasets, None]:
                for label in labels:
                    base = None
                    if baseline_method is not None and method != baseline_method:
                        base = value(baseline_method, dataset, label)
                    cells.append(_cell(value(method, dataset, label), base, higher[label]))
            table.add_row(method, *cells)
        tables.append(table)
    return tables


def print_summary(
    rows: Iterable[MetricRow],
    console: Console | None = None,
    *,
    baseline_method: str | None = None,
    notes: Sequence[str] = (),
) -> None:
    """Print :func:`summary_tables` (and any evaluation ``notes``) to ``console`` (default stdout)."""
    console = console or Console()
    for table in summary_tables(list(rows), baseline_method=baseline_method):
        console.print(table)
    for note in dict.fromkeys(notes):
        console.print(f"[dim]note: {escape(note)}[/dim]")
