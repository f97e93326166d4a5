"""Write ``benchmarks/RESULTS.md`` (generated, dated) from the JSON files in ``benchmarks/results/``.

Every table of bench_quality, bench_ablations, bench_tta_cost, bench_pipeline and bench_gpu_adapt
(a missing file is listed as not run), the real-scene matching table (bench_matching's real suite)
and the long-capture run (bench_pairs) when their files exist, short summaries of the older benchmarks (bench_synthetic,
bench_matching, bench_filtering), the machine and versions of each file, and a "where we differ
from the paper" section computed from the numbers.

Usage: ``python benchmarks/make_results.py [--results DIR] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C
import bench_gpu_adapt
import bench_quality
import bench_vfm_cpu

# Paper (DA3-Small rows of the main tables, "Mean" column): the change of Self-Geometry vs the baseline.
PAPER_DA3S_MEAN_DELTA = {"AUC@3": 15.6, "AUC@30": 2.6, "F1 w/o p.": 13.9, "F1 w/ p.": 2.7}


def _load(results: Path) -> dict[str, dict[str, Any]]:
    out = {}
    for path in sorted(results.glob("*.json")):
        try:
            out[path.stem] = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            continue
    return out


def _threads(n: Any) -> str:
    return f"{n} thread" + ("" if n in (1, "?") else "s")


def _machine_line(d: Mapping[str, Any]) -> str:
    m = d.get("machine") or d.get("env") or {}
    pk = m.get("packages") or {}
    parts = [
        f"date {m.get('date_utc', '?')}",
        f"{m.get('cpu_model') or m.get('processor') or m.get('machine', '?')}",
        f"{m.get('cpu_count', '?')} cores",
        f"load {', '.join(f'{x:.1f}' for x in m['load_average_1_5_15'])}" if m.get("load_average_1_5_15") else None,
        f"torch {pk.get('torch') or m.get('torch', '?')} ({_threads(m.get('torch_threads', '?'))})",
        f"python {m.get('python', '?')}",
        f"git {str((m.get('git') or {}).get('commit') or m.get('git_head') or '?')[:10]}",
    ]
    return "; ".join(p for p in parts if p)


def _weights_digest(d: Mapping[str, Any]) -> str | None:
    """The sg-tiny weights a result was measured with: recorded, or (older results) those of the
    recorded commit."""
    m = d.get("machine") or {}
    if m.get("sg_tiny_weights_sha256"):
        return str(m["sg_tiny_weights_sha256"])
    commit = (m.get("git") or {}).get("commit")
    if not commit:
        return None
    try:
        blob = subprocess.run(
            ["git", "show", f"{commit}:{C.SG_TINY_WEIGHTS.relative_to(C.REPO).as_posix()}"],
            cwd=C.REPO,
            capture_output=True,
            timeout=30,
            check=False,  # a commit without the file is answered below
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return hashlib.sha256(blob.stdout).hexdigest() if blob.returncode == 0 else None


def stale_note(d: Mapping[str, Any], shipped: str | None) -> list[str]:
    """A warning when a result was measured with other sg-tiny weights than the shipped ones."""
    digest = _weights_digest(d)
    if shipped is None or digest is None or digest == shipped:
        return []
    return [
        (
            f"**Stale:** measured with other sg-tiny weights (sha256 `{digest[:12]}`) than the shipped ones "
            f"(`{shipped[:12]}`); rerun this benchmark for the current model."
        ),
        "",
    ]


def _versions(data: Mapping[str, Mapping[str, Any]]) -> str:
    for name in ("bench_quality", "bench_ablations", "bench_tta_cost", "bench_pipeline"):
        pk = (data.get(name, {}).get("machine") or {}).get("packages")
        if pk:
            return ", ".join(f"{k} {v}" for k, v in pk.items() if v)
    return "unknown"


def _cells(metrics: Mapping[str, float] | None, base: Mapping[str, float] | None) -> list[str]:
    return C.metric_cells(metrics, base)


HEADERS_Q = ["method", "scenes", *[c[0] for c in C.METRIC_COLUMNS], "time/scene s"]
ROW_LABELS = bench_quality.ROW_LABELS


def quality_section(d: Mapping[str, Any]) -> list[str]:
    cfg = d["config"]
    out = [
        "## Quality (bench_quality)",
        "",
        (
            f"Machine: {_machine_line(d)}. Wall {d['wall_s'] / 60:.1f} min (stages whose keys were current are "
            "reused; the time columns are each stage's compute time from its marker). Seeds "
            f"{d['seeds']}; {cfg['views']} views "
            f"at {cfg['synthetic_hw']} (HxW), TTA preset {cfg['tta_preset']} with {cfg['iterations']} iterations, "
            f"evaluation modes {cfg.get('eval_modes')}, {cfg['num_sample_points']:,} sampled points; real scenes "
            f"with the default matcher at image scale {cfg['real_image_scale']}. Change vs the baseline in "
            f"parentheses; {_bound_sentence(d)}"
            + "".join(
                f" The {', '.join(m['suites'])} suite(s) come from the run `{m['command']}` (wall {m['wall_s'] / 60:.1f} "
                "min, same commit and machine)."
                for m in d.get("merged_from", ())
            )
        ),
        "",
    ]
    da3 = d.get("da3_small_timing")
    for name, suite in d["suites"].items():
        s = suite["summary"]
        base = s["baseline"]["metrics"]
        rows = []
        for key in ROW_LABELS:
            r = s.get(key)  # records from before a row existed lack it
            if r and r["n_scenes"]:
                rows.append(
                    [
                        ROW_LABELS[key],
                        r["n_scenes"],
                        *_cells(r["metrics"], None if key in bench_quality.ABSOLUTE_ROWS else base),
                        C.fmt(r["time_s"], 1),
                    ]
                )
        if da3 and "error" in da3 and name == "synthetic":
            out_err = f"DA3-small timing row failed: {da3['error']}"
            rows.append([out_err, "-", *["-"] * len(C.METRIC_COLUMNS), "-"])
        elif da3 and name == "synthetic":
            rows.append(
                [
                    (
                        f"DA3-small, random weights (timing only: {da3['measured_iterations']} iterations "
                        f"measured, 50 extrapolated, {da3['views']} views at {da3['input_hw']})"
                    ),
                    1,
                    *["-"] * len(C.METRIC_COLUMNS),
                    C.fmt(da3["extrapolated_total_s"], 1),
                ]
            )
        out += [f"### {name} ({len(suite['scenes'])} scenes)", "", C.markdown_table(HEADERS_Q, rows), ""]
        out.append(
            f"No-regression guard: kept the adapted model on {s['guard_accepted']} of {s['guard_checked']} "
            "scenes it checked (else the baseline's predictions are the output); its signal in this run: "
            f"{_guard_signal(suite['scenes'])}."
        )
        out.append("")
        out += [bench_quality.guard_vs_gt_line(bench_quality.guard_vs_gt(suite["scenes"])) + ".", ""]
        out += other_guard_lines(suite["scenes"])
        out += acceptance_lines(s, suite["scenes"])
        out += bound_vs_tta_lines(suite["scenes"])
        out += export_lines(suite["scenes"])
        per = []
        for sc in suite["scenes"]:
            m = sc["metrics"]
            b, a = m.get("baseline") or {}, m.get("self-geometry") or {}
            g = sc.get("guard") or {}
            per.append(
                [
                    sc["scene"],
                    sc["views"],
                    C.fmt(b.get("pose/auc30")),
                    C.fmt(a.get("pose/auc30")),
                    C.fmt(b.get("depth/abs_rel")),
                    C.fmt(a.get("depth/abs_rel")),
                    g.get("source", "-"),
                    (sc.get("adapt") or {}).get("best_iteration"),
                    str((sc.get("adapt") or {}).get("stop_reason") or "-")[:60],
                    ", ".join(sc.get("failed") or []) or "-",
                ]
            )
        out += [
            C.markdown_table(
                [
                    "scene",
                    "views",
                    "AUC@30 base",
                    "AUC@30 SG",
                    "AbsRel base",
                    "AbsRel SG",
                    "guard output",
                    "best it.",
                    "TTA stop reason",
                    "failed stages",
                ],
                per,
            ),
            "",
        ]
    return out


def bound_vs_tta_lines(scenes: Sequence[Mapping[str, Any]], key: str = "pose/auc30") -> list[str]:
    """Per scene, where the free-parameter bound lies above or below +Self-Geometry (unguarded) in ``key``."""
    above, below = [], []
    for sc in scenes:
        m = sc["metrics"]
        bound, tta = (m.get("free-bound") or {}).get(key), (m.get("self-geometry") or {}).get(key)
        if bound is None or tta is None or C.fmt(bound) == C.fmt(tta):  # equal at the printed precision
            continue
        (above if bound > tta else below).append(f"{sc['scene']} {C.fmt(bound)} vs {C.fmt(tta)}")
    if not above and not below:
        return []

    def side(names: list[str]) -> str:
        return f"{len(names)} ({'; '.join(names)})" if names else "0"

    return [
        (
            f"Free-parameter bound vs +Self-Geometry (unguarded), {key} per scene: the bound is above on {side(above)}, "
            f"below on {side(below)}."
        ),
        "",
    ]


def export_lines(scenes: Sequence[Mapping[str, Any]], key: str = "pose/auc30") -> list[str]:
    """What the TTA adds to the exported COLMAP model: per scene, the export of the guard's kept cameras
    against the same bundle adjustment from the baseline's, and both against the model's own cameras."""
    rows = [
        (
            sc["scene"],
            *(((sc["metrics"].get(r) or {}).get(key)) for r in ("export", "export-baseline", "self-geometry+guard")),
        )
        for sc in scenes
    ]
    rows = [r for r in rows if None not in r]
    if not rows:
        return []
    higher = [f"{n} {C.fmt(e)} vs {C.fmt(b)}" for n, e, b, _ in rows if C.fmt(e) != C.fmt(b) and e > b]
    lower = [f"{n} {C.fmt(e)} vs {C.fmt(b)}" for n, e, b, _ in rows if C.fmt(e) != C.fmt(b) and e < b]
    worse = [f"{n} {C.fmt(e)} vs {C.fmt(g)}" for n, e, _, g in rows if C.fmt(e) != C.fmt(g) and e < g]
    line = (
        f"Exported models (bundle adjustment on the filtered matches), {key} on {len(rows)} scenes: from the kept "
        f"cameras {C.fmt(C.mean(r[1] for r in rows))}, from the baseline's {C.fmt(C.mean(r[2] for r in rows))}; "
        f"higher from the kept on {len(higher)} ({'; '.join(higher) or '-'}), lower on {len(lower)} "
        f"({'; '.join(lower) or '-'}), equal on {len(rows) - len(higher) - len(lower)}. The export is below the "
        f"kept model's own cameras on {len(worse)} ({'; '.join(worse) or '-'})."
    )
    return [line, ""]


def acceptance_lines(summary: Mapping[str, Any], scenes: Sequence[Mapping[str, Any]]) -> list[str]:
    """The method's targets (issue 18) against this suite: guarded AUC@30 gain, AUC@3, per-scene losses,
    the share of the free-parameter bound's gain, the guard's right decisions."""
    base = summary["baseline"]["metrics"]
    guarded = summary.get("self-geometry+guard", {}).get("metrics") or {}
    if "pose/auc30" not in base or "pose/auc30" not in guarded:
        return []
    b30, g30 = base["pose/auc30"], guarded["pose/auc30"]
    losers = [
        sc["scene"]
        for sc in scenes
        if (b := (sc["metrics"].get("baseline") or {}).get("pose/auc30")) is not None
        and (g := (sc["metrics"].get("self-geometry+guard") or {}).get("pose/auc30")) is not None
        and g < 0.9 * b
    ]
    rec = (summary.get("bound_recovered") or {}).get("self-geometry+guard")
    gvg = summary.get("guard_vs_gt") or {}
    parts = [
        f"mean AUC@30 {C.fmt(b30)} -> {C.fmt(g30)} ({(g30 / b30 - 1) * 100:+.0f} %; target >= +40 %)" if b30 else "",
        f"AUC@3 {C.fmt(base.get('pose/auc03'))} -> {C.fmt(guarded.get('pose/auc03'))} (target: above the baseline)",
        f"{len(losers)} of {len(scenes)} scenes lose > 10 % of their AUC@30"
        + (f" ({', '.join(losers)})" if losers else "")
        + " (target: at most 1)",
        f"share of the free-parameter bound's AUC@30 gain reached: {C.fmt(rec)} (target >= 0.5)"
        if rec is not None
        else "no free-parameter bound gain to compare with",
        (
            f"guard right on {gvg.get('right', '-')} of {gvg.get('n_scenes', '-')} "
            f"(ties {gvg.get('ties', 0)}; target >= 8 of 10)"
        ),
    ]
    return ["Targets, after the guard: " + "; ".join(p for p in parts if p) + ".", ""]


def _matcher_label(d: Mapping[str, Any]) -> str:
    """The synthetic suite's match backend of a bench_quality record (records before the field: the
    demo preset's ALIKED + LightGlue of that time)."""
    names = {"sift": "SIFT", "lightglue": "ALIKED + LightGlue"}
    label = names.get(d["config"].get("matcher_backend"), "ALIKED + LightGlue (demo preset of the time)")
    changes = {k: v for k, v in (d["config"].get("matcher_changes") or {}).items() if k != "backend"}
    return label + (f" ({', '.join(f'{k} {v}' for k, v in changes.items())})" if changes else "")


