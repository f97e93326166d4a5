"""Ablations of Self-Geometry on sg-tiny (the paper's GDO, filtering and FAN tables), next to the paper's values.

Scenes: the first ``--scenes`` (default 4, fewer than bench_quality's 10 to fit the CPU budget) of
the held-out synthetic suite of :mod:`bench_quality` (seeds 200100.., eval-indoor / eval-outdoor
alternating, 12 views at 256x192, 100,000 GT surface samples), cached under ``.cache/benchmarks``.

Protocol: the pipeline (:func:`selfgeom.pipeline.scene.run_scene`) with RunConfig preset ``demo``
and SIFT matches (:data:`_common.SYNTHETIC_MATCHER`) per variant, in one work dir per scene (a variant recomputes only the stages its keys change).
The TTA base is preset ``sg-tiny`` (see its documented deviations from ``paper``) with
``--iterations`` (default 10, the preset has 100: stated in the output) and the guard's hold-out
*off* (every usable pair trains, as the paper); ``predict.guard`` off (the guard would mask a
variant's effect). Each variant applies the overrides of the matching :class:`TTAConfig` ablation
preset on top (``no-mvc``, ``no-ec``, ``gd-none``, ``gd-mvc-preserving``, ``gd-bidirectional``,
``bin30``, ``bin45``, ``fixed-target``, ``dynamic-target``, ``order-asc``, ``order-desc``); the
FAN blocks sample one source view per SO(3) bin per iteration (:data:`FAN_VARIANTS`; the preset
shows every view every iteration, where bins and orders do not matter); ``bin30``/``bin45``/``fixed-target`` also set the select_views stage's
preset of that name (the target is chosen with the same bins / rule); the filtering variants set both the filter stage (``FilterStageConfig`` presets ``raw``/``ec``/``mvc``)
and the per-iteration re-filter (``FilterConfig`` presets of the same name); ``filter-verified``
adds the model-free verification (``FilterStageConfig`` preset ``verified``, beyond the paper, no
paper figure; the re-filter is the default's). The baseline is
evaluated once per scene; variants evaluate only their adapted predictions.

Filtering quality: precision / recall / F1 of the filter stage's ``keep`` (the first filtering
pass, under the baseline's predictions) on every match of the pairs with enough raw matches,
labelled against GT with :func:`selfgeom.matching.quality.label_scene_matches` (correct: the GT
reprojection of ``x_i`` is visible in ``j`` within 2 px of ``x_j``, occlusion test 3 %; matches
without GT depth are unknown and left out of precision). The re-filter inside TTA is not scored.

Noise floor: blocks ``noise`` / ``noise-fan`` run ``ours`` / ``fan-ours`` with TTA seeds 1 and 2
(:data:`SEEDS`; the LoRA initialisation and the FAN sampler change, nothing else); the spread of
their scores is the floor for the blocks that sample views the same way (:data:`NOISE_BLOCKS`): a
block whose variants all lie within it is marked "not distinguishable".

Metrics: AUC@1/3/30, F1 w/ p. and w/o p. (the paper's ablation columns) and depth AbsRel, mean
over scenes. "Ordering": per block, variants ranked by the mean of the five paper columns, ours
vs the paper's (VGGT on ETH3D); differences are listed, and a block whose scores all lie within
0.005 is marked "not distinguishable".

Runtime: the wall time is recorded in the JSON and RESULTS.md; ``--recon`` (F1: two TSDF fusions
per variant) costs minutes per variant on 2 cores; ``--small`` (2 scenes, 6 iterations, one variant
per block besides ours) is the quick check.

Usage: ``python benchmarks/bench_ablations.py [--small] [--scenes 4] [--iterations 10] [--recon]``.
Prints the tables and writes ``benchmarks/results/bench_ablations.json``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

PAPER_COLUMNS = (
    ("AUC@1", "pose/auc01"),
    ("AUC@3", "pose/auc03"),
    ("AUC@30", "pose/auc30"),
    ("F1 w/ p.", "recon_posed/fscore"),
    ("F1 w/o p.", "recon_unposed/fscore"),
)
"""The paper's ablation columns, in its order."""

PAPER_BASELINE = (0.03, 0.20, 0.76, 0.43, 0.52)
"""VGGT on ETH3D (paper Tables GDO / filtering / FAN, row "Baseline")."""

