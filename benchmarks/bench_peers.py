"""Peer TTA methods in the same harness (the paper's comparison rows): sg-tiny baseline,
+TCO (GT-free), +Free-Geometry and +Self-Geometry, on the held-out synthetic suite of
:mod:`bench_quality`.

Scenes: the first ``--scenes`` (default 4) specs of :func:`_common.synthetic_suite` (seeds 200100..,
eval-indoor / eval-outdoor alternating, orbit / walk in turn, ``--views`` 10 views at 256x192;
sg-tiny sees 128x96), cached under ``.cache/benchmarks/scenes``.

Protocol, per scene: the pipeline (:func:`selfgeom.pipeline.scene.run_scene`, plain engine) with
RunConfig preset ``demo`` with SIFT matches (:data:`_common.SYNTHETIC_MATCHER`); ingest, baseline, match, filter and select_views once, then per method
adapt -> predict (guard off: the model as trained) -> evaluate (pose, Sim(3), depth; no TSDF
fusion). Each method runs its own preset (:data:`selfgeom.tta.config.TTAConfig.PRESETS`):

- ``sg-tiny``: Self-Geometry with the documented sg-tiny deviations (LoRA r 16, lr 3e-3), 50 iterations;
- ``tco``: TCO's GT-free variant (the frozen model's own predictions as priors, our depth-warp
  photometric term in place of its 2DGS rendering; LoRA r 4 on qkv/proj/fc1/fc2, Adam 5e-4, 40 steps);
- ``free-geometry``: a frozen full-view teacher and a LoRA student on a masked subset (LoRA r 32
  on QKV + proj, AdamW 1e-4, 16 iterations).

All three share the loop's best-state rule (the peers' public code keeps the final state). torch
runs on 1 thread. Runtime: about 2-4 min per scene on 2 shared cores.

Usage: ``python benchmarks/bench_peers.py [--small] [--scenes 4]``. Prints the table and writes
``benchmarks/results/bench_peers.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

METHODS = {"self-geometry": "sg-tiny", "tco": "tco", "free-geometry": "free-geometry"}
"""Row name -> TTA preset."""
SMALL_METHODS = {"self-geometry": "smoke", "tco": "tco-smoke", "free-geometry": "free-geometry-smoke"}
PREP_STAGES = ("ingest", "baseline", "match", "filter", "select_views")


def method_config(base: Any, preset: str) -> Any:
    """``base`` with the adapt stage on TTA preset ``preset`` and the guard off."""
    from selfgeom.tta.config import TTAConfig

    tta = TTAConfig.preset(preset, guard={"enabled": False})
    return base.replace(adapt={"tta": tta.to_dict()}, predict={"guard": False}, evaluate={"sources": ["predict"]})


def run_scene_methods(manifest: Any, work: Path, methods: dict[str, str], num_sample_points: int) -> dict[str, Any]:
    """Baseline and every method on one scene: metrics, stage states and adapt seconds."""
    from selfgeom.pipeline.config import RunConfig

    base = RunConfig.preset("demo").replace(
        work_dir=str(work / manifest.scene_id),
        matcher=C.SYNTHETIC_MATCHER,
        evaluate={"num_sample_points": num_sample_points, "modes": list(C.FAST_MODES), "sources": ["baseline"]},
    )
    scene = manifest.scene_id
    prep = C.run_pipeline(base, manifest, (*PREP_STAGES, "evaluate"))
    out: dict[str, Any] = {"scene": scene, "prep": prep["stages"], "methods": {}}
    out["baseline"] = C.scene_metrics(base.layout(), scene).get("baseline") if prep["ok"] else None
    for name, preset in methods.items():
        cfg = method_config(base, preset)
        run = C.run_pipeline(cfg, manifest, ("adapt", "predict", "evaluate"))
        rec: dict[str, Any] = {"preset": preset, "stages": run["stages"], "ok": run["ok"]}
        rec["adapt_s"] = run["stages"].get("adapt", {}).get("seconds")
        rec["metrics"] = C.scene_metrics(cfg.layout(), scene).get("self-geometry") if run["ok"] else None
        out["methods"][name] = rec
    return out


def summarise(scenes: list[dict[str, Any]], methods: list[str]) -> dict[str, Any]:
    means = {"baseline": C.mean_metrics(s["baseline"] for s in scenes)}
    times: dict[str, float] = {}
    for name in methods:
        means[name] = C.mean_metrics(s["methods"][name]["metrics"] for s in scenes)
        times[name] = C.mean(s["methods"][name]["adapt_s"] for s in scenes)
    return {"means": means, "adapt_s": times, "n_scenes": len(scenes)}


def table_rows(summary: dict[str, Any], methods: list[str]) -> list[list[str]]:
    base = summary["means"]["baseline"]
    rows = [["sg-tiny (baseline)", *C.metric_cells(base), "-"]]
    labels = {"self-geometry": "+Self-Geometry", "tco": "+TCO (GT-free)", "free-geometry": "+Free-Geometry"}
    for name in methods:
        rows.append([labels[name], *C.metric_cells(summary["means"][name], base), C.fmt(summary["adapt_s"][name], 1)])
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = C.suite_parser(__doc__, "1 scene, the methods' smoke presets", views=10, work="peers")
    args = parser.parse_args(argv)
    threads = C.pin_threads(1)
    n_scenes, methods = (1, SMALL_METHODS) if args.small else (args.scenes, METHODS)
    specs = C.synthetic_suite(n_scenes, n_views=args.views)
    t0 = time.perf_counter()
    scenes = []
    for spec in specs:
        res = run_scene_methods(C.synthetic_manifest(spec), args.work, dict(methods), args.num_sample_points)
        res["spec"] = dict(spec)
        scenes.append(res)
    summary = summarise(scenes, list(methods))
    headers = ["Method", *(label for label, *_ in C.METRIC_COLUMNS), "adapt s"]
    C.print_table(
        f"Peers on {len(scenes)} held-out synthetic scenes (mean)", headers, table_rows(summary, list(methods))
    )
    head = {
        "benchmark": "bench_peers",
        "small": args.small,
        "seeds": {"scenes": [s["seed"] for s in specs]},
        "config": {
            "views": args.views,
            "presets": dict(methods),
            "num_sample_points": args.num_sample_points,
            "torch_threads": threads,
            "guard": False,
        },
    }
    data = {"scenes": scenes, "summary": summary}
    return C.write_result("bench_peers", head, data, wall_s=time.perf_counter() - t0, out=args.out)


if __name__ == "__main__":
    sys.exit(main())