def _bound_sentence(d: Mapping[str, Any]) -> str:
    """What the run's free-parameter bound row is: single-start (older runs) or best of its starts."""
    scenes = [sc for suite in d["suites"].values() for sc in suite["scenes"]]
    chosen = [(sc.get("bound") or {}).get("start") for sc in scenes]
    text = ("the free-parameter bound optimises the same objective over per-view pose, focal and per-pixel "
            "depth directly (L-BFGS")  # fmt: skip
    bound = d.get("config", {}).get("free_parameter_bound") or {}
    if bound.get("rounds"):
        text += (f", {bound['steps']} iterations in {bound['rounds']} rounds with the Huber deltas fixed per round "
                 "and re-estimated between rounds")  # fmt: skip
    if not any(chosen):
        return text + ", from the baseline)."
    kept = ", ".join(f"{name} on {chosen.count(name)}" for name in sorted({c for c in chosen if c}))
    return (
        text + ", from the baseline and from the adapted predictions; the start with the lower median "
        f"MVC x EC of the training matches is kept, not chosen by GT: {kept} scenes)."
    )


def other_guard_lines(scenes: Sequence[Mapping[str, Any]]) -> list[str]:
    """The other guard signals and rules scored against GT on the same adapted models."""
    share = f">= {bench_quality.REFERENCE_MIN_REGISTERED:.0%} of the views"
    scored = [
        {**sc, "guard_both": sc.get("guard_both") or bench_quality.other_rule_decision(sc.get("guard"), "both")}
        for sc in bench_quality.with_bundle_signals(
            bench_quality.with_reference_any(bench_quality.with_reference_signal(scenes))
        )
    ]
    signals = (
        ("guard_consensus", ("Bundle-adjustment consensus signal (scored only where the adjustments from both "
         "models' cameras agreed and it decided)")),
        ("guard_support", ("Bundle-adjustment support signal (which start's adjustment kept more observations; scored "
         "only where it decided: the adjustments disagreed and no COLMAP reference decided)")),
        ("guard_signal_reference", (f"`predict.guard_signal = reference` (the COLMAP-agreement verdict where the "
         f"reference registered {share}, the held-out one elsewhere)")),
        ("guard_holdout", ("Held-out residuals alone (`predict.guard_signal = holdout`, rule `combined`, on the "
         "recorded medians)")),
        ("guard_both", ("The `both` rule (neither held-out median may rise; the default before `combined`) on the "
         "same medians")),
        ("guard_reference", f"COLMAP-agreement signal (scored only where the reference registered {share})"),
        ("guard_reference_any", ("COLMAP-agreement signal wherever the reference registered 3 or more views "
         f"(a measurement of the {share} threshold, not a guard setting)")),
    )  # fmt: skip
    below = any((sc.get("guard_reference") or {}).get("below_threshold") for sc in scenes)
    out = []
    for key, label in signals:
        if key == "guard_reference_any" and not below:  # runs that did not record it
            continue
        v = bench_quality.guard_vs_gt(scored, guard_key=key)
        if v["n_scenes"]:
            out += [f"{label}: " + bench_quality.guard_vs_gt_line(v).removeprefix("guard vs GT ") + ".", ""]
    return out