# (block, variant, paper label, TTA preset or None, filter preset or None, paper values or None)
VARIANTS: tuple[tuple[str, str, str, str | None, str | None, tuple[float, ...] | None], ...] = (
    ("losses", "ours", "MVC + EC (Ours)", None, None, (0.07, 0.27, 0.83, 0.47, 0.60)),
    ("losses", "no-mvc", "A: w/o L_mvc", "no-mvc", None, (0.04, 0.20, 0.74, 0.45, 0.49)),
    ("losses", "no-ec", "B: w/o L_ec", "no-ec", None, (0.05, 0.23, 0.82, 0.50, 0.59)),
    ("gd", "gd-none", "C: w/o GD", "gd-none", None, (0.05, 0.27, 0.82, 0.45, 0.59)),
    (
        "gd",
        "gd-mvc-preserving",
        "D: grad L_mvc disent. (MVC kept)",
        "gd-mvc-preserving",
        None,
        (0.06, 0.25, 0.78, 0.44, 0.52),
    ),
    ("gd", "ours", "E: grad L_ec disent. (Ours, EC kept)", None, None, (0.07, 0.27, 0.83, 0.47, 0.60)),
    ("gd", "gd-bidirectional", "F: bidirectional", "gd-bidirectional", None, (0.06, 0.26, 0.82, 0.46, 0.59)),
    ("filtering", "filter-raw", "A: raw", None, "raw", (0.01, 0.04, 0.37, 0.17, 0.17)),
    ("filtering", "filter-ec", "B: EC filter", None, "ec", (0.03, 0.14, 0.54, 0.31, 0.32)),
    ("filtering", "filter-mvc", "C: MVC filter", None, "mvc", (0.06, 0.24, 0.79, 0.46, 0.54)),
    ("filtering", "ours", "D: EC + MVC (Ours)", None, None, (0.07, 0.27, 0.83, 0.47, 0.60)),
    ("filtering", "filter-verified", "E: verified + EC + MVC (beyond the paper)", None, "verified", None),
    ("fan-bins", "fan-ours", "A: 15 deg (Ours)", None, None, (0.07, 0.27, 0.83, 0.47, 0.60)),
    ("fan-bins", "bin30", "B: 30 deg", "bin30", None, (0.04, 0.24, 0.83, 0.48, 0.62)),
    ("fan-bins", "bin45", "C: 45 deg", "bin45", None, (0.06, 0.24, 0.81, 0.46, 0.62)),
    ("fan-target", "fixed-target", "A: fixed t = 0", "fixed-target", None, (0.04, 0.22, 0.76, 0.41, 0.54)),
    ("fan-target", "fan-ours", "B: GRV (Ours)", None, None, (0.07, 0.27, 0.83, 0.47, 0.60)),
    ("fan-target", "dynamic-target", "C: dynamic GRV", "dynamic-target", None, (0.07, 0.26, 0.83, 0.46, 0.58)),
    ("fan-order", "fan-ours", "A: sequential (Ours)", None, None, (0.07, 0.27, 0.83, 0.47, 0.60)),
    ("fan-order", "order-asc", "B: asc. match count", "order-asc", None, (0.06, 0.26, 0.82, 0.47, 0.59)),
    ("fan-order", "order-desc", "C: desc. match count", "order-desc", None, (0.07, 0.26, 0.82, 0.45, 0.61)),
    ("noise", "ours", "TTA seed 0 (Ours)", None, None, None),
    ("noise", "ours-seed1", "TTA seed 1", None, None, None),
    ("noise", "ours-seed2", "TTA seed 2", None, None, None),
    ("noise-fan", "fan-ours", "TTA seed 0 (Ours, FAN)", None, None, None),
    ("noise-fan", "fan-ours-seed1", "TTA seed 1", None, None, None),
    ("noise-fan", "fan-ours-seed2", "TTA seed 2", None, None, None),
)
PAPER_FILTER_QUALITY = {
    "filter-raw": (0.39, 1.00, 0.73),
    "filter-ec": (0.56, 0.93, 0.74),
    "filter-mvc": (0.62, 0.93, 0.76),
    "ours": (0.63, 0.88, 0.75),
}
"""Paper's filtering table, Precision / Recall / F1 (its Raw F1 0.73 is as printed)."""
FAN_VARIANTS = frozenset(
    {"fan-ours", "bin30", "bin45", "fixed-target", "dynamic-target", "order-asc", "order-desc"}
    | {"fan-ours-seed1", "fan-ours-seed2"}
)
"""Variants of the FAN blocks: they sample one source view per SO(3) bin per iteration (the paper's
ANS), where the sg-tiny preset shows every view every iteration and bins and orders would not matter."""
SEEDS = {"ours-seed1": 1, "ours-seed2": 2, "fan-ours-seed1": 1, "fan-ours-seed2": 2}
"""The noise blocks' variants: ``ours`` / ``fan-ours`` with another TTA seed (LoRA's initial A, the
FAN sampler), every other variant seed 0."""
NOISE_BLOCKS = {"noise": ("losses", "gd", "filtering"), "noise-fan": ("fan-bins", "fan-target", "fan-order")}
"""Noise block -> the paper blocks whose variants it shares its sampling with: the score spread of
the same variant over seeds is the floor below which those blocks' orderings say nothing."""
TIE_TOL = 0.005
"""Score spread within a block below which its variants count as not distinguishable (with a noise
block run, the larger of this and its spread)."""
SMALL_VARIANTS = ("ours", "no-ec", "gd-none", "filter-raw", "fan-ours", "bin30", "fixed-target", "order-asc")


