"""The demo scene's Self-Geometry outcome over TTA seeds, per matcher (SIFT vs ALIKED + LightGlue).

Why: an adaptation's trajectory is chaotic in the last bits of its floats (another TTA seed, torch
thread count or CPU lands on another state), so one run per matcher says little about which
pseudo-correspondences the demo should adapt on. This runs the demo's run config (RunConfig preset
``demo``: sg-tiny, TTA preset ``sg-tiny`` with the demo's guard split, COLMAP ``small-images``) on the
shipped sample scene (``data/sample_scene``: 12 views, 192x144, exact GT) once per TTA seed (the LoRA initialisation and
the guard's hold-out split change, nothing else) and matcher (:data:`MATCHERS`), in one work dir per
matcher, so the match, filter and baseline stages run once.

Per seed: every stage but export with ``predict.guard`` off (row *+SG*: the adapted model), then
``predict`` and ``evaluate`` with the guard on (kept or not, the signal that decided; row *+SG +
guard*), then the export stage of the guarded predictions and of the baseline's (rows *exported*:
the COLMAP model the demo writes, and the same bundle adjustment from the frozen model's cameras).
Metrics: DA3-protocol pose AUC@3 / AUC@30 and depth AbsRel against the scene's GT.
Summary per matcher: the mean, minimum and maximum of +SG's AUC@30, the seeds the guard kept, the
seeds whose guarded AUC@30 is at least 1.1x the baseline's (the demo's target), the guarded mean,
and the exported models' AUC@30.

Runtime (one torch thread, 2 shared cores): about 4-5 min per seed and matcher (the adaptation's
100 iterations), plus the match stage once per matcher (SIFT seconds, ALIKED + LightGlue about a
minute). ``--small``: SIFT only, seed 0, 2 TTA iterations.

Usage: ``python benchmarks/bench_demo_matchers.py [--small] [--seeds 0 1 2 3] [--matchers sift
aliked-lightglue] [--threads 1]``. Prints the tables and writes
``benchmarks/results/bench_demo_matchers.json``. ``--merge A.json B.json`` combines runs of one
matcher each (one process per core) into one record.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

MATCHERS: dict[str, dict[str, Any]] = {
    "sift": dict(C.SYNTHETIC_MATCHER),
    "aliked-lightglue": dict(C.ALIKED_SMALL_RENDERS),
}
"""Matcher name -> MatcherConfig fields set over the demo preset's."""
GAIN = 1.1
"""A seed meets the demo's target when its guarded AUC@30 is at least this multiple of the baseline's."""


def seed_config(work_dir: Path, matcher: Mapping[str, Any], seed: int, iterations: int | None) -> Any:
    """The demo RunConfig (its TTA settings, guard split included) with ``matcher``, TTA ``seed`` (and
    ``iterations``), pose and depth evaluation."""
    from selfgeom.pipeline.config import RunConfig

    demo = RunConfig.preset("demo")
    changes: dict[str, Any] = {"seed": seed} | ({} if iterations is None else {"optim": {"iterations": iterations}})
    return demo.replace(
        work_dir=str(work_dir),
        matcher=dict(matcher),
        adapt={"tta": demo.adapt.tta.replace(**changes).to_dict()},
        evaluate={"modes": list(C.FAST_MODES)},
    )