def _guard_signal(scenes: Any) -> str:
    """The guard signals (and held-out rules) the scenes' guard records name."""
    kinds = set()
    for sc in scenes:
        g = sc.get("guard") or {}
        if g.get("checked"):
            sig = g.get("signal", "holdout")
            kinds.add(sig if sig != "holdout" else f"held-out residuals, rule `{g.get('rule') or 'both'}`")
    return " / ".join(sorted(kinds)) or "-"


def _guard_rule(scenes: Any) -> str:
    """The held-out rule the scenes' guard records name (runs before the rule was recorded used ``both``)."""
    rules = sorted(
        {(sc.get("guard") or {}).get("rule") or "both" for sc in scenes if (sc.get("guard") or {}).get("checked")}
    )
    return " / ".join(f"`{r}`" for r in rules) or "-"


def matcher_comparison_section(default: Mapping[str, Any], other: Mapping[str, Any], name: str) -> list[str]:
    """The synthetic suite's TTA rows with the default matcher beside a comparison run's (``bench_quality
    --matcher-backend``), on the scenes both runs have."""
    backend, own = _matcher_label(other), _matcher_label(default)
    a = {sc["scene"]: sc for sc in default["suites"].get("synthetic", {}).get("scenes", [])}
    b = {sc["scene"]: sc for sc in other["suites"].get("synthetic", {}).get("scenes", [])}
    common = [k for k in a if k in b]
    if not common:
        return []
    rows = []
    for label, runs in ((own, a), (f"{backend} (`{name}.json`)", b)):
        scenes = [runs[k] for k in common]
        summary = bench_quality.suite_summary(scenes)
        base = summary["baseline"]["metrics"]
        for key in ("baseline", "self-geometry", "self-geometry+guard", "free-bound", *C.EXPORT_ROWS):
            r = summary[key]
            if r["n_scenes"]:
                cells = _cells(r["metrics"], None if key == "baseline" else base)
                rows.append([f"{label}: {ROW_LABELS[key]}", r["n_scenes"], *cells, C.fmt(r["time_s"], 1)])
        gvg = bench_quality.guard_vs_gt(scenes)
        right = f"{gvg['right']} of {gvg['n_scenes']}"
        rows.append([f"{label}: guard right (vs GT AUC@30)", right, *["-"] * len(C.METRIC_COLUMNS), "-"])
    return [
        f"### synthetic suite: {own} vs {backend} ({len(common)} scenes)",
        "",
        (
            f"Same scenes, model and TTA preset; only the match stage differs ({_machine_line(other)}). "
            "The pseudo-correspondences decide what TTA can reach: their kept-match precision against GT is "
            "in the ablations' filter-quality table. Guard rule: "
            f"{_guard_rule(a.values())} for {own}, {_guard_rule(b.values())} for {backend} (the rule of its run)."
        ),
        "",
        C.markdown_table(HEADERS_Q, rows),
        "",
    ]