def variant_specs(names: Sequence[str] | None = None) -> dict[str, tuple[str | None, str | None]]:
    """Distinct variants (name -> (TTA preset, filter preset)), in table order."""
    out: dict[str, tuple[str | None, str | None]] = {}
    for _, name, _, tta, filt, _ in VARIANTS:
        if names is None or name in names:
            out.setdefault(name, (tta, filt))
    return out


def variant_config(
    base: Any,
    tta_preset: str | None,
    filter_preset: str | None,
    iterations: int,
    *,
    fan: bool = False,
    seed: int = 0,
) -> Any:
    """``base`` RunConfig with the sg-tiny TTA at ``iterations``, no hold-out, TTA ``seed``, plus the
    variant's overrides (``fan``: one source view per bin per iteration, :data:`FAN_VARIANTS`)."""
    from selfgeom.matching.filtering import FilterConfig
    from selfgeom.stages.filter import FilterStageConfig
    from selfgeom.stages.select_views import SelectViewsConfig
    from selfgeom.tta.config import TTAConfig

    tta = TTAConfig.preset("sg-tiny", optim={"iterations": iterations}, guard={"enabled": False}, seed=seed)
    if fan:
        tta = tta.replace(fan={"views_per_bin": 1})
    if tta_preset is not None:
        tta = tta.replace(**TTAConfig.PRESETS[tta_preset])
    changes: dict[str, Any] = {"predict": {"guard": False}}
    if tta_preset in SelectViewsConfig.PRESETS:  # the target view is chosen with the same FAN bins / rule
        changes["select_views"] = SelectViewsConfig.preset(tta_preset).to_dict()
    if filter_preset is not None:
        if filter_preset in FilterConfig.PRESETS:
            tta = tta.replace(filter=FilterConfig.preset(filter_preset).to_dict())
        changes["filter"] = FilterStageConfig.preset(filter_preset).to_dict()
    changes["adapt"] = {"tta": tta.to_dict()}
    return base.replace(**changes)


