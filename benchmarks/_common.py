"""Shared helpers of the benchmark scripts: machine record, thread pinning, synthetic suites,
pipeline runs, metric aggregation, tables and JSON output.

Every script records :func:`machine_record` (platform, CPU, load average, memory, torch threads,
package versions, git commit) next to its seeds and config, so a JSON file says where and how
its numbers were made. Timings pin torch to one intra-op thread (:func:`pin_threads`): the
2-thread pool made small ops 10-100x slower under contention on the shared 2-core box
(docs/architecture.md).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

# Open3D's TSDF fusion (evaluation) and OpenMP-parallel ops slow down badly under contention on the
# shared box: one OpenMP thread, set before torch / open3d are imported by the scripts.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from selfgeom.eval.tables import METRIC_COLUMNS  # after OMP_NUM_THREADS: it imports torch

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
CACHE = REPO / ".cache" / "benchmarks"
SG_TINY_WEIGHTS = REPO / "data" / "sg_tiny" / "sg_tiny.safetensors"
"""The shipped sg-tiny weights (``selfgeom.models.sg_tiny.adapter.default_weights_path`` in a source checkout)."""
REAL_ROOT = REPO.parent / "shared" / "data" / "real"


def record_path(path: str | Path) -> str:
    """``path`` as the results JSON records it: relative to the checkout when it lies beside it
    (``../shared/...``), so results carry no machine-specific directory."""
    p = Path(path).absolute()
    return os.path.relpath(p, REPO) if p.is_relative_to(REPO.parent) else str(path)


SYNTHETIC_MATCHER: dict[str, str] = {"backend": "sift"}
"""The synthetic suites' pseudo-correspondences (bench_quality's synthetic suite, bench_ablations,
bench_peers; bench_tta_cost's sample scene), set over the ``demo`` preset they start from so that the
suites do not follow a change of the demo's matcher: SIFT. On these small renders sg-tiny + Self-Geometry
after the guard gains more with SIFT than with ALIKED + LightGlue at 1024 px and threshold 0.7 (bench_quality: +72 % vs +55 % AUC@30;
``--matcher-backend lightglue`` with ``--matcher-option`` runs the comparison)."""

ALIKED_SMALL_RENDERS: dict[str, Any] = {"backend": "lightglue", "filter_threshold": 0.7, "min_image_side_px": 1024}
"""ALIKED + LightGlue as it works on the small synthetic renders (enlarged to 1024 px, match probability
threshold 0.7; at the run default's 384 px / 0.1 it links views that see different sides of a room):
the comparison runs' setting (bench_quality ``--matcher-option``, bench_demo_matchers)."""

EXPORT_ROWS: dict[str, str] = {"export-baseline": "baseline", "export": "predict"}
"""The export rows and the export stage's ``source`` of each: the COLMAP model `selfgeom run` writes
(the guard's kept cameras after bundle adjustment on the filtered matches) and the same adjustment
from the baseline's cameras, which says what the TTA adds to that model."""


def export_metrics(config: Any, manifest: Any) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Per :data:`EXPORT_ROWS` row: the export stage of its source with ``config`` (the predict stage
    already run) and the evaluation of the exported model (poses only; None where a stage failed);
    also each row's :func:`run_pipeline` result and export compute time."""
    metrics, runs, seconds = {}, {}, {}
    layout, scene = config.layout(), manifest.scene_id
    for row, source in EXPORT_ROWS.items():
        run = run_pipeline(
            config.replace(export={"source": source}, evaluate={"sources": ["export"]}),
            manifest,
            ("export", "evaluate"),
        )
        metrics[row], runs[row] = evaluated_metrics(run, layout, scene).get("export"), run
        seconds[row] = stage_compute_s(layout, scene, "export")
    return metrics, runs, seconds


BENCH_SEED0 = 200100
"""First generator seed of this session's suites (sg-tiny trains on 0..9999, validates/tests on
100000.., the older benchmarks use 200000..200099)."""

FAST_MODES = ("pose", "sim3", "depth")
"""Evaluation modes of the benchmark runs by default: TSDF fusion of sg-tiny's depth took 100-200 s
per prediction set and mode on this box (``--recon`` adds ``recon_unposed`` / ``recon_posed``)."""
RECON_MODES = ("pose", "sim3", "recon_unposed", "recon_posed", "depth")

"""(label, evaluate mode, metric, higher is better) of the paper-style tables. ``AbsRel`` is the DA3
protocol's (depth scaled by the Sim(3) pose alignment: meaningless when the poses are); ``AbsRel med.``
scales each view by its median ratio (depth quality on its own)."""


def pin_threads(n: int = 1) -> int:
    """``torch.set_num_threads(n)`` (and interop 1 where still allowed); returns ``n``."""
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or parallel work has started
        pass
    return n


def _git() -> dict[str, Any]:
    def out(*args: str) -> str | None:
        try:
            return subprocess.run(
                ["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10, check=False
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    status = out("status", "--porcelain")
    return {"commit": out("rev-parse", "HEAD"), "dirty_files": None if status is None else len(status.splitlines())}


def machine_record() -> dict[str, Any]:
    """Where the numbers come from: the environment report, load, CPU model and git state."""
    import torch

    from selfgeom.envreport import collect_env

    env = collect_env()
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "date_utc": now_utc(),
        "python": env.python,
        "platform": env.platform,
        "cpu_model": cpu,
        "cpu_count": env.cpu_count,
        "memory_gib": env.memory_gib,
        "load_average_1_5_15": list(os.getloadavg()),
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "cuda": list(env.gpus) if env.cuda_available else None,
        "packages": env.packages,
        "git": _git(),
        "sg_tiny_weights_sha256": sg_tiny_weights_sha256(),
    }


def sg_tiny_weights_sha256() -> str | None:
    """Digest of the shipped sg-tiny weights (None when missing): which model the numbers are of."""
    from selfgeom.models.loading import file_sha256

    return file_sha256(SG_TINY_WEIGHTS) if SG_TINY_WEIGHTS.is_file() else None


def now_utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far (Linux ``ru_maxrss`` is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_json(name: str, payload: Mapping[str, Any], out: Path | None = None) -> Path:
    """Write ``benchmarks/results/<name>.json`` (or ``out``), NaN/inf as null."""
    path = out or RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean(payload), indent=1, sort_keys=False) + "\n", encoding="utf-8")
    return path


def suite_parser(doc: str, small: str, *, views: int, work: str) -> argparse.ArgumentParser:
    """The arguments of a benchmark on the synthetic suite: ``--small`` (``small``: what it runs),
    ``--scenes``, ``--views``, ``--num-sample-points``, ``--work`` (``CACHE / work``) and ``--out``."""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0])
    parser.add_argument("--small", action="store_true", help=small)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--views", type=int, default=views)
    parser.add_argument("--num-sample-points", type=int, default=100_000)
    parser.add_argument("--work", type=Path, default=CACHE / work)
    parser.add_argument("--out", type=Path, default=None)
    return parser