def run_seed(config: Any, manifest: Any) -> dict[str, Any]:
    """One seed: the unguarded and the guarded pass on the sample scene; metrics and the guard's decision."""
    from selfgeom.pipeline.stages import STAGE_ORDER

    scene, layout = manifest.scene_id, config.layout()
    t0 = time.perf_counter()
    run1 = C.run_pipeline(config.replace(predict={"guard": False}), manifest, [s for s in STAGE_ORDER if s != "export"])
    raw = C.evaluated_metrics(run1, layout, scene)
    run2 = C.run_pipeline(
        config.replace(predict={"guard": True}, evaluate={"sources": ["predict"]}), manifest, ("predict", "evaluate")
    )
    guarded = C.evaluated_metrics(run2, layout, scene).get("self-geometry")
    exported, export_runs, _ = C.export_metrics(config.replace(predict={"guard": True}), manifest)
    guard_path = layout.guard(scene)
    guard = json.loads(guard_path.read_text(encoding="utf-8")) if guard_path.is_file() else {}

    def pick(metrics: Mapping[str, float] | None) -> dict[str, float | None] | None:
        return None if not metrics else {k: metrics.get(k) for k in ("pose/auc03", "pose/auc30", "depth/abs_rel")}

    return {
        "seed": config.adapt.tta.seed,
        "baseline": pick(raw.get("baseline")),
        "self-geometry": pick(raw.get("self-geometry")),
        "self-geometry+guard": pick(guarded),
        **{row: pick(m) for row, m in exported.items()},
        "kept": guard.get("accepted"),
        "signal": guard.get("signal"),
        "reason": guard.get("reason"),
        "adapt_s": C.stage_compute_s(layout, scene, "adapt"),
        "match_s": C.stage_compute_s(layout, scene, "match"),
        "failed": sorted(
            {n for r in (run1, run2, *export_runs.values()) for n, s in r["stages"].items() if s["state"] == "failed"}
        ),
        "wall_s": time.perf_counter() - t0,
    }


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per matcher: +SG AUC@30 mean / min / max, seeds kept, seeds meeting :data:`GAIN`, guarded means."""
    ok = [r for r in rows if r["baseline"] and r["self-geometry"] and r["self-geometry+guard"]]
    if not ok:
        return {"seeds": 0}
    base = ok[0]["baseline"]["pose/auc30"]
    raw = [r["self-geometry"]["pose/auc30"] for r in ok]
    guarded = [r["self-geometry+guard"]["pose/auc30"] for r in ok]
    return {
        "seeds": len(ok),
        "baseline_auc30": base,
        "baseline_abs_rel": ok[0]["baseline"]["depth/abs_rel"],
        "raw_auc30_mean": C.mean(raw),
        "raw_auc30_min": min(raw),
        "raw_auc30_max": max(raw),
        "raw_abs_rel_mean": C.mean(r["self-geometry"]["depth/abs_rel"] for r in ok),
        "kept": sum(bool(r["kept"]) for r in ok),
        "meets_target": sum(g >= GAIN * base for g in guarded),
        "guarded_auc30_mean": C.mean(guarded),
        "guarded_auc30_min": min(guarded),
        **{
            f"{row}_auc30_{stat}": f(v) if (v := [r[row]["pose/auc30"] for r in ok if r.get(row)]) else None
            for row in C.EXPORT_ROWS
            for stat, f in (("mean", C.mean), ("min", min), ("max", max))
        },
    }


def summary_rows(summary: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    """matcher, seeds, baseline, +SG mean (min-max), kept, >= target, +SG + guard mean (min), AbsRel."""
    rows = []
    for name, s in summary.items():
        if not s.get("seeds"):
            rows.append([name, "0", *["-"] * (len(SUMMARY_HEADERS) - 2)])
            continue
        base = s["baseline_auc30"]
        rows.append(
            [
                name,
                str(s["seeds"]),
                C.fmt(base),
                f"{C.fmt_delta(s['raw_auc30_mean'], base)} ({C.fmt(s['raw_auc30_min'])}-{C.fmt(s['raw_auc30_max'])})",
                f"{s['kept']} of {s['seeds']}",
                f"{s['meets_target']} of {s['seeds']}",
                f"{C.fmt_delta(s['guarded_auc30_mean'], base)} (min {C.fmt(s['guarded_auc30_min'])})",
                f"{C.fmt(s['baseline_abs_rel'])} -> {C.fmt(s['raw_abs_rel_mean'])}",
                *(
                    "-"
                    if s.get(f"{row}_auc30_mean") is None
                    else f"{C.fmt(s[f'{row}_auc30_mean'])} ({C.fmt(s[f'{row}_auc30_min'])}-{C.fmt(s[f'{row}_auc30_max'])})"
                    for row in ("export", "export-baseline")
                ),
            ]
        )
    return rows


SUMMARY_HEADERS = [
    "matcher",
    "seeds",
    "baseline AUC@30",
    "+SG AUC@30 mean (min-max)",
    "kept by the guard",
    f">= {GAIN}x baseline after the guard",
    "+SG + guard AUC@30 mean",
    "AbsRel baseline -> +SG mean",
    "exported (BA) AUC@30 mean (min-max)",
    "exported from the baseline's cameras",
]


def seed_rows(per_matcher: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[list[str]]:
    """seed, then per matcher: +SG AUC@30 and the guard's verdict (kept / dropped, its signal)."""
    seeds = sorted({r["seed"] for rows in per_matcher.values() for r in rows})
    out = []
    for seed in seeds:
        cells = [str(seed)]
        for rows in per_matcher.values():
            r = next((r for r in rows if r["seed"] == seed), None)
            if r is None or not r["self-geometry"]:
                cells.append("-")
                continue
            verdict = "kept" if r["kept"] else "dropped"
            cells.append(f"{C.fmt(r['self-geometry']['pose/auc30'])} ({verdict}, {r['signal']})")
        out.append(cells)
    return out