def filter_quality(layout: Any, scene: str, manifest: Any, *, threshold_px: float = 2.0) -> dict[str, float]:
    """Precision / recall / F1 of the filter stage's ``keep`` against GT labels (module docstring)."""
    import numpy as np
    import torch

    from selfgeom.artifacts.filter import read_filtered
    from selfgeom.artifacts.match import read_matches
    from selfgeom.matching.quality import label_scene_matches

    sm = read_matches(layout, scene)
    K = torch.tensor(np.array([v.gt.K for v in manifest.views]), dtype=torch.float64)
    T = torch.tensor(np.array([v.gt.cam_from_world for v in manifest.views]), dtype=torch.float64)
    D = torch.from_numpy(np.stack([np.load(manifest.resolve(v.gt.depth_path)) for v in manifest.views])).double()
    D = torch.where(D > 0, D, torch.full_like(D, float("nan")))
    hw = (int(D.shape[1]), int(D.shape[2]))
    labels = label_scene_matches(sm, K, T, D, hw, threshold_px=threshold_px, occlusion_rel_tol=0.03)
    offsets, off = {}, 0
    for k, p in enumerate(sm.pairs):
        if p.num_matches == 0:
            continue
        offsets[k] = off
        off += p.num_matches
    correct, known, keep = [], [], []
    for fp in read_filtered(layout, scene).pairs:
        s = slice(offsets[fp.pair], offsets[fp.pair] + fp.n_raw)
        correct.append(labels.correct[s].numpy())
        known.append(labels.known[s].numpy())
        keep.append(np.asarray(fp.keep, dtype=bool))
    c, kn, kp = (np.concatenate(x) if x else np.zeros(0, bool) for x in (correct, known, keep))
    kept_known = int((kp & kn).sum())
    tp = int((kp & c).sum())
    precision = tp / kept_known if kept_known else float("nan")
    recall = tp / int(c.sum()) if c.sum() else float("nan")
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else float("nan")
    return {
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "n_raw": int(kp.size),
        "n_kept": int(kp.sum()),
        "n_correct_raw": int(c.sum()),
        "n_known_kept": kept_known,
        "tp": tp,
    }