def ablation_section(d: Mapping[str, Any]) -> list[str]:
    from bench_ablations import NOISE_BLOCKS, tie_line

    cfg = d["config"]
    s = d["summary"]
    out = [
        "## Ablations (bench_ablations)",
        "",
        (
            f"Machine: {_machine_line(d)}. Wall {d['wall_s'] / 60:.1f} min. {len(d['scenes'])} synthetic scenes "
            f"(seeds {d['seeds']}), TTA base sg-tiny with {cfg['iterations']} iterations (preset: "
            f"{cfg['preset_iterations']}), no hold-out, guard off, evaluation modes {cfg.get('eval_modes')}. "
            f"Cells: ours (paper: {d['paper_reference']}). Score = mean of the available paper columns."
        ),
        "",
    ]
    base = s["means"]["baseline"]
    cols = d["paper_columns"]
    keys = {
        "AUC@1": "pose/auc01",
        "AUC@3": "pose/auc03",
        "AUC@30": "pose/auc30",
        "F1 w/ p.": "recon_posed/fscore",
        "F1 w/o p.": "recon_unposed/fscore",
    }
    for block, b in s["blocks"].items():
        rows = [
            [
                "baseline",
                *[f"{C.fmt(base.get(keys[c]))} ({p:.2f})" for c, p in zip(cols, d["paper_baseline"], strict=True)],
                C.fmt(base.get("depth/abs_rel")),
                C.fmt(base.get("depth/abs_rel_median_scaled")),
                "-",
            ]
        ]
        for r in b["rows"]:
            paper = r["paper"] or [None] * len(cols)
            rows.append(
                [
                    r["label"],
                    *[f"{C.fmt(r['ours'][c])} ({C.fmt(p, 2)})" for c, p in zip(cols, paper, strict=True)],
                    C.fmt(r["ours_abs_rel"]),
                    C.fmt(r.get("ours_abs_rel_med")),
                    C.fmt(r["score_ours"]),
                ]
            )
        out += [f"### {block}", "", C.markdown_table(["variant", *cols, "AbsRel", "AbsRel med.", "score"], rows), ""]
        if b.get("noise"):
            floor_for = ", ".join(NOISE_BLOCKS[block])
            out += [f"Noise floor: the same variant over TTA seeds spreads {b['score_spread']:.4f} ({floor_for}).", ""]
            continue
        verdict = (
            "same order as the paper"
            if b["same_order"]
            else f"**order differs**: ours {' > '.join(b['order_ours'])}; paper {' > '.join(b['order_paper'])}"
        )
        if not b["same_order"] and not b.get("distinguishable", True):
            verdict += (
                f" (but every score lies within {b['score_spread']:.4f} < {tie_line(b)}: not distinguishable on "
                "these scenes)"
            )
        out += [f"Ordering: {verdict}.", ""]
    q = s.get("filter_quality") or {}
    if q:
        from bench_ablations import filter_quality_rows

        rows = filter_quality_rows(q)
        out += [
            "### filter quality (kept matches vs GT, pooled; the filter stage's first pass)",
            "",
            C.markdown_table(["variant", "precision", "recall", "F1", "kept", "raw", "paper P / R / F1"], rows),
            "",
        ]
    gc = {k: v for k, v in (s.get("grad_conflict_share") or {}).items() if v is not None and math.isfinite(v)}
    if gc:
        out += [
            "Share of iterations with an obtuse angle between grad MVC and grad EC (paper: 42.4 % on ETH3D): "
            + ", ".join(f"{k} {100 * v:.0f} %" for k, v in gc.items()),
            "",
        ]
    return out


def cost_section(d: Mapping[str, Any]) -> list[str]:
    from bench_tta_cost import table

    headers, rows = table(d["cases"])
    return [
        "## TTA iteration cost (bench_tta_cost)",
        "",
        (
            f"Machine: {_machine_line(d)}. {d['config']['reps']} reps after 1 warm-up, medians; target "
            f"TTA iteration <= {d['config']['target_ratio']}x (one forward + two backward) on the same views."
        ),
        "",
        C.markdown_table(headers, rows),
        "",
    ]


def peers_section(d: Mapping[str, Any]) -> list[str]:
    from bench_peers import table_rows

    methods = list(d["config"]["presets"])
    summary = d["summary"]
    headers = ["method", *[c[0] for c in C.METRIC_COLUMNS], "adapt s/scene"]
    return [
        "## Peer TTA methods (bench_peers)",
        "",
        (
            f"Machine: {_machine_line(d)}. {summary['n_scenes']} held-out synthetic scenes (seeds "
            f"{', '.join(map(str, d['seeds']['scenes']))}, {d['config']['views']} views), each method with its own "
            f"preset ({', '.join(f'{k}: `{v}`' for k, v in d['config']['presets'].items())}), guard off; means over "
            "scenes, change vs the baseline in %. TCO's 2DGS-rendered term is replaced by our depth-warp "
            "photometric loss (docs/tta-peers.md)."
        ),
        "",
        C.markdown_table(headers, table_rows(summary, methods)),
        "",
    ]


