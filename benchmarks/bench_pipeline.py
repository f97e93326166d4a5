"""End-to-end demo wall time, the cached re-run, per-stage times and the paper's complexity split.

What runs: :func:`selfgeom.demo.run_demo` (what ``selfgeom demo`` runs: environment report,
geometry self-check, every stage on the shipped sample scene ``data/sample_scene`` — 12 views
192x144, sg-tiny, SIFT, TTA preset ``sg-tiny`` (100 iterations), COLMAP ``small-images``,
evaluation with 100,000 sampled points — then the HTML report and the summary table) in a fresh
work dir, then the same command again, which finds every stage key unchanged and skips it.
``--iterations`` overrides the TTA iterations (stated in the output).

Per-stage seconds come from the scene's run record (``_logs/run.json``) of the first run. The
complexity split follows the paper's table (Init = LightGlue matching + filtering, FAN, GDO =
the 50-iteration TTA, Total): Init = our match + filter stages + the loop's own init (LoRA
injection, guard split, Huber deltas), FAN = select_views + the loop's sampler set-up, GDO = the
loop's iterations (``gdo_s``, the preset's 100 here where the paper runs 50), from the adapt stage's
``result.json`` timings. The paper measured
DA3 / VGGT / pi3 on an RTX PRO 6000 GPU on ETH3D; these are sg-tiny on this CPU.

Runtime (2 shared cores): the first run takes a few minutes (adapt and evaluate dominate), the
re-run seconds. ``--small``: 5 TTA iterations, 20,000 evaluation points.

Usage: ``python benchmarks/bench_pipeline.py [--small] [--iterations N]``. Prints tables and
writes ``benchmarks/results/bench_pipeline.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

PAPER_COMPLEXITY_MIN = {
    # model: (Init, FAN, GDO, Total) minutes, ETH3D per-scene mean, one RTX PRO 6000 (paper Tab. complexity)
    "VGGT": (0.30, 0.01, 2.98, 3.29),
    "pi3": (0.31, 0.02, 1.61, 1.93),
    "DA3-Giant": (0.26, 0.01, 1.37, 1.65),
    "DA3-Large": (0.26, 0.01, 0.98, 1.25),
    "DA3-Base": (0.26, 0.02, 0.39, 0.66),
    "DA3-Small": (0.26, 0.02, 0.21, 0.49),
}


def demo_config(
    work_dir: Path, *, iterations: int | None, num_sample_points: int | None, stages: Sequence[str] | None = None
) -> Any:
    """The demo's config with the benchmark's overrides (``stages``: a prefix of the pipeline, for tests)."""
    from selfgeom.demo import DemoConfig

    cfg = DemoConfig(work_dir=str(work_dir))
    changes: dict[str, Any] = {}
    if stages is not None:
        changes["stages"] = list(stages)
    if iterations is not None:
        changes["adapt"] = {"tta": {"optim": {"iterations": iterations}}}
    if num_sample_points is not None:
        changes["evaluate"] = {"num_sample_points": num_sample_points}
    return cfg.replace(**changes) if changes else cfg


def timed_demo(cfg: Any, *, quiet: bool) -> tuple[float, int, str]:
    """Wall seconds, exit code and captured console output of one ``run_demo``."""
    from selfgeom.demo import run_demo

    buf = io.StringIO()
    redirect = contextlib.redirect_stdout(buf) if quiet else contextlib.nullcontext()
    t0 = time.perf_counter()
    with redirect:
        rc = run_demo(cfg)
    return time.perf_counter() - t0, rc, buf.getvalue()


def complexity_split(stages: dict[str, Any], adapt_timings: dict[str, float]) -> dict[str, float]:
    """Init / FAN / GDO / Total seconds as the paper splits them (module docstring)."""

    def s(name: str) -> float:
        return float(stages.get(name, {}).get("seconds") or 0.0)

    init = s("match") + s("filter") + adapt_timings.get("init_s", 0.0)
    fan = s("select_views") + adapt_timings.get("fan_s", 0.0)
    gdo = adapt_timings.get("gdo_s", 0.0)
    return {"init_s": init, "fan_s": fan, "gdo_s": gdo, "total_s": init + fan + gdo}


def run(
    work: Path,
    *,
    iterations: int | None,
    num_sample_points: int | None,
    quiet: bool = True,
    stages: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Fresh demo run, cached re-run, per-stage times and the complexity split."""
    from selfgeom.artifacts.adapt import read_adapt_result
    from selfgeom.datasets.registry import load_synthetic
    from selfgeom.pipeline.scene import read_run_record
    from selfgeom.resources import sample_scene_dir

    if work.exists():
        shutil.rmtree(work)
    cfg = demo_config(work, iterations=iterations, num_sample_points=num_sample_points, stages=stages)
    first_s, rc1, _ = timed_demo(cfg, quiet=quiet)
    layout = cfg.run_config().layout()
    scene = load_synthetic(sample_scene_dir()).scene_id
    record = read_run_record(layout, scene) or {"stages": {}}
    first_stages = {k: {"state": v["state"], "seconds": v.get("seconds")} for k, v in record["stages"].items()}
    demo_metrics = C.scene_metrics(layout, scene) if layout.marker(scene, "evaluate").is_file() else None
    second_s, rc2, _ = timed_demo(cfg, quiet=quiet)
    record2 = read_run_record(layout, scene) or {"stages": {}}
    second_stages = {k: {"state": v["state"], "seconds": v.get("seconds")} for k, v in record2["stages"].items()}
    try:
        adapt = read_adapt_result(layout, scene)
        timings, iters = dict(adapt.timings), adapt.iterations
    except OSError:
        timings, iters = {}, None
    return {
        "scene": scene,
        "first_run_s": first_s,
        "second_run_s": second_s,
        "rerun_ratio": second_s / first_s if first_s else None,
        "exit_codes": [rc1, rc2],
        "stages_first": first_stages,
        "stages_second": second_stages,
        "all_skipped_on_rerun": all(v["state"] == "skipped" for v in second_stages.values()),
        "stage_sum_first_s": sum(float(v["seconds"] or 0.0) for v in first_stages.values()),
        "adapt_timings": timings,
        "adapt_iterations": iters,
        "complexity_s": complexity_split(first_stages, timings),
        "demo_metrics": demo_metrics,
    }