def pooled_filter_quality(per_scene: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Precision / recall / F1 pooled over scenes (sums of counts)."""
    tp = sum(q["tp"] for q in per_scene)
    known = sum(q["n_known_kept"] for q in per_scene)
    correct = sum(q["n_correct_raw"] for q in per_scene)
    p = tp / known if known else float("nan")
    r = tp / correct if correct else float("nan")
    return {
        "precision": p,
        "recall": r,
        "f1": 2 * p * r / (p + r) if p + r > 0 else float("nan"),
        "n_raw": sum(q["n_raw"] for q in per_scene),
        "n_kept": sum(q["n_kept"] for q in per_scene),
    }


def run_scene_variants(
    manifest: Any,
    work: Path,
    variants: Mapping[str, tuple[str | None, str | None]],
    iterations: int,
    num_sample_points: int,
    recon: bool = False,
) -> dict[str, Any]:
    """Every variant on one scene: metrics, adapt timings and (filter variants) match quality."""
    from selfgeom.artifacts.adapt import read_adapt_result, read_history
    from selfgeom.pipeline.config import RunConfig

    base = RunConfig.preset("demo").replace(
        work_dir=str(work / manifest.scene_id),
        matcher=C.SYNTHETIC_MATCHER,
        evaluate={"num_sample_points": num_sample_points, "modes": list(C.RECON_MODES if recon else C.FAST_MODES)},
    )
    stages = ("ingest", "baseline", "match", "filter", "select_views", "adapt", "predict", "evaluate")
    out: dict[str, Any] = {"scene": manifest.scene_id, "variants": {}}
    first = True
    for name, (tta_preset, filter_preset) in variants.items():
        cfg = variant_config(
            base, tta_preset, filter_preset, iterations, fan=name in FAN_VARIANTS, seed=SEEDS.get(name, 0)
        )
        sources = ["baseline", "predict"] if first else ["predict"]
        cfg = cfg.replace(evaluate={"sources": sources})
        run = C.run_pipeline(cfg, manifest, stages)
        layout = cfg.layout()
        rec: dict[str, Any] = {"stages": run["stages"], "wall_s": run["wall_s"], "ok": run["ok"]}
        if run["ok"]:
            metrics = C.scene_metrics(layout, manifest.scene_id)
            if first:
                out["baseline"] = metrics.get("baseline")
            rec["metrics"] = metrics.get("self-geometry")
            adapt = read_adapt_result(layout, manifest.scene_id)
            hist = read_history(layout, manifest.scene_id).to_pydict()
            cos = [c for c in hist["grad_cos"] if c is not None and math.isfinite(c)]
            rec["adapt"] = {
                "timings": adapt.timings,
                "best_iteration": adapt.best_iteration,
                "stop_reason": adapt.stop_reason,
                "target": adapt.target,
                "iterations": adapt.iterations,
                "skipped": sum(s is not None for s in hist["skipped"]),
                "grad_conflict_share": sum(c < 0 for c in cos) / len(cos) if cos else None,
            }
            if filter_preset is not None or name == "ours":
                rec["filter_quality"] = filter_quality(layout, manifest.scene_id, manifest)
        out["variants"][name] = rec
        first = False
    return out


def filter_quality_rows(quality: Mapping[str, Mapping[str, Any]]) -> list[list[Any]]:
    """Rows of the filtering table: variant, precision, recall, F1, kept, raw, the paper's figures."""
    return [
        [
            n,
            C.fmt(v["precision"]),
            C.fmt(v["recall"]),
            C.fmt(v["f1"]),
            v["n_kept"],
            v["n_raw"],
            " / ".join(f"{x:.2f}" for x in PAPER_FILTER_QUALITY.get(n, ())),
        ]
        for n, v in quality.items()
    ]


def _score(m: Mapping[str, float] | None) -> float:
    if not m:
        return float("nan")
    return C.mean(m.get(key) for _, key in PAPER_COLUMNS)


def summarise(scenes: Sequence[Mapping[str, Any]], variants: Sequence[str]) -> dict[str, Any]:
    """Mean metrics per variant, pooled filter quality, the per-block tables and ordering comparison."""
    means = {"baseline": C.mean_metrics(s.get("baseline") for s in scenes)}
    quality, conflict = {}, {}
    for name in variants:
        recs = [s["variants"].get(name, {}) for s in scenes]
        means[name] = C.mean_metrics(r.get("metrics") for r in recs)
        fq = [r["filter_quality"] for r in recs if r.get("filter_quality")]
        if fq:
            quality[name] = pooled_filter_quality(fq)
        conflict[name] = C.mean(r.get("adapt", {}).get("grad_conflict_share") for r in recs)
    blocks: dict[str, Any] = {}
    floors: dict[str, float] = {}
    for block in dict.fromkeys(v[0] for v in VARIANTS):
        rows = [v for v in VARIANTS if v[0] == block and v[1] in variants]
        if not rows:  # none of this block's variants was run (e.g. --small)
            continue
        ours_rank = sorted(rows, key=lambda v: -_score(means.get(v[1])))
        paper_rank = sorted((v for v in rows if v[5]), key=lambda v: -C.mean(v[5]))
        ours_order = [v[1] for v in ours_rank]
        scores = [x for x in (_score(means.get(v[1])) for v in rows) if math.isfinite(x)]
        spread = max(scores) - min(scores) if scores else float("nan")
        paper_order = [v[1] for v in paper_rank]
        blocks[block] = {
            "rows": [
                {
                    "variant": v[1],
                    "label": v[2],
                    "paper": list(v[5]) if v[5] else None,
                    "ours": {k: means.get(v[1], {}).get(key) for k, key in PAPER_COLUMNS},
                    "ours_abs_rel": means.get(v[1], {}).get("depth/abs_rel"),
                    "ours_abs_rel_med": means.get(v[1], {}).get("depth/abs_rel_median_scaled"),
                    "score_ours": _score(means.get(v[1])),
                    "score_paper": C.mean(v[5]) if v[5] else None,
                }
                for v in rows
            ],
            "order_ours": ours_order,
            "order_paper": paper_order,
            "noise": block in NOISE_BLOCKS,
            "same_best": bool(ours_order) and bool(paper_order) and ours_order[0] == paper_order[0],
            "same_order": [n for n in ours_order if n in paper_order] == paper_order,
            "score_spread": spread,
        }
        if block in NOISE_BLOCKS and len(scores) > 1:
            floors.update(dict.fromkeys(NOISE_BLOCKS[block], spread))
    for block, b in blocks.items():
        b["noise_floor"] = floors.get(block)
        b["distinguishable"] = b["score_spread"] > max(TIE_TOL, floors.get(block, 0.0))
    return {"means": means, "filter_quality": quality, "grad_conflict_share": conflict, "blocks": blocks}


def tie_line(block: Mapping[str, Any]) -> str:
    """What a block's spread was compared with: its noise floor (the same variant over TTA seeds) or :data:`TIE_TOL`."""
    floor = block.get("noise_floor")
    return f"the noise floor {floor:.4f}" if floor is not None and floor > TIE_TOL else f"{TIE_TOL}"


def print_summary(summary: Mapping[str, Any], iterations: int, n_scenes: int) -> None:
    base = summary["means"]["baseline"]
    headers = ["variant", *[f"{k} ours (paper)" for k, _ in PAPER_COLUMNS], "AbsRel", "AbsRel med.", "score"]
    for block, b in summary["blocks"].items():
        rows = [
            [
                "baseline",
                *[f"{C.fmt(base.get(key))} ({p:.2f})" for (_, key), p in zip(PAPER_COLUMNS, PAPER_BASELINE)],
                C.fmt(base.get("depth/abs_rel")),
                C.fmt(base.get("depth/abs_rel_median_scaled")),
                C.fmt(_score(base)),
            ]
        ]
        for r in b["rows"]:
            paper = r["paper"] or [None] * len(PAPER_COLUMNS)
            rows.append(
                [
                    r["label"],
                    *[f"{C.fmt(r['ours'][k])} ({C.fmt(p, 2)})" for (k, _), p in zip(PAPER_COLUMNS, paper)],
                    C.fmt(r["ours_abs_rel"]),
                    C.fmt(r["ours_abs_rel_med"]),
                    C.fmt(r["score_ours"]),
                ]
            )
        C.print_table(f"ablation {block} ({n_scenes} scenes, {iterations} TTA iterations)", headers, rows)
        if b["noise"]:
            print(f"  noise floor (score spread over TTA seeds): {b['score_spread']:.4f}")
        elif not b["same_order"]:
            print(f"  ordering differs: ours {' > '.join(b['order_ours'])}; paper {' > '.join(b['order_paper'])}")
            if not b["distinguishable"]:
                print(
                    f"  (all scores within {b['score_spread']:.4f} < {tie_line(b)}: not distinguishable on these scenes)"
                )
    q = summary["filter_quality"]
    if q:
        rows = filter_quality_rows(q)
        C.print_table(
            "filter quality of kept matches vs GT (pooled)",
            ["variant", "P", "R", "F1", "kept", "raw", "paper P / R / F1"],
            rows,
        )


def main(argv: list[str] | None = None) -> int:
    parser = C.suite_parser(__doc__, "2 scenes, 6 iterations, one variant per block", views=12, work="ablations")
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--recon", action="store_true", help="also F1 (TSDF fusion: minutes per variant on 2 cores)")
    args = parser.parse_args(argv)
    threads = C.pin_threads(1)
    n_scenes, iterations, names = args.scenes, args.iterations, None
    if args.small:
        n_scenes, iterations, names = 2, 6, SMALL_VARIANTS
    variants = variant_specs(names)
    specs = C.synthetic_suite(n_scenes, n_views=args.views)
    t0 = time.perf_counter()
    scenes = []
    for spec in specs:
        res = run_scene_variants(
            C.synthetic_manifest(spec), args.work, variants, iterations, args.num_sample_points, recon=args.recon
        )
        res["spec"] = dict(spec)
        scenes.append(res)
    summary = summarise(scenes, list(variants))
    wall = time.perf_counter() - t0
    print_summary(summary, iterations, len(scenes))
    from selfgeom.tta.config import TTAConfig

    head = {
        **C.suite_head(
            "bench_ablations",
            args.small,
            specs,
            tta_base="sg-tiny",
            iterations=iterations,
            preset_iterations=TTAConfig.preset("sg-tiny").optim.iterations,
            holdout=False,
            predict_guard=False,
            views=args.views,
            num_sample_points=args.num_sample_points,
            torch_threads=threads,
            eval_modes=list(C.RECON_MODES if args.recon else C.FAST_MODES),
            variants={k: {"tta_preset": t, "filter_preset": f} for k, (t, f) in variants.items()},
        ),
        "paper_reference": "VGGT on ETH3D (paper ablation tables)",
        "paper_columns": [k for k, _ in PAPER_COLUMNS],
        "paper_baseline": list(PAPER_BASELINE),
    }
    return C.write_result("bench_ablations", head, {"scenes": scenes, "summary": summary}, wall_s=wall, out=args.out)


if __name__ == "__main__":
    sys.exit(main())