def demo_matchers_section(d: Mapping[str, Any]) -> list[str]:
    from bench_demo_matchers import SUMMARY_HEADERS, seed_rows, summary_rows

    cfg = d["config"]
    matchers = "; ".join(f"{k}: {v}" for k, v in cfg["matchers"].items())
    per_view = cfg.get("guard", {}).get("min_train_pairs_per_view", 0)  # records before the demo's guard split: 0
    plural = "s" if per_view != 1 else ""
    split = f", the guard's split leaving every view at least {per_view} training pair{plural}" if per_view else ""
    threads = cfg["torch_threads"]
    torch_threads = f"{threads} torch thread" + ("" if threads == 1 else "s")
    title = "per matcher" if threads == 1 else f"per matcher, {torch_threads}"
    return [
        f"## Demo scene over TTA seeds, {title} (bench_demo_matchers)",
        "",
        (
            f"Machine: {_machine_line(d)}. The demo run config on the sample scene ({cfg['scene']}), TTA preset "
            f"sg-tiny with {cfg['iterations']} iterations{split}, TTA seeds {d['seeds']} (LoRA initialisation and the "
            f"guard's hold-out split), {torch_threads}; matchers: {matchers}. +SG: the adapted "
            f"model, guard off; target: guarded AUC@30 >= {cfg['gain_target']}x the baseline's."
        ),
        "",
        C.markdown_table(SUMMARY_HEADERS, summary_rows(d["summary"])),
        "",
        C.markdown_table(["seed", *d["per_matcher"]], seed_rows(d["per_matcher"])),
        "",
    ]


def pipeline_section(d: Mapping[str, Any]) -> list[str]:
    from bench_pipeline import PAPER_COMPLEXITY_MIN, stage_rows

    rows = stage_rows(d)
    cx = d["complexity_s"]
    crow = [
        ["sg-tiny, this CPU, sample scene", *(C.fmt(cx[k] / 60.0, 3) for k in ("init_s", "fan_s", "gdo_s", "total_s"))]
    ]
    crow += [[f"{m} (paper, RTX PRO 6000, ETH3D)", *(f"{x:.2f}" for x in v)] for m, v in PAPER_COMPLEXITY_MIN.items()]
    out = [
        "## End-to-end demo (bench_pipeline)",
        "",
        (
            f"Machine: {_machine_line(d)}. `selfgeom demo` on the shipped sample scene in a fresh work dir "
            f"({d['config']['iterations']} TTA iterations, {d['config']['num_sample_points']:,} evaluation points): "
            f"first run **{d['first_run_s']:.1f} s**, cached re-run **{d['second_run_s']:.1f} s** (ratio "
            f"{d['rerun_ratio']:.3f}; every stage skipped: {d['all_skipped_on_rerun']}); exit codes {d['exit_codes']}."
        ),
        "",
        C.markdown_table(["stage", "first run", "s", "re-run", "s"], rows),
        "",
        (
            "Complexity split (minutes; Init = match + filter + loop init, FAN = select_views + sampler, GDO = "
            "TTA iterations):"
        ),
        "",
        C.markdown_table(["model", "Init", "FAN", "GDO", "Total"], crow),
        "",
    ]
    dm = d.get("demo_metrics")
    if dm:
        base = dm.get("baseline")
        rows = [[k, *_cells(v, None if k in ("baseline", "colmap") else base)] for k, v in dm.items()]
        out += [
            "Demo scene metrics (full evaluation, F1 included):",
            "",
            C.markdown_table(["method", *[c[0] for c in C.METRIC_COLUMNS]], rows),
            "",
        ]
    return out


def gpu_section(d: Mapping[str, Any] | None) -> list[str]:
    if d is None or not d.get("ran", True):
        why = "no GPU was available in this session" if d is None else d["reason"]
        return [
            "## GPU adaptation (bench_gpu_adapt)",
            "",
            (
                f"Not run: {why}. On a CUDA machine: `python benchmarks/bench_gpu_adapt.py` (DA3 "
                "small/base/large/giant, and VGGT / π3 where their packages are installed; random weights, 40 "
                "views at each model's official input size, paper preset, 5 iterations measured and 50 "
                "extrapolated, bf16 autocast as the official code)."
            ),
            "",
        ]
    headers, rows = bench_gpu_adapt.table_rows(d["cases"], d.get("paper", {}))
    skipped = d.get("models_skipped") or {}
    return [
        "## GPU adaptation (bench_gpu_adapt)",
        "",
        f"Device {d['device']}; {_machine_line(d)}. Paper: Tab. complexity (ETH3D mean, RTX PRO 6000).",
        "",
        C.markdown_table(headers, rows),
        *([f"Skipped: {', '.join(f'{m} ({why})' for m, why in skipped.items())}.", ""] if skipped else [""]),
    ]


MATCHER_LABELS = {
    "sift": "SIFT (selfgeom)",
    "aliked_lightglue": "ALIKED + LightGlue (default)",
    "aliked_lightglue_2_threads": "ALIKED + LightGlue (default), 2 threads",
    "aliked_lightglue_fast": "ALIKED + LightGlue, fast preset",
    "disk_lightglue": "DISK + LightGlue",
    "pycolmap_sift": "pycolmap SIFT",
}


def vfm_cpu_section(d: Mapping[str, Any]) -> list[str]:
    headers, table = bench_vfm_cpu.table_rows(list(d["rows"]))
    failed = [
        f"{r['model']} ({r['size']}) {name}: {s['error']}"
        for r in d["rows"]
        for name, s in r["stages"].items()
        if s["state"] == "failed"
    ]
    allocators = sorted({json.dumps(r.get("allocator"), sort_keys=True) for r in d["rows"]})
    out = [
        "## Official architectures through every stage on the CPU (bench_vfm_cpu)",
        "",
        (
            f"{_machine_line(d)}. `selfgeom run` on 3 views of fountain-P11 (640x480), random weights in the hub "
            "format (output layers a random network leaves degenerate set to plain values), preset paper with 2 "
            "TTA iterations; per stage: peak RSS GB / seconds from run.json"
            + (
                " (collected from runs started by hand with the same command, on 1 or 2 torch threads with other "
                "runs beside them: compare memory, not time, across rows)."
                if d.get("collected")
                else "."
            )
            + f" CPU allocator settings of the runs: {', '.join(allocators)}."
        ),
        "",
        C.markdown_table(headers, table),
        "",
    ]
    out += [f"- note: {d['note']}"] if d.get("note") else []
    out += [f"- failed: {line}" for line in failed]
    out += [f"- not run: {name} ({why})" for name, why in (d.get("skipped") or {}).items()]
    return out + ([""] if failed or d.get("skipped") or d.get("note") else [])