def merge(paths: Sequence[Path], out: Path | None) -> int:
    """One record of several runs' matchers (e.g. one process per matcher on two cores): their rows,
    a summary recomputed from them, the first run's head and machine; the runs must share seeds and commit."""
    records = [json.loads(Path(p).read_text(encoding="utf-8")) for p in paths]
    first = records[0]
    commits = {r["machine"]["git"]["commit"] for r in records}
    if len(commits) != 1 or any(r["seeds"] != first["seeds"] for r in records):
        raise SystemExit(f"bench_demo_matchers --merge: runs of other commits or seeds ({sorted(commits)})")
    per_matcher = {k: v for r in records for k, v in r["per_matcher"].items()}
    head = {k: first[k] for k in ("benchmark", "small", "seeds")}
    head["config"] = {
        **first["config"],
        "matchers": {k: v for r in records for k, v in r["config"]["matchers"].items()},
    }
    head["merged_from"] = [{"file": Path(p).name, "wall_s": r["wall_s"]} for p, r in zip(paths, records)]
    summary = {name: summarise(rows) for name, rows in per_matcher.items()}
    path = C.write_json(
        "bench_demo_matchers",
        {
            **head,
            "wall_s": max(r["wall_s"] for r in records),
            "machine": first["machine"],
            "per_matcher": per_matcher,
            "summary": summary,
        },
        out,
    )
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="SIFT only, seed 0, 2 TTA iterations")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--matchers", nargs="+", choices=sorted(MATCHERS), default=list(MATCHERS))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=None, help="TTA iterations (default: the preset's)")
    parser.add_argument("--work", type=Path, default=C.CACHE / "demo_matchers")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--merge", type=Path, nargs="+", default=None, help="combine these records (one matcher each, same commit)"
    )
    args = parser.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out)
    seeds, matchers, iterations = args.seeds, args.matchers, args.iterations
    if args.small:
        seeds, matchers, iterations = [0], ["sift"], 2
    threads = C.pin_threads(args.threads)
    from selfgeom.datasets.registry import load_synthetic
    from selfgeom.resources import sample_scene_dir

    manifest = load_synthetic(sample_scene_dir())
    t0 = time.perf_counter()
    per_matcher: dict[str, list[dict[str, Any]]] = {}
    for name in matchers:
        per_matcher[name] = [
            run_seed(seed_config(args.work / name, MATCHERS[name], seed, iterations), manifest) for seed in seeds
        ]
    summary = {name: summarise(rows) for name, rows in per_matcher.items()}
    wall = time.perf_counter() - t0
    C.print_table("bench_demo_matchers: the demo scene over TTA seeds", SUMMARY_HEADERS, summary_rows(summary))
    C.print_table("per seed: +SG AUC@30 (the guard's verdict)", ["seed", *matchers], seed_rows(per_matcher))
    from selfgeom.pipeline.config import RunConfig

    demo_tta = RunConfig.preset("demo").adapt.tta
    head = {
        "benchmark": "bench_demo_matchers",
        "small": args.small,
        "seeds": seeds,
        "config": {
            "run_config_preset": "demo",
            "scene": manifest.scene_id,
            "matchers": {n: MATCHERS[n] for n in matchers},
            "iterations": iterations or demo_tta.optim.iterations,
            "guard": demo_tta.guard.to_dict(),
            "torch_threads": threads,
            "gain_target": GAIN,
        },
    }
    return C.write_result(
        "bench_demo_matchers", head, {"per_matcher": per_matcher, "summary": summary}, wall_s=wall, out=args.out
    )


if __name__ == "__main__":
    sys.exit(main())
