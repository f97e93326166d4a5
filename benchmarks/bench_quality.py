"""Quality of sg-tiny, +Self-Geometry, +Self-Geometry with the no-regression guard, and COLMAP (the paper's main tables).

Suites:

- ``synthetic``: held-out procedural scenes, generator presets ``eval-indoor`` / ``eval-outdoor``
  alternating (orbit and walk trajectories in turn), seeds 200100.. (disjoint from sg-tiny's
  training 0..9999, validation/test 100000.. and the older benchmarks' 200000..200099), 12 views
  at 256x192 (4:3; sg-tiny sees 128x96), 100,000 GT surface samples (protocol: 1M; stated), cached
  under ``.cache/benchmarks/scenes``. Exact GT poses, depth and geometry: every metric.
- ``real``: the scenes of ``../shared/data/real`` (beside the checkout) (fountain-P11, Strecha, 11 views 3072x2048;
  templeSparseRing, Middlebury, 16 views 640x480) through the existing loaders. GT poses only
  (no GT depth or geometry there): pose metrics only. The default matcher (ALIKED + LightGlue)
  shrinks the long side to 1024 px itself; ``--real-image-scale`` scales the images further (the
  SIFT-era default was 0.25: fountain's 3072 px took minutes per pair); COLMAP uses its own
  defaults (preset ``colmap``: incremental mapping, 1600 px) with 4096 instead of 8192 features
  per image (exhaustive matching of 8192 took minutes per scene here).
- ``--dataset DIR``: any dataset directory :func:`selfgeom.pipeline.config.dataset_from_path`
  detects (a DA3 layout with ``--dataset-kind``), each scene as it loads.

Protocol, per scene, the same code users run (:func:`selfgeom.pipeline.scene.run_scene`, plain
engine) with :class:`~selfgeom.pipeline.config.RunConfig` preset ``demo`` (sg-tiny, COLMAP
``small-images``, evaluation with 100,000 sampled points) with SIFT matches on the synthetic scenes
(:data:`_common.SYNTHETIC_MATCHER`) and the TTA preset ``sg-tiny`` (100 iterations, lr 3e-3,
LoRA r 16 and the other documented deviations from the paper's values):

1. every stage but export with ``predict.guard = false``: rows *baseline*, *+Self-Geometry*
   (the adapted model as trained, i.e. without the pairs the guard holds out, none of them the
   target's — the paper trains on all pairs), and *COLMAP*;
2. ``predict`` and ``evaluate`` again with ``predict.guard = true``: row *+SG + guard* (the
   baseline's predictions whenever the guard rejects; its decision is recorded). The guard's
   GT-free decisions are then scored against GT AUC@30 (:func:`guard_vs_gt`: gains kept, losses
   dropped, and the GT-picked better of baseline and +SG per scene, the bound for any guard).
   Row *free-parameter bound*: :func:`free_parameter_bound`, the same objective over free per-view
   pose, focal and depth from the baseline's and the adapted model's predictions; cached in the
   work dir by what it reads (:func:`_bound_cache_path`), so a rerun that changes only the guard
   skips it. Rows *exported (BA)*: the export stage and its evaluation (:data:`_common.EXPORT_ROWS`), poses
   only (a COLMAP model has no depth): the guarded run's COLMAP output, and the same export of the
   baseline's cameras.
3. ``adapt``, ``predict`` (guard off) and ``evaluate`` again with the paper's LoRA rank 64 /
   alpha 64 and lr 5e-5 in place of the preset's r 16 / lr 3e-3, all else equal: row *+SG, paper
   lr 5e-5 / r 64*, the measurement behind that deviation (``--no-paper-hp`` skips it).

The DA3-small row is timing only: random weights (no checkpoint is available offline), the same
TTA loop (:func:`selfgeom.tta.loop.run_tta`, preset ``paper`` with the re-filter and the photometric
loss off — random cameras reject every match and warp every pixel out of view — and at most 6 views
per iteration) on the first synthetic scene's
stored matches at ``--da3-long-side`` px, ``--da3-iterations`` (3) measured iterations, the 50-iteration
time extrapolated from the last ones' median (the first is a warm-up; stated in the output).

Columns as the paper: AUC@1 (our extension), AUC@3, AUC@30, F1 unposed / posed, depth AbsRel,
with the change in % vs the baseline; means are unweighted over scenes (per suite); time per scene
(baseline: the baseline stage; +SG: match + filter + select_views + adapt + predict; COLMAP: the
colmap_reference stage), each stage's compute time from its marker (``duration_s``: the run that
made the current output, also when this run reused it). torch runs on 1 thread.

Runtime (2 shared cores, one torch thread): the recorded synthetic suite (``--no-paper-hp``, no
``--recon``) took about an hour from scratch; with the adaptations cached (a guard change) 1048 s,
954 of them the bound, and with the bound cached too 91 s (the same figures; 115 s with the
export rows, which add two bundle adjustments per scene); the real scenes 17-26 min fresh (4.7 min
with the adaptations cached); ``--small`` (2 synthetic scenes, templeSparseRing only, 10 TTA iterations) a few minutes.

Usage: ``python benchmarks/bench_quality.py [--small] [--scenes 10] [--dataset DIR]``. Prints the
tables and writes ``benchmarks/results/bench_quality.json``. ``--merge PRIMARY OTHER --merge-command
CMD`` adds the suites of a second run of the same commit (e.g. the real scenes run beside the
synthetic ones) to the first's record.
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

from selfgeom.stages.predict import PredictConfig
from selfgeom.tta.bound import FreeParameterConfig

ROWS = (
    "baseline",
    "self-geometry",
    "self-geometry+guard",
    "self-geometry-paper-hp",
    "free-bound",
    "export-baseline",
    "export",
    "colmap",
)
ROW_LABELS = {
    "baseline": "sg-tiny (baseline)",
    "self-geometry": "+Self-Geometry",
    "self-geometry+guard": "+SG + guard",
    "self-geometry-paper-hp": "+SG, paper lr 5e-5 / r 64",
    "free-bound": "free-parameter bound",
    "export-baseline": "baseline, exported (BA)",
    "export": "+SG + guard, exported (BA)",
    "colmap": "COLMAP",
}
REFERENCE_MIN_REGISTERED: float = PredictConfig().guard_min_registered
"""The COLMAP-agreement guard signal is scored on scenes whose reference registered this share of the
views (the predict stage's default)."""
PAPER_HP = {"lora": {"r": 64, "alpha": 64.0}, "optim": {"lr": 5e-5}}
"""The paper's LoRA rank and learning rate, which the ``sg-tiny`` TTA preset replaces (pass 3's row)."""
SG_STAGES = ("match", "filter", "select_views", "adapt", "predict")


def base_config(
    work_dir: Path,
    *,
    iterations: int | None = None,
    real: bool = False,
    image_scale: float = 1.0,
    num_sample_points: int = 100_000,
    recon: bool = False,
    matcher: Mapping[str, Any] | None = None,
) -> Any:
    """The ``demo`` RunConfig with the benchmark's changes (evaluation modes; pose only on real scenes;
    ``matcher``: MatcherConfig fields to change, e.g. another backend, for a comparison run)."""
    from selfgeom.matching.base import MatcherConfig
    from selfgeom.pipeline.config import RunConfig
    from selfgeom.stages.colmap_reference import ColmapReferenceConfig
    from selfgeom.tta.config import TTAConfig

    modes = ["pose", "sim3"] if real else list(C.RECON_MODES if recon else C.FAST_MODES)
    changes: dict[str, Any] = {
        "work_dir": str(work_dir),
        "evaluate": {"num_sample_points": num_sample_points, "modes": modes},
    }
    # The method's own sg-tiny preset (not the demo's: its guard keeps a training pair per view).
    tta = (
        TTAConfig.preset("sg-tiny")
        if iterations is None
        else TTAConfig.preset("sg-tiny", optim={"iterations": iterations})
    )
    changes["adapt"] = {"tta": tta.to_dict()}
    if not real:
        changes["matcher"] = dict(C.SYNTHETIC_MATCHER)
    else:
        # photographs: the matcher's own defaults, not the demo preset's settings for small synthetic renders
        default = MatcherConfig()
        changes["matcher"] = {
            "backend": default.backend,
            "image_scale": image_scale,
            "min_image_side_px": default.min_image_side_px,
            "filter_threshold": default.filter_threshold,
        }
        changes["colmap_reference"] = ColmapReferenceConfig.preset("colmap", max_num_features=4096).to_dict()
    if matcher:
        changes.setdefault("matcher", {}).update(matcher)
    return RunConfig.preset("demo").replace(**changes)


def run_scene_rows(config: Any, manifest: Any, *, paper_hp: bool = True) -> dict[str, Any]:
    """The passes on one scene; metrics per row, stage times, guard decision, adapt timings.

    Pass 3 (``paper_hp``) adapts again with :data:`PAPER_HP` in the same work dir, so the adapt and
    predict outputs left on disk are that pass's (a rerun recomputes pass 1's adapt).
    """
    from selfgeom.artifacts.adapt import read_adapt_result
    from selfgeom.pipeline.stages import STAGE_ORDER

    stages = tuple(s for s in STAGE_ORDER if s != "export")  # every stage but the COLMAP export
    layout = config.layout()
    scene = manifest.scene_id
    t0 = time.perf_counter()
    unguarded = config.replace(predict={"guard": False})
    run1 = C.run_pipeline(unguarded, manifest, stages)
    # Compute time of each stage's current output (its marker), whether this run computed or reused it.
    compute_s = {st: C.stage_compute_s(layout, scene, st) for st in stages}
    m1 = C.evaluated_metrics(run1, layout, scene)
    # while the predict stage holds the unguarded adapted predictions
    reference_guard = reference_guard_decision(layout, scene)
    adapted = unguarded_predictions(layout, scene)
    guarded = config.replace(predict={"guard": True}, evaluate={"sources": ["predict"]})
    run2 = C.run_pipeline(guarded, manifest, ("predict", "evaluate"))
    m2 = C.evaluated_metrics(run2, layout, scene)
    guard_path = layout.guard(scene)
    guard = json.loads(guard_path.read_text()) if guard_path.is_file() else None
    try:
        adapt = read_adapt_result(layout, scene)
        adapt_info = {
            "timings": adapt.timings,
            "best_iteration": adapt.best_iteration,
            "stop_reason": adapt.stop_reason,
            "target": adapt.target,
            "guard_note": adapt.guard_note,
        }
    except OSError:
        adapt_info = None
    exported, export_runs, export_s = C.export_metrics(guarded, manifest)
    try:
        bound = free_parameter_bound(config, layout, scene, manifest, adapted=adapted)
    except Exception as exc:  # noqa: BLE001 - the scene's other rows are kept; the error is recorded
        bound = {"error": f"{type(exc).__name__}: {exc}"}
    m3: dict[str, Any] = {}
    run3: dict[str, Any] = {"stages": {}}
    paper_s: dict[str, float | None] = {}
    if paper_hp:
        paper = unguarded.replace(
            adapt={"tta": config.adapt.tta.replace(**PAPER_HP).to_dict()}, evaluate={"sources": ["predict"]}
        )
        run3 = C.run_pipeline(paper, manifest, ("adapt", "predict", "evaluate"))
        m3 = C.evaluated_metrics(run3, layout, scene)
        paper_s = {st: C.stage_compute_s(layout, scene, st) for st in SG_STAGES}

    def secs(names: Sequence[str]) -> float | None:
        vals = [compute_s.get(n) for n in names]
        return None if any(v is None for v in vals) else float(sum(vals))

    return {
        "scene": scene,
        "views": len(manifest.views),
        "metrics": {
            "baseline": m1.get("baseline"),
            "self-geometry": m1.get("self-geometry"),
            "self-geometry+guard": m2.get("self-geometry"),
            "self-geometry-paper-hp": m3.get("self-geometry"),
            "free-bound": (bound or {}).get("metrics"),
            **exported,
            "colmap": m1.get("colmap"),
        },
        "time_s": {
            "baseline": secs(["baseline"]),
            "self-geometry": secs(SG_STAGES),
            "self-geometry+guard": secs(SG_STAGES),
            "self-geometry-paper-hp": (
                float(sum(paper_s.values())) if paper_hp and None not in paper_s.values() else None
            ),
            "free-bound": (bound or {}).get("seconds"),
            **export_s,
            "colmap": secs(["colmap_reference"]),
            "evaluate": secs(["evaluate"]),
        },
        "guard": guard,
        "guard_both": other_rule_decision(guard, "both"),
        "guard_reference": reference_guard,
        "bound": {k: v for k, v in (bound or {}).items() if k != "metrics"} or None,
        "adapt": adapt_info,
        "stage_compute_s": compute_s,
        "stages": {
            "pass1": run1["stages"],
            "pass2": run2["stages"],
            **{row: run["stages"] for row, run in export_runs.items()},
            "pass3": run3["stages"],
        },
        "failed": sorted(
            {
                n
                for run in (run1, run2, *export_runs.values(), run3)
                for n, r in run["stages"].items()
                if r["state"] == "failed"
            }
        ),
        "wall_s": time.perf_counter() - t0,
    }


def unguarded_predictions(layout: Any, scene: str) -> Any:
    """The predict stage's output (all views; the adapted model's after the unguarded pass), or None."""
    from selfgeom.artifacts.predictions import read_predictions
    from selfgeom.errors import ArtifactError

    try:
        return read_predictions(layout, scene, "predict").to_output()
    except (ArtifactError, OSError):
        return None


def free_parameter_bound(
    config: Any, layout: Any, scene: str, manifest: Any, *, adapted: Any = None
) -> dict[str, Any] | None:
    """The objective's ceiling on one scene (:func:`selfgeom.tta.bound.best_of_starts`: the adapt
    stage's TTA terms over free per-view pose, focal and depth, L-BFGS, every usable pair, from the
    baseline and, where given, from the adapted model's predictions; the start kept by the matches'
    consistency, not by GT), scored like the other rows (the evaluate stage's preset and modes, less
    the recon ones); each start's consistency and pose AUC@30 are recorded."""
    import torch

    from selfgeom.artifacts.filter import read_filtered
    from selfgeom.artifacts.predictions import read_predictions
    from selfgeom.eval.gt import ground_truth_from_manifest
    from selfgeom.eval.scene import PredictedScene, evaluate_scene
    from selfgeom.models.registry import get_adapter, weights_path
    from selfgeom.stages.model_inputs import load_scene_inputs, match_pairs
    from selfgeom.tta.bound import best_of_starts
    from selfgeom.tta.objectives import TTAScene

    cache = _bound_cache_path(config, layout, scene, adapted is not None)
    if cache is not None and cache.is_file():
        return {**json.loads(cache.read_text(encoding="utf-8")), "cached": C.record_path(cache)}
    try:
        adapter = get_adapter(config.adapt.model, weights=weights_path(config.adapt.model, config.adapt.weights))
        inputs, images, names = load_scene_inputs(layout, scene, adapter)
        baseline = read_predictions(layout, scene, "baseline").to_output()
        pairs = match_pairs(read_filtered(layout, scene), inputs.input_hw, inputs.original_hw)
    except OSError as exc:  # an upstream stage failed: no row
        return {"error": f"{type(exc).__name__}: {exc}"}
    t0 = time.perf_counter()
    tta_scene = TTAScene(scene=scene, view_names=names, pairs=tuple(pairs), images=images)
    starts = {"baseline": baseline} | ({} if adapted is None else {"adapted": adapted})
    with torch.random.fork_rng(devices=[]):
        found = best_of_starts(inputs, tta_scene, baseline, config.adapt.tta, FreeParameterConfig(), starts)
    seconds = time.perf_counter() - t0
    modes = [m for m in config.evaluate.modes if not m.startswith("recon")]
    gt = ground_truth_from_manifest(manifest, with_geometry=False, with_depth="depth" in modes)
    preset = config.evaluate.preset or (manifest.gt.eval_preset if manifest.gt else None) or "synthetic"

    def score(p: Any, modes: Sequence[str]) -> dict[str, float]:
        ev = evaluate_scene(
            PredictedScene(
                cam_from_world=p.cam_from_world.double().numpy(), K=p.K.double().numpy(), depth=p.depth.double().numpy()
            ),
            gt,
            preset,
            modes=modes,
        )
        return {f"{mode}/{k}": float(v) for mode, vals in ev.metrics.items() for k, v in vals.items()}

    res = found.best
    metrics = score(res.prediction, modes)
    per_start = {
        name: {
            "consistency_px": found.consistency_px[name],
            "pose/auc30": metrics["pose/auc30"]
            if name == found.chosen and "pose/auc30" in metrics
            else score(r.prediction, ["pose"])["pose/auc30"],
            "metric_start": r.metric_start,
            "metric_end": r.metric_end,
        }
        for name, r in found.results.items()
    }
    out = {
        "metrics": metrics,
        "seconds": seconds,
        "metric_start": res.metric_start,
        "metric_end": res.metric_end,
        "start": found.chosen,
        "starts": per_start,
    }
    if cache is not None:
        from selfgeom.schemas.artifacts import atomic_write_bytes

        atomic_write_bytes(cache, json.dumps(out, indent=1).encode())
    return out


BOUND_SOURCES = ("tta", "geometry", "eval")
"""Subpackages of selfgeom whose sources (the bound's objective, its geometry and the scoring) are part
of the bound's cache key."""


def _bound_cache_path(config: Any, layout: Any, scene: str, with_adapted: bool) -> Path | None:
    """Where the bound of ``scene`` is cached in the work dir, keyed by what it reads (the baseline's and
    the filter's stage keys and, with the adapted start, the adapt stage's key and the predict config
    less its guard fields), the TTA and bound configs, the evaluation modes and the sources of
    :data:`BOUND_SOURCES`; None without those markers. A rerun that changes only the guard reuses it
    (the bound takes about 2 min per suite scene)."""
    import hashlib

    import selfgeom
    from selfgeom.pipeline.store import read_marker

    keys = []
    for stage in ("baseline", "filter", *(("adapt",) if with_adapted else ())):
        marker = read_marker(layout, scene, stage)
        if marker is None:
            return None
        keys.append(marker.key)
    src = Path(selfgeom.__file__).parent
    parts = {
        "stage_keys": keys,
        "tta": config.adapt.tta.to_dict(),
        "predict": {k: v for k, v in config.predict.to_dict().items() if not k.startswith("guard")},
        "bound": FreeParameterConfig().to_dict(),
        "modes": [m for m in config.evaluate.modes if not m.startswith("recon")],
        "eval_preset": config.evaluate.preset,
        "code": [
            hashlib.sha256(f.read_bytes()).hexdigest() for d in BOUND_SOURCES for f in sorted((src / d).rglob("*.py"))
        ],
    }
    digest = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:24]
    return Path(layout.root) / "_bound" / f"{scene}-{digest}.json"