def stage_rows(res: Mapping[str, Any]) -> list[list[Any]]:
    """Per stage: first run's state and seconds, second run's state and seconds."""
    second = res["stages_second"]
    return [
        [k, v["state"], C.fmt(v["seconds"], 2), second.get(k, {}).get("state", "-"),
         C.fmt(second.get(k, {}).get("seconds"), 2)]  # fmt: skip
        for k, v in res["stages_first"].items()
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="5 TTA iterations, 20,000 evaluation points")
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--num-sample-points", type=int, default=None)
    parser.add_argument("--work", type=Path, default=C.CACHE / "pipeline_demo")
    parser.add_argument("--verbose", action="store_true", help="show the demo's own output")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    threads = C.pin_threads(1)
    iterations, points = args.iterations, args.num_sample_points
    if args.small:
        iterations, points = iterations or 5, points or 20_000
    res = run(args.work, iterations=iterations, num_sample_points=points, quiet=not args.verbose)
    rows = stage_rows(res)
    C.print_table(
        "bench_pipeline: demo per-stage seconds (first run | cached re-run)",
        ["stage", "state", "s", "re-run state", "re-run s"],
        rows,
    )
    print(
        f"demo wall: first {res['first_run_s']:.1f} s, cached re-run {res['second_run_s']:.1f} s "
        f"(ratio {res['rerun_ratio']:.3f}); all stages skipped on re-run: {res['all_skipped_on_rerun']}"
    )
    cx = res["complexity_s"]
    crow = [
        ["sg-tiny (this CPU, sample scene)", *(C.fmt(cx[k] / 60.0, 3) for k in ("init_s", "fan_s", "gdo_s", "total_s"))]
    ]
    crow += [[f"{m} (paper, RTX PRO 6000, ETH3D)", *(f"{x:.2f}" for x in v)] for m, v in PAPER_COMPLEXITY_MIN.items()]
    C.print_table("complexity split, minutes", ["model", "Init", "FAN", "GDO", "Total"], crow)
    result = {
        "benchmark": "bench_pipeline",
        "small": args.small,
        "seeds": {"sample_scene": "SyntheticSceneConfig preset demo (seed 2)", "tta_seed": 0},
        "config": {
            "demo_preset": "demo",
            "iterations": demo_config(
                args.work, iterations=iterations, num_sample_points=points
            ).adapt.tta.optim.iterations,
            "num_sample_points": demo_config(
                args.work, iterations=iterations, num_sample_points=points
            ).evaluate.num_sample_points,
            "torch_threads": threads,
        },
        "machine": C.machine_record(),
        "paper_complexity_min": {
            k: dict(zip(("init", "fan", "gdo", "total"), v, strict=True)) for k, v in PAPER_COMPLEXITY_MIN.items()
        },
        **res,
    }
    path = C.write_json("bench_pipeline", result, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