def matching_real_section(d: Mapping[str, Any]) -> list[str]:
    """bench_matching's real suite: every matcher on fountain-P11 and templeSparseRing, all pairs."""
    cfg = d["config"]
    goal = cfg.get("goal_s_per_pair", 1.0)
    out = [
        "## Matching on real scenes (bench_matching, real suite)",
        "",
        (
            f"{_machine_line(d)}. All pairs, {cfg['keypoints']} keypoints per view (fast preset: 1024), long side at "
            f"most {cfg['max_side_px']} px (fast: 640), one torch / COLMAP thread. Correct: GT Sampson error <= "
            f"{cfg['threshold_px_at_extraction_resolution']:g} px at the extraction resolution; recall: correct / "
            "keypoints of the view with fewer (no GT depth); wide: view gap >= "
            f"{cfg['wide_gap']}. s/pair: extraction of every view plus matching of every pair, per pair (wall clock); "
            "CPU s/pair: the same in CPU seconds of the process, one thread (what a free core takes)."
        ),
        "",
    ]
    headers = [
        "scene",
        "matcher",
        "kp",
        "extract s/img",
        "match s/pair",
        "s/pair",
        "CPU s/pair",
        "matches/pair",
        "correct/pair",
        "precision",
        "recall",
        ">= 100 correct",
        "wide correct/pair",
        "wide precision",
    ]
    rows = []
    for r in d["rows"]:
        for name, m in r["matchers"].items():
            a, w = m["all"], m["wide"]
            rows.append(
                [
                    r["scene"],
                    MATCHER_LABELS.get(name, name),
                    f"{m['keypoints_mean']:.0f}",
                    C.fmt(m["extract_s_per_image"], 2),
                    C.fmt(m["match_s_per_pair"], 2),
                    C.fmt(m["s_per_pair"], 2),
                    C.fmt((m.get("cpu") or {}).get("s_per_pair"), 2),
                    f"{a['matches_per_pair']:.0f}",
                    f"{a['correct_per_pair']:.0f}",
                    C.fmt(a["precision"], 2),
                    C.fmt(a["recall"], 2),
                    f"{a['pairs_100_correct']}/{a['pairs']}",
                    f"{w['correct_per_pair']:.0f}",
                    C.fmt(w["precision"], 2),
                ]
            )
    out += [C.markdown_table(headers, rows), ""]
    for r in d["rows"]:
        m = r["matchers"].get("aliked_lightglue")
        if m:
            cpu = m.get("cpu") or {}
            per_pair = cpu.get("s_per_pair", m["s_per_pair"])
            verdict = "met" if per_pair <= goal else "not met"
            source = "of CPU" if cpu else "wall clock"
            out.append(
                f"- {r['scene']}: ALIKED + LightGlue ({m['keypoints_mean']:.0f} keypoints per view, budget "
                f"{cfg['keypoints']}): {per_pair:.2f} s {source} per pair (LightGlue "
                f"{cpu.get('match_s_per_pair', m['match_s_per_pair']):.2f} s per pair, extraction "
                f"{cpu.get('extract_s_per_image', m['extract_s_per_image']):.2f} s per image), {m['s_per_pair']:.2f} s "
                f"wall clock: the {goal:g} s goal is {verdict}."
            )
        m2 = r["matchers"].get("aliked_lightglue_2_threads")
        if m2:
            verdict = "met" if m2["s_per_pair"] <= goal else "not met"
            out.append(
                f"  On both cores (2 torch threads): {m2['s_per_pair']:.2f} s wall clock per pair (LightGlue "
                f"{m2['match_s_per_pair']:.2f} s per pair, extraction {m2['extract_s_per_image']:.2f} s per image): "
                f"the {goal:g} s goal is {verdict} on this 2-core machine."
            )
    start = (d.get("machine_start") or {}).get("load_average_1_5_15")
    if start:
        out.append(f"- Load average at the start: {', '.join(f'{x:.1f}' for x in start)} (2 cores).")
    return out + [""]


def pairs_section(d: Mapping[str, Any]) -> list[str]:
    """bench_pairs: a long synthetic capture through the match stage, poses on a subset."""
    r = d["row"]
    sel, allp = r["selected"], r["all_pairs"]
    p = r["selection"]["pairs"]
    preset = r.get("preset") or "default"
    threads = d["machine"].get("torch_threads", 1)
    title = f"matcher config: {preset}" + ("" if threads == 1 else f", {_threads(threads)}")
    rows = [
        [
            f"selected pairs of all {r['n_views']} views",
            p["n_pairs"],
            sel["registered"],
            *(C.fmt(sel[k]) for k in ("auc05", "auc15", "auc30")),
        ],
        [
            f"all pairs of the {len(r['subset'])}-view subset",
            allp["n_pairs"],
            allp["registered"],
            *(C.fmt(allp[k]) for k in ("auc05", "auc15", "auc30")),
        ],
    ]
    return [
        f"## Long captures (bench_pairs, {title})",
        "",
        (
            f"{_machine_line(d)}. {r['n_views']} synthetic views ({r['image_hw'][1]}x{r['image_hw'][0]}, indoor walk). "
            f"Pair selection {p['mode']} ({p['reason']}): {p['n_pairs']} of "
            f"{p['n_pairs_all']} pairs, recall {C.fmt(r['selection_recall']['recall'])} of the {r['pairs_true']} "
            f"overlapping pairs; the match stage took {r['match_stage_s']:.0f} s wall clock, "
            f"{r.get('match_stage_cpu_s', float('nan')):.0f} s of CPU (goal {r['goal_s']:.0f} s). Poses on "
            "the subset (every n-th view) from pycolmap SfM with the GT intrinsics, DA3 pose AUC:"
        ),
        "",
        C.markdown_table(["matches", "pairs", "registered", "AUC@5", "AUC@15", "AUC@30"], rows),
        "",
    ]


def others_section(data: Mapping[str, Mapping[str, Any]]) -> list[str]:
    out = ["## Other benchmarks (summaries; full tables in their JSON)", ""]
    d = data.get("bench_synthetic")
    if d:
        rows = [[c["case"], c["views"], C.fmt(c["fps_best"], 2), C.fmt(c["fps_cpu_time_best"], 2)] for c in d["cases"]]
        out += [
            f"bench_synthetic (renderer, 1 thread; {_machine_line(d)}):",
            "",
            C.markdown_table(["case", "views", "fps best", "fps per CPU s"], rows),
            "",
        ]
    d = data.get("bench_matching")
    if d:
        rows = [
            [
                r.get("scene"),
                r.get("n_views"),
                C.fmt(r.get("ours_all_s"), 2),
                C.fmt(r.get("colmap_all_s"), 2),
                C.fmt(r.get("ratio_all"), 2),
            ]
            for r in d.get("rows", [])
        ]
        out += [
            "bench_matching (SIFT matching vs COLMAP's, seconds):",
            "",
            C.markdown_table(["scene", "views", "ours s", "COLMAP s", "ratio"], rows),
            "",
        ]
    d = data.get("bench_filtering")
    if d:
        q = d.get("sg_tiny_quality_mean", {})
        out += [
            (
                f"bench_filtering: chosen MAD multiple k = {d.get('chosen_k')}; sg-tiny on its scenes: AUC@30 "
                f"{C.fmt(q.get('auc30'))}, median-scaled AbsRel {C.fmt(q.get('abs_rel_median_scaled'))}."
            ),
            "",
        ]
    return out