def other_rule_decision(guard: Mapping[str, Any] | None, rule: str) -> dict[str, Any] | None:
    """What held-out rule ``rule`` (:data:`selfgeom.tta.guard.GuardRule`) decides on the medians the
    guard recorded, for scoring the rules side by side on the same adapted model."""
    from selfgeom.tta.guard import rule_accepts

    keys = ("mvc_base", "mvc_adapted", "ec_base", "ec_adapted")
    if not guard or not guard.get("checked") or any(guard.get(k) is None for k in keys):
        return None
    m_b, m_a, e_b, e_a = (float(guard[k]) for k in keys)
    return {"checked": True, "accepted": rule_accepts(rule, m_b, m_a, e_b, e_a), "rule": rule}


def with_reference_signal(scenes: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """``scenes`` with ``guard_signal_reference``: what ``predict.guard_signal="reference"`` decides, the
    COLMAP-agreement verdict where the reference registered enough views, else the held-out one
    (the ``combined`` rule on the recorded medians), and ``guard_holdout``: the held-out verdict alone."""
    out = []
    for s in scenes:
        ref = s.get("guard_reference") or {}
        holdout = other_rule_decision(s.get("guard"), "combined")
        out.append({**s, "guard_signal_reference": ref if ref.get("checked") else holdout, "guard_holdout": holdout})
    return out


def with_bundle_signals(scenes: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """``scenes`` with ``guard_consensus`` and ``guard_support``: the bundle-adjustment verdicts
    (:func:`selfgeom.tta.guard.consensus_decision`, :func:`~selfgeom.tta.guard.support_decision`) on
    the scenes where they decided, else None (not scored)."""
    out = []
    for s in scenes:
        g = s.get("guard") or {}
        out.append({**s, **{f"guard_{k}": g if g.get("signal") == k else None for k in ("consensus", "support")}})
    return out


def with_reference_any(scenes: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """``scenes`` with ``guard_reference_any``: the COLMAP-agreement verdict wherever the reference
    registered 3 or more views, also below :data:`REFERENCE_MIN_REGISTERED` (to measure that threshold)."""
    out = []
    for s in scenes:
        ref = s.get("guard_reference") or {}
        verdict = ref if ref.get("checked") else ref.get("below_threshold")
        out.append({**s, "guard_reference_any": {"checked": True, **verdict} if verdict else None})
    return out


def reference_guard_decision(layout: Any, scene: str) -> dict[str, Any] | None:
    """The COLMAP-agreement guard signal (:func:`selfgeom.tta.guard.reference_decision`) on the
    baseline and the unguarded adapted predictions, where the reference registered enough views."""
    import torch

    from selfgeom.artifacts.colmap_reference import read_colmap_reference
    from selfgeom.artifacts.ingest import read_manifest
    from selfgeom.artifacts.predictions import read_predictions
    from selfgeom.errors import ArtifactError
    from selfgeom.eval.reference import predictions_from_reconstruction
    from selfgeom.tta.guard import reference_decision

    try:
        reference = read_colmap_reference(layout, scene)
        base = read_predictions(layout, scene, "baseline").to_output()
        adapted = read_predictions(layout, scene, "predict").to_output()
    except (ArtifactError, OSError):
        return None
    names = read_manifest(layout, scene).view_names
    poses = predictions_from_reconstruction(reference.reconstruction, names)
    out: dict[str, Any] = {"registered": poses.num_registered, "views": len(names)}
    if poses.num_registered < 3:
        return {"checked": False, **out}
    with torch.no_grad():
        d = reference_decision(poses.cam_from_world, poses.indices, base, adapted)
    verdict = {"accepted": d.accepted, "reason": d.reason}
    if poses.registration_ratio < REFERENCE_MIN_REGISTERED:
        # what the agreement would decide with fewer views registered: recorded to measure the threshold
        return {"checked": False, **out, "below_threshold": verdict}
    return {"checked": True, **out, **verdict}


def da3_timing(
    config: Any, scene: str, *, long_side: int, iterations: int, full_iterations: int = 50
) -> dict[str, Any]:
    """Timing-only DA3-small (random weights) on a scene already run: baseline forward + ``iterations`` TTA steps."""
    import torch

    from selfgeom.artifacts.filter import read_filtered
    from selfgeom.artifacts.select_views import read_selected_views
    from selfgeom.models.registry import get_adapter
    from selfgeom.stages.model_inputs import load_scene_inputs, match_pairs
    from selfgeom.tta.config import TTAConfig
    from selfgeom.tta.loop import run_tta
    from selfgeom.tta.objectives import TTAScene

    layout = config.layout()
    adapter = get_adapter("da3-small", random_init=True, long_side=long_side)
    inputs, images, names = load_scene_inputs(layout, scene, adapter)
    t0 = time.perf_counter()
    with torch.no_grad():
        baseline = adapter(inputs)
    forward_s = time.perf_counter() - t0
    pairs = match_pairs(read_filtered(layout, scene), inputs.input_hw, inputs.original_hw)
    # Random cameras make the per-iteration re-filter reject every match (each step would be skipped
    # before its backward passes): keep the filter stage's matches.
    # ... and every pixel warps out of view (no valid photometric pixel, a NaN loss): no PC loss either.
    tta_cfg = TTAConfig.preset(
        "paper", optim={"iterations": iterations}, refilter=False, losses={"use_pc": False}, fan={"max_views": 6}
    )
    # sg-tiny's GRV target (select_views): DA3's random cameras would pick one without matched neighbours
    target = read_selected_views(layout, scene).target
    tta_scene = TTAScene(scene=scene, view_names=names, pairs=tuple(pairs), images=images, target=target)
    result = run_tta(adapter, inputs, tta_scene, tta_cfg, baseline=baseline)
    times = [r["time_s"] for r in result.history]
    done = [r["time_s"] for r in result.history[1:] if r["skipped"] is None]  # the first is a warm-up
    per_it = C.median(done) if done else float("nan")
    return {
        "model": "da3-small (random weights)",
        "input_hw": list(inputs.input_hw),
        "views": inputs.n_views,
        "baseline_forward_s": forward_s,
        "measured_iterations": len(result.history),
        "skipped_iterations": sum(r["skipped"] is not None for r in result.history),
        "skip_reasons": [r["skipped"] for r in result.history],
        "timings": result.timings,
        "iteration_s": times,
        "s_per_iteration": per_it,
        "extrapolated_total_s": result.timings["init_s"] + result.timings["fan_s"] + per_it * full_iterations,
        "extrapolated_iterations": full_iterations,
    }


def suite_summary(scenes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per row: mean metrics over scenes that have them, mean time, scene count; guard acceptance."""
    out: dict[str, Any] = {}
    for row in ROWS:
        per = [s["metrics"].get(row) for s in scenes if s["metrics"].get(row)]
        out[row] = {
            "metrics": C.mean_metrics(per),
            "n_scenes": len(per),
            "time_s": C.mean(s["time_s"].get(row) for s in scenes),
        }
    decided = [s["guard"] for s in scenes if s.get("guard") and s["guard"].get("checked")]
    out["guard_accepted"] = sum(bool(g["accepted"]) for g in decided)
    out["guard_checked"] = len(decided)
    out["guard_vs_gt"] = guard_vs_gt(scenes)
    out["guard_reference_vs_gt"] = guard_vs_gt(scenes, guard_key="guard_reference")
    out["guard_both_vs_gt"] = guard_vs_gt(scenes, guard_key="guard_both")
    out["guard_signal_reference_vs_gt"] = guard_vs_gt(with_reference_signal(scenes), guard_key="guard_signal_reference")
    out["guard_reference_any_vs_gt"] = guard_vs_gt(with_reference_any(scenes), guard_key="guard_reference_any")
    bundle = with_bundle_signals(scenes)
    out["guard_consensus_vs_gt"] = guard_vs_gt(bundle, guard_key="guard_consensus")
    out["guard_support_vs_gt"] = guard_vs_gt(bundle, guard_key="guard_support")
    out["guard_holdout_vs_gt"] = guard_vs_gt(with_reference_signal(scenes), guard_key="guard_holdout")
    out["bound_recovered"] = bound_recovered(out)
    return out


def bound_recovered(summary: Mapping[str, Any], key: str = "pose/auc30") -> dict[str, float | None]:
    """Share of the free-parameter bound's mean gain over the baseline that each TTA row reaches."""
    base = summary["baseline"]["metrics"].get(key)
    bound = summary["free-bound"]["metrics"].get(key)
    out: dict[str, float | None] = {"bound_gain": None if base is None or bound is None else bound - base}
    for row in ("self-geometry", "self-geometry+guard"):
        v = summary[row]["metrics"].get(key)
        gain = out["bound_gain"]
        out[row] = None if v is None or base is None or not gain or gain <= 0 else (v - base) / gain
    return out


def guard_vs_gt(
    scenes: Sequence[Mapping[str, Any]], key: str = "pose/auc30", guard_key: str = "guard"
) -> dict[str, Any]:
    """How the guard's GT-free decisions compare with GT ``key`` (higher is better) on the checked scenes.

    ``accepted_gain`` / ``accepted_loss`` / ``rejected_gain`` / ``rejected_loss`` / ``ties``: scene counts
    by decision and by the sign of (+Self-Geometry - baseline); ``right``: accepted gains plus rejected
    losses; ``oracle``: the mean over these scenes of the better of the two (GT picks: the bound for any
    guard), next to the means of ``baseline``, ``self-geometry`` and ``guard``.
    """
    counts = dict.fromkeys(("accepted_gain", "accepted_loss", "rejected_gain", "rejected_loss", "ties"), 0)
    base, adapted, guarded, oracle = [], [], [], []
    for s in scenes:
        g, m = s.get(guard_key) or {}, s["metrics"]
        b, a = (m.get("baseline") or {}).get(key), (m.get("self-geometry") or {}).get(key)
        if not g.get("checked") or b is None or a is None:
            continue
        decision = "accepted" if g["accepted"] else "rejected"
        if a == b:
            counts["ties"] += 1
        else:
            counts[f"{decision}_{'gain' if a > b else 'loss'}"] += 1
        base.append(b)
        adapted.append(a)
        guarded.append(a if g["accepted"] else b)
        oracle.append(max(a, b))
    return {
        "metric": key,
        "signal": guard_key,
        "n_scenes": len(base),
        **counts,
        "right": counts["accepted_gain"] + counts["rejected_loss"],
        "baseline": C.mean(base),
        "self-geometry": C.mean(adapted),
        "guard": C.mean(guarded),
        "oracle": C.mean(oracle),
    }


def table_rows(summary: Mapping[str, Any], da3: Mapping[str, Any] | None = None) -> list[list[str]]:
    base = summary["baseline"]["metrics"]
    rows = []
    for row in ROWS:
        r = summary[row]
        if not r["n_scenes"]:
            continue
        cells = C.metric_cells(r["metrics"], None if row in ABSOLUTE_ROWS else base)
        rows.append([ROW_LABELS[row], str(r["n_scenes"]), *cells, C.fmt(r["time_s"], 1)])
    if da3 is not None and "error" not in da3:
        rows.append(
            [
                f"DA3-small rnd (timing, {da3['measured_iterations']} it. -> 50)",
                "1",
                *["-"] * len(C.METRIC_COLUMNS),
                C.fmt(da3["extrapolated_total_s"], 1),
            ]
        )
    return rows


def guard_vs_gt_line(v: Mapping[str, Any]) -> str:
    """One sentence of :func:`guard_vs_gt`'s record."""
    if not v["n_scenes"]:
        return "guard vs GT: no checked scene has both rows"
    return (
        f"guard vs GT {v['metric']} on {v['n_scenes']} checked scenes: right on {v['right']} "
        f"(kept {v['accepted_gain']} gains, dropped {v['rejected_loss']} losses), wrong on "
        f"{v['accepted_loss'] + v['rejected_gain']} (kept {v['accepted_loss']} losses, dropped "
        f"{v['rejected_gain']} gains), {v['ties']} ties; mean baseline {C.fmt(v['baseline'])}, "
        f"+SG {C.fmt(v['self-geometry'])}, guard {C.fmt(v['guard'])}, GT-picked best of the two "
        f"{C.fmt(v['oracle'])}"
    )


ABSOLUTE_ROWS = ("baseline", "colmap")
"""Rows printed without the change vs the baseline."""

HEADERS = ["method", "scenes", *[c[0] for c in C.METRIC_COLUMNS], "time/scene s"]


def run(
    specs: Sequence[Mapping[str, Any]],
    real: Sequence[Path],
    datasets: Sequence[tuple[Path, str | None]],
    work: Path,
    *,
    iterations: int | None,
    real_image_scale: float,
    da3: bool,
    da3_long_side: int,
    da3_iterations: int,
    num_sample_points: int,
    recon: bool = False,
    paper_hp: bool = True,
    matcher: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Run every suite; returns the JSON payload (without the machine record)."""
    from selfgeom.datasets.registry import load_from_config, scene_names
    from selfgeom.pipeline.config import dataset_from_path

    suites: dict[str, list[dict[str, Any]]] = {}
    cfg = base_config(
        work / "synthetic",
        iterations=iterations,
        num_sample_points=num_sample_points,
        recon=recon,
        matcher=matcher,
    )
    for spec in specs:
        manifest = C.synthetic_manifest(spec)
        res = run_scene_rows(cfg, manifest, paper_hp=paper_hp)
        res["spec"] = dict(spec)
        suites.setdefault("synthetic", []).append(res)
    sources = [(p, None, "real", True) for p in real] + [(p, k, f"dataset:{p.name}", False) for p, k in datasets]
    for path, kind, suite, is_real in sources:
        dcfg = dataset_from_path(path, kind)
        rcfg = base_config(
            work / suite.replace(":", "_"),
            iterations=iterations,
            real=is_real,
            image_scale=real_image_scale,
            num_sample_points=num_sample_points,
            matcher=matcher,
        )
        for name in scene_names(dcfg):
            manifest = load_from_config(dcfg, name)
            res = run_scene_rows(rcfg, manifest, paper_hp=paper_hp)
            res["source"] = C.record_path(path)
            suites.setdefault(suite, []).append(res)
    da3_row = None
    if da3 and suites.get("synthetic"):
        try:
            da3_row = da3_timing(
                cfg, suites["synthetic"][0]["scene"], long_side=da3_long_side, iterations=da3_iterations
            )
        except Exception as exc:  # noqa: BLE001 - a timing-only row must not lose the suites' results
            da3_row = {"error": f"{type(exc).__name__}: {exc}"}
    return {
        "suites": {name: {"scenes": scenes, "summary": suite_summary(scenes)} for name, scenes in suites.items()},
        "da3_small_timing": da3_row,
    }


def merge_runs(primary: Mapping[str, Any], other: Mapping[str, Any], command: str) -> dict[str, Any]:
    """``primary``'s record with ``other``'s suites added (a second run of the same commit, e.g. the real
    scenes run apart: ``command``), named in ``merged_from``; the machine and config heads stay primary's."""
    if primary["machine"].get("git") != other["machine"].get("git"):
        raise SystemExit(f"--merge: the runs are of different commits ({primary['machine'].get('git')} vs "
                         f"{other['machine'].get('git')})")  # fmt: skip
    config = dict(primary["config"])
    config["real_scenes"] = [*config.get("real_scenes", []), *other["config"].get("real_scenes", [])]
    merged = {"suites": sorted(other["suites"]), "command": command, "wall_s": other["wall_s"]}
    return {
        **primary,
        "config": config,
        "suites": {**primary["suites"], **other["suites"]},
        "merged_from": [*primary.get("merged_from", []), merged],
    }


def matcher_changes(backend: str | None, options: Sequence[str]) -> dict[str, Any]:
    """The MatcherConfig changes of ``--matcher-backend`` and ``--matcher-option FIELD=VALUE`` (JSON values)."""
    changes: dict[str, Any] = {} if backend is None else {"backend": backend}
    for option in options:
        field, sep, value = option.partition("=")
        if not sep or not field:
            raise SystemExit(f"--matcher-option {option!r}: expected FIELD=VALUE, e.g. filter_threshold=0.7")
        try:
            changes[field] = json.loads(value)
        except json.JSONDecodeError:
            changes[field] = value
    return changes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--small", action="store_true", help="2 synthetic scenes, templeSparseRing only, 10 TTA iterations"
    )
    parser.add_argument("--scenes", type=int, default=10, help="synthetic scenes (indoor/outdoor alternating)")
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--iterations", type=int, default=None, help="TTA iterations (default: the sg-tiny preset's)")
    parser.add_argument("--real", type=Path, default=C.REAL_ROOT, help="directory of real scenes (skipped if absent)")
    parser.add_argument(
        "--real-image-scale", type=float, default=1.0, help="matcher image scale on real scenes (1024 px limit after)"
    )
    parser.add_argument("--dataset", type=Path, action="append", default=[], help="extra dataset directory")
    parser.add_argument("--dataset-kind", default=None, help="loader kind of --dataset (default: detected)")
    parser.add_argument("--no-da3", action="store_true", help="skip the DA3-small timing row")
    parser.add_argument("--da3-long-side", type=int, default=224)
    parser.add_argument("--da3-iterations", type=int, default=3)
    parser.add_argument("--num-sample-points", type=int, default=100_000)
    parser.add_argument("--recon", action="store_true", help="also F1 (TSDF fusion: minutes per scene on 2 cores)")
    parser.add_argument("--no-paper-hp", action="store_true", help="skip the paper lr / rank row (pass 3)")
    parser.add_argument(
        "--matcher-backend",
        choices=("sift", "lightglue"),
        default=None,
        help="match backend instead of the default (a comparison run; write it with --out elsewhere)",
    )
    parser.add_argument(
        "--matcher-option",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a MatcherConfig field to change (JSON value), e.g. filter_threshold=0.7; repeatable (comparison runs)",
    )
    parser.add_argument("--work", type=Path, default=C.CACHE / "quality")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--merge", type=Path, nargs=2, metavar=("PRIMARY", "OTHER"), default=None,
        help="run nothing: write PRIMARY's record with OTHER's suites (a run of the same commit) to --out",
    )  # fmt: skip
    parser.add_argument("--merge-command", default="", help="--merge: the command that produced OTHER")
    args = parser.parse_args(argv)
    if args.merge:
        primary, other = (json.loads(p.read_text(encoding="utf-8")) for p in args.merge)
        path = C.write_json("bench_quality", merge_runs(primary, other, args.merge_command), args.out)
        print(f"wrote {path}")
        return 0
    matcher = matcher_changes(args.matcher_backend, args.matcher_option)
    threads = C.pin_threads(1)
    n_scenes, iterations = args.scenes, args.iterations
    real = sorted(p for p in args.real.iterdir() if p.is_dir()) if args.real.is_dir() else []
    if args.small:
        n_scenes, iterations = 2, iterations or 10
        real = [p for p in real if p.name == "templeSparseRing"]
    specs = C.synthetic_suite(n_scenes, n_views=args.views)
    t0 = time.perf_counter()
    payload = run(
        specs,
        real,
        [(p, args.dataset_kind) for p in args.dataset],
        args.work,
        iterations=iterations,
        real_image_scale=args.real_image_scale,
        da3=not args.no_da3,
        da3_long_side=args.da3_long_side,
        da3_iterations=args.da3_iterations,
        num_sample_points=args.num_sample_points,
        recon=args.recon,
        paper_hp=not args.no_paper_hp,
        matcher=matcher,
    )
    wall = time.perf_counter() - t0
    for name, suite in payload["suites"].items():
        C.print_table(
            f"bench_quality: {name} ({len(suite['scenes'])} scenes)",
            HEADERS,
            table_rows(suite["summary"], payload["da3_small_timing"] if name == "synthetic" else None),
        )
        s = suite["summary"]
        print(f"  guard kept the adapted model on {s['guard_accepted']} of {s['guard_checked']} checked scenes")
        print(f"  {guard_vs_gt_line(s['guard_vs_gt'])}")
        print(f"  COLMAP-agreement signal: {guard_vs_gt_line(s['guard_reference_vs_gt'])}")
        print(f"  COLMAP agreement, any >= 3 registered: {guard_vs_gt_line(s['guard_reference_any_vs_gt'])}")
        print(f"  guard_signal=reference: {guard_vs_gt_line(s['guard_signal_reference_vs_gt'])}")
        print(f"  consensus signal where it decided: {guard_vs_gt_line(s['guard_consensus_vs_gt'])}")
        print(f"  support signal where it decided: {guard_vs_gt_line(s['guard_support_vs_gt'])}")
        print(f"  held-out residuals alone: {guard_vs_gt_line(s['guard_holdout_vs_gt'])}")
        print(f"  share of the free-parameter bound's AUC@30 gain reached: {s['bound_recovered']}")
    head = {
        **C.suite_head(
            "bench_quality",
            args.small,
            specs,
            tta_preset="sg-tiny",
            paper_hp=PAPER_HP if not args.no_paper_hp else None,
            iterations=base_config(args.work, iterations=iterations).adapt.tta.optim.iterations,
            views=args.views,
            synthetic_hw=[specs[0]["height"], specs[0]["width"]] if specs else None,
            gt_points=specs[0]["gt_points"] if specs else None,
            num_sample_points=args.num_sample_points,
            eval_modes=list(C.RECON_MODES if args.recon else C.FAST_MODES),
            real_image_scale=args.real_image_scale,
            matcher_backend=base_config(args.work, matcher=matcher).matcher.backend,
            matcher_changes=matcher,
            torch_threads=threads,
            da3={"long_side": args.da3_long_side, "iterations": args.da3_iterations, "tta_preset": "paper"},
            free_parameter_bound=FreeParameterConfig().to_dict(),
            real_scenes=[C.record_path(p) for p in real],
            datasets=[C.record_path(p) for p in args.dataset],
        ),
        "columns": [list(c) for c in C.METRIC_COLUMNS],
    }
    return C.write_result("bench_quality", head, payload, wall_s=wall, out=args.out)


if __name__ == "__main__":
    sys.exit(main())