def suite_head(name: str, small: bool, specs: Sequence[Mapping[str, Any]], **config: Any) -> dict[str, Any]:
    """The head of a :func:`synthetic_suite` benchmark's record: its scenes' seeds and its ``config``
    (every suite runs with the ``demo`` run config)."""
    return {
        "benchmark": name,
        "small": small,
        "seeds": [s["seed"] for s in specs],
        "config": {"run_config_preset": "demo", **config},
    }


def write_result(
    name: str, head: Mapping[str, Any], data: Mapping[str, Any], *, wall_s: float, out: Path | None = None
) -> int:
    """Write a benchmark's record (``head``, then ``wall_s`` and :func:`machine_record`, then ``data``)
    with :func:`write_json`, say where, and return the exit status 0."""
    path = write_json(name, {**head, "wall_s": wall_s, "machine": machine_record(), **data}, out)
    print(f"wrote {path} ({wall_s:.0f} s)")
    return 0


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def median(values: Iterable[float]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.median(vals) if vals else float("nan")


def mean(values: Iterable[float | None]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return sum(vals) / len(vals) if vals else float("nan")


def delta_pct(value: float | None, base: float | None) -> float | None:
    """Relative change ``100 (value - base) / |base|`` (None when undefined), as the paper's tables."""
    if value is None or base is None or not math.isfinite(value) or not math.isfinite(base) or base == 0:
        return None
    return 100.0 * (value - base) / abs(base)


def fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def fmt_delta(value: float | None, base: float | None, digits: int = 3) -> str:
    """``0.512 (+3.1%)`` or just the value when there is no base."""
    d = delta_pct(value, base)
    return fmt(value, digits) if d is None else f"{fmt(value, digits)} ({d:+.1f}%)"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-markdown table (cells are str()-ed)."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Print a table with rich (benchmark scripts are CLI-facing)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for h in headers:
        table.add_column(str(h), justify="right")
    for r in rows:
        table.add_row(*(str(c) for c in r))
    Console(width=160).print(table)


# ---- scenes and pipeline runs ------------------------------------------------------------------


def synthetic_suite(
    n_scenes: int,
    *,
    seed0: int = BENCH_SEED0,
    n_views: int = 10,
    width: int = 256,
    height: int = 192,
    gt_points: int = 100_000,
) -> list[dict[str, Any]]:
    """Scene specs alternating ``eval-indoor`` / ``eval-outdoor`` (orbit, walk in turn), seeds ``seed0..``."""
    specs = []
    for k in range(n_scenes):
        preset = ("eval-indoor", "eval-outdoor")[k % 2]
        trajectory = ("orbit", "walk")[(k // 2) % 2]
        specs.append(
            {
                "preset": preset,
                "trajectory": trajectory,
                "seed": seed0 + k,
                "n_views": n_views,
                "width": width,
                "height": height,
                "gt_points": gt_points,
            }
        )
    return specs


def synthetic_manifest(spec: Mapping[str, Any], cache: Path = CACHE / "scenes"):
    """The (cached) synthetic scene of one :func:`synthetic_suite` spec."""
    from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate

    cfg = SyntheticSceneConfig.preset(
        spec["preset"],
        trajectory=spec["trajectory"],
        seed=spec["seed"],
        n_views=spec["n_views"],
        width=spec["width"],
        height=spec["height"],
        gt_points=spec["gt_points"],
    )
    return load_or_generate(cfg, cache)


def run_pipeline(run_config: Any, manifest: Any, stages: Sequence[str] | None = None) -> dict[str, Any]:
    """Run ``stages`` of ``manifest``'s scene with the plain runner (:func:`selfgeom.pipeline.scene.run_scene`);
    returns per-stage state / seconds / error, and the wall time."""
    from selfgeom.pipeline.scene import run_scene

    t0 = time.perf_counter()
    report = run_scene(run_config, run_config.layout(), manifest, stages=stages)
    wall = time.perf_counter() - t0
    stages_out = {
        name: {
            "state": r.state,
            "seconds": r.seconds,
            "error": None if r.error_type is None else f"{r.error_type}: {r.message}",
        }
        for name, r in report.stages.items()
    }
    return {"ok": report.ok, "wall_s": wall, "stages": stages_out}


def stage_compute_s(layout: Any, scene: str, stage: str) -> float | None:
    """Seconds the stage's current output took to compute (its marker's ``duration_s``), None if absent."""
    from selfgeom.errors import ArtifactError
    from selfgeom.pipeline.store import read_marker

    try:
        marker = read_marker(layout, scene, stage)
    except ArtifactError:
        return None
    return None if marker is None else float(marker.duration_s)


def scene_metrics(layout: Any, scene: str) -> dict[str, dict[str, float]]:
    """``{method: {"mode/metric": value}}`` from the evaluate stage's table of ``scene``."""
    from selfgeom.artifacts.evaluate import read_scene_metrics

    rows, _ = read_scene_metrics(layout, scene)
    out: dict[str, dict[str, float]] = {}
    for r in rows:
        out.setdefault(str(r["method"]), {})[f"{r['mode']}/{r['metric']}"] = float(r["value"])  # type: ignore[arg-type]
    return out


def evaluated_metrics(run: Mapping[str, Any], layout: Any, scene: str) -> dict[str, dict[str, float]]:
    """:func:`scene_metrics` when ``run`` (a :func:`run_pipeline` result) left an evaluate output, else
    ``{}`` (a failed upstream stage, e.g. the COLMAP reference, drops only its own rows)."""
    done = run["stages"].get("evaluate", {}).get("state") in ("done", "skipped")
    return scene_metrics(layout, scene) if done else {}


def metric_cells(metrics: Mapping[str, float] | None, base: Mapping[str, float] | None = None) -> list[str]:
    """The :data:`METRIC_COLUMNS` cells of one row, with the change vs ``base`` in %."""
    cells = []
    for _, mode, name, _ in METRIC_COLUMNS:
        key = f"{mode}/{name}"
        v = None if metrics is None else metrics.get(key)
        b = None if base is None else base.get(key)
        cells.append(fmt_delta(v, b) if base is not None else fmt(v))
    return cells


def mean_metrics(per_scene: Iterable[Mapping[str, float] | None]) -> dict[str, float]:
    """Unweighted mean over scenes of every metric key (scenes lacking a key are left out of its mean)."""
    acc: dict[str, list[float]] = {}
    for m in per_scene:
        for k, v in (m or {}).items():
            if v is not None and math.isfinite(v):
                acc.setdefault(k, []).append(v)
    return {k: sum(v) / len(v) for k, v in acc.items()}


def python_cmd(script: str, *args: str) -> str:
    """The command line as results record it: paths beside the checkout relative to it, other absolute
    paths (a machine's temporary work directory) as ``DIR``."""

    def arg(a: str) -> str:
        if not Path(a).is_absolute():
            return a
        rec = record_path(a)
        return "DIR" if Path(rec).is_absolute() else rec

    return " ".join([Path(sys.executable).name, f"benchmarks/{script}", *map(arg, args)])