def _mean_delta(summary: Mapping[str, Any], row: str, label: str) -> float | None:
    key = next(f"{m}/{n}" for lab, m, n, _ in C.METRIC_COLUMNS if lab == label)
    return C.delta_pct(summary[row]["metrics"].get(key), summary["baseline"]["metrics"].get(key))


def _beyond_seed_range(blocks: Mapping[str, Any]) -> list[str]:
    """Per noise block, the paper blocks' variants whose score lies outside ``ours``' range over TTA seeds."""
    from bench_ablations import NOISE_BLOCKS

    out = []
    for noise, members in NOISE_BLOCKS.items():
        if noise not in blocks:
            continue
        seeds = [r["score_ours"] for r in blocks[noise]["rows"] if r["score_ours"] is not None]
        if len(seeds) < 2:
            continue
        lo, hi = min(seeds), max(seeds)
        ours = blocks[noise]["rows"][0]["variant"]
        beyond = [
            f"{r['variant']} {r['score_ours']:.4f}"
            for b in members
            if b in blocks
            for r in blocks[b]["rows"]
            if r["variant"] != ours and r["score_ours"] is not None and not lo <= r["score_ours"] <= hi
        ]
        out.append(
            f"  - {', '.join(members)}: `{ours}` scores {lo:.4f}-{hi:.4f} over TTA seeds; outside that range: "
            f"{', '.join(beyond) or 'none'} (the other variants are within the seeds' spread)."
        )
    return out


def differences_section(data: Mapping[str, Mapping[str, Any]]) -> list[str]:
    out = ["## Where we differ from the paper (computed from the numbers above)", ""]
    q = data.get("bench_quality")
    if q:
        for name, suite in q["suites"].items():
            s = suite["summary"]
            parts = []
            for label in ("AUC@3", "AUC@30", "F1 w/o p.", "F1 w/ p.", "AbsRel", "AbsRel med."):
                dv = _mean_delta(s, "self-geometry", label)
                if dv is not None:
                    paper = PAPER_DA3S_MEAN_DELTA.get(label)
                    parts.append(
                        f"{label} {dv:+.1f} %" + (f" (paper DA3-S mean {paper:+.1f} %)" if paper is not None else "")
                    )
            out.append(
                f"- Quality, {name}: +Self-Geometry vs sg-tiny: "
                + ("; ".join(parts) if parts else "no change measurable (the baseline's metrics are 0)")
                + "."
            )
            b30 = s["baseline"]["metrics"].get("pose/auc30")
            if b30 is not None and b30 < 0.2:
                out.append(
                    f"  - the baseline is weak here (AUC@30 {b30:.3f}; the paper's weakest baseline, DA3-S, has "
                    "0.71 mean): sg-tiny is a small CPU stand-in trained on synthetic scenes, not a foundation model."
                )
            if s["guard_checked"]:
                out.append(
                    f"  - the guard (not in the paper) rejected the adaptation on "
                    f"{s['guard_checked'] - s['guard_accepted']} of {s['guard_checked']} scenes."
                )
        cfg = q["config"]
        measured = []
        for name, suite in q["suites"].items():
            s = suite["summary"]
            paper_row = s.get("self-geometry-paper-hp")
            if paper_row and paper_row["n_scenes"]:
                measured.append(
                    f"{name}: baseline {C.fmt(s['baseline']['metrics'].get('pose/auc30'))}, the preset "
                    f"{C.fmt(s['self-geometry']['metrics'].get('pose/auc30'))}, the paper's values "
                    f"{C.fmt(paper_row['metrics'].get('pose/auc30'))}"
                )
        out.append(
            f"- Matcher: {_matcher_label(q)} on the synthetic suite, ALIKED + LightGlue on the real scenes (the "
            f"paper: LightGlue); TTA preset `{cfg['tta_preset']}` (lr 3e-3, LoRA r 16, 100 iterations, every "
            "view and matched pair each iteration) instead of the paper's lr 5e-5, r 64, 50 iterations"
            + (f" (measured AUC@30, {'; '.join(measured)})" if measured else "")
            + "; the +Self-Geometry row trains on the pairs the guard's hold-out leaves (~80 %)."
        )
        if "recon_unposed" not in (cfg.get("eval_modes") or []):
            out.append(
                "- F1 (w/o p., w/ p.) is not computed in the suites (`--recon` adds it): TSDF fusion made each "
                "scene's evaluation take minutes on this box and the F1 runs did not fit the time budget; the demo "
                "scene (bench_pipeline) has F1."
            )
    a = data.get("bench_ablations")
    if a:
        blocks = {k: b for k, b in a["summary"]["blocks"].items() if not b.get("noise")}
        diff = [k for k, b in blocks.items() if not b["same_order"]]
        flat = [k for k, b in blocks.items() if not b.get("distinguishable", True)]
        best = [k for k, b in blocks.items() if not b["same_best"]]
        floors = {k: b["noise_floor"] for k, b in blocks.items() if b.get("noise_floor") is not None}
        out.append(
            f"- Ablations ({len(a['scenes'])} scenes, {a['config']['iterations']} iterations): ranking differs "
            f"from the paper's in {len(diff)} of {len(blocks)} blocks ({', '.join(diff) or 'none'}); the best "
            f"variant differs in {', '.join(best) or 'none'}."
        )
        if floors:
            spreads = ", ".join(f"{k} {blocks[k]['score_spread']:.4f} (floor {v:.4f})" for k, v in floors.items())
            out.append(f"  - score spread per block vs the same variant's spread over TTA seeds: {spreads}.")
            out += _beyond_seed_range(a["summary"]["blocks"])
        if flat:
            out.append(
                f"  - not distinguishable (score spread within the noise floor or < 0.005): {', '.join(flat)}; on "
                "these scenes their orderings say nothing."
            )
        for k in best:
            b = blocks[k]
            out.append(f"  - {k}: ours best `{b['order_ours'][0]}`, paper best `{b['order_paper'][0]}`.")
        means = a["summary"]["means"]
        b30, o30 = (means.get(k, {}).get("pose/auc30") for k in ("baseline", "ours"))
        it, preset = a["config"]["iterations"], a["config"].get("preset_iterations")
        if diff and b30 is not None and o30 is not None and it != preset:
            q = (data.get("bench_quality") or {}).get("suites", {}).get("synthetic", {}).get("summary")
            full = ""
            if q:
                qb, qs = (q[r]["metrics"].get("pose/auc30") for r in ("baseline", "self-geometry"))
                full = f"; with the preset's {preset} iterations bench_quality's `ours` reaches {C.fmt_delta(qs, qb)}"
            out.append(
                f"  - why: at {it} iterations (the preset has {preset}; {len(means) - 1} variants x "
                f"{len(a['scenes'])} scenes at {preset} would not fit the CPU budget) `ours` moves AUC@30 "
                f"{C.fmt(b30)} -> {C.fmt(o30)}{full}: the blocks rank variants by their first steps, far from "
                "the converged runs the paper compares."
            )
    c = data.get("bench_tta_cost")
    if c:
        for case in c["cases"]:
            r = case["ratio_vs_fwd2"]
            verdict = "meets" if r <= c["config"]["target_ratio"] else "misses"
            passes = case.get("backward_passes", 3)
            how = (
                "the loop runs 3 backward passes: MVC, EC, auxiliary sum"
                if passes == 3
                else "2 backward passes: EC, and MVC with the auxiliary sum (GD scope mvc_aux)"
            )
            out.append(
                f"- TTA iteration cost, {case['model']}: {r:.2f}x of forward + 2 backward ({verdict} the "
                f"{c['config']['target_ratio']}x target; {how}; {case['ratio_vs_fwd3']:.2f}x of forward + 3 backward)."
            )
    p = data.get("bench_pipeline")
    if p:
        ev = float(p["stages_first"].get("evaluate", {}).get("seconds") or 0.0)
        share = 100.0 * ev / p["stage_sum_first_s"] if p.get("stage_sum_first_s") else float("nan")
        out.append(
            f"- The demo's first run took {p['first_run_s']:.0f} s, {share:.0f} % of its stage time in evaluate "
            "(TSDF fusion of the predicted depth); the cached re-run "
            f"{p['second_run_s']:.1f} s ({100 * p['rerun_ratio']:.1f} %)."
        )
        t = p["complexity_s"]["total_s"] / 60.0
        out.append(
            f"- Per-scene adaptation (Init + FAN + GDO) of sg-tiny on this CPU: {t:.2f} min for the sample "
            "scene; the paper: 0.49 min (DA3-Small) to 3.29 min (VGGT) on an RTX PRO 6000 GPU."
        )
    if not data.get("bench_gpu_adapt", {}).get("ran", False) and "cases" not in data.get("bench_gpu_adapt", {}):
        out.append("- No GPU figures: bench_gpu_adapt is ready but was not run (no GPU in this session).")
    return out + [""]


def render(data: Mapping[str, Mapping[str, Any]]) -> str:
    lines = [
        "# Benchmark results",
        "",
        (
            f"Generated by `python benchmarks/make_results.py` on {C.now_utc()} from `benchmarks/results/*.json` "
            "(do not edit by hand; rerun the benchmarks, then this script)."
        ),
        "",
        f"Versions: {_versions(data)}.",
        "",
    ]
    shipped = C.sg_tiny_weights_sha256()
    notes = {name: stale_note(d, shipped) for name, d in data.items()}
    differences = differences_section(data)
    stale = sorted(name for name, note in notes.items() if note)
    if stale:  # the summary mixes figures of every section: say which ones are of other weights
        differences.insert(
            -1, f"- Stale (measured with other sg-tiny weights than the shipped ones): {', '.join(stale)}."
        )
    lines += differences
    sections = (
        ("bench_quality", quality_section),
        ("bench_ablations", ablation_section),
        ("bench_peers", peers_section),
        ("bench_tta_cost", cost_section),
        ("bench_pipeline", pipeline_section),
        ("bench_demo_matchers", demo_matchers_section),
    )
    for name, fn in sections:
        if name in data:
            section = fn(data[name])
            lines += section[:2] + notes[name] + section[2:]
        else:
            lines += [f"## {name}", "", f"Not run (no `benchmarks/results/{name}.json`).", ""]
        if name == "bench_demo_matchers":  # the same benchmark on other settings, e.g. ``--threads 2``
            for other in sorted(n for n in data if n.startswith("bench_demo_matchers_")):
                lines += demo_matchers_section(data[other])
        if name == "bench_quality" and "bench_quality" in data:
            for other in sorted(n for n in data if n.startswith("bench_quality_")):
                lines += matcher_comparison_section(data["bench_quality"], data[other], other) + notes[other]
    lines += gpu_section(data.get("bench_gpu_adapt"))
    if "bench_vfm_cpu" in data:
        lines += vfm_cpu_section(data["bench_vfm_cpu"])
    if "bench_matching_real" in data:
        lines += matching_real_section(data["bench_matching_real"])
    for name in sorted(n for n in data if n == "bench_pairs" or n.startswith("bench_pairs_")):
        lines += pairs_section(data[name])
    lines += others_section(data)
    known = {
        "bench_quality",
        "bench_ablations",
        "bench_peers",
        "bench_tta_cost",
        "bench_pipeline",
        "bench_demo_matchers",
        "bench_gpu_adapt",
        "bench_vfm_cpu",
        "bench_synthetic",
        "bench_matching",
        "bench_matching_real",
        "bench_pairs",
        "bench_filtering",
    }
    prefixes = ("bench_pairs_", "bench_quality_", "bench_demo_matchers_")
    rest = sorted(n for n in set(data) - known if not n.startswith(prefixes))
    if rest:
        lines += ["Not rendered here (see the JSON): " + ", ".join(f"`benchmarks/results/{n}.json`" for n in rest), ""]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=C.RESULTS)
    parser.add_argument("--out", type=Path, default=C.REPO / "benchmarks" / "RESULTS.md")
    args = parser.parse_args(argv)
    text = render(_load(args.results))
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
