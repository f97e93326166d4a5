"""End to end: ingest -> baseline -> match -> filter -> select_views -> adapt -> predict with the
shipped sg-tiny on the shipped synthetic sample scene (data/sample_scene: 12 views of an indoor
orbit at 192x144, exact GT), ``sg-tiny`` TTA preset, then GT evaluation.

What this asserts, and why (numbers measured with the weights shipped on 2026-12-21, the
fifth release, whose matches are refined on a stride-4 grid, on this project's AMD EPYC CI-kind
machine):

- the method improves the model's depth against GT, but on this scene it costs pose accuracy:
  with the guard off, depth AbsRel (Sim(3)-aligned, DA3 protocol) 0.427 -> 0.399 (0.93x) while
  pose AUC@30 falls 0.221 -> 0.137 (0.62x; median relative rotation error 25.5 -> 32.4 deg);
  AUC@3 is 0 before and after. The paper's lr 5e-5 / LoRA r 64 loses the same (0.144), lr 3e-4
  too (0.136). Earlier releases: the fourth kept its poses (0.226 -> 0.213, AbsRel 0.87x), the
  third gained them (0.160 -> 0.333). The bounds: AbsRel at most 0.95x and AUC@30 at least 0.5x
  the baseline's; the repeated view subsets' EC falls (2.05 -> 1.54 px);
- the no-regression guard is wired in: it compares held-out pairs (here held-out
  median MVC 3.30 -> 3.07 px and EC 1.01 -> 0.55 px, so it accepts the adaptation that lost pose
  accuracy: a known limit of the residual-based guard) and the written predictions are bit for bit
  those of its choice (the adapted or, when it rejects, the baseline's);
- breaking the method is caught: with a zero objective every gradient is 0, LoRA's B stays 0, the
  adapted model *is* the baseline (tests/tta/test_loop.py shows zero-B LoRA reproduces it bit for
  bit), so the iterations that repeat a view subset repeat its EC exactly and the AbsRel bound fails.

On held-out synthetic scenes the picture is mixed (benchmarks/RESULTS.md); this scene is the
embedded default the demo runs on.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from selfgeom.datasets.registry import load_synthetic
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.scene import PredictedScene, evaluate_scene
from selfgeom.matching.base import MatcherConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.resources import sample_scene_dir
from selfgeom.stages.adapt import AdaptConfig, read_history, run_adapt
from selfgeom.stages.baseline import BaselineConfig, read_predictions, run_baseline
from selfgeom.stages.filter import FilterStageConfig, run_filter
from selfgeom.stages.ingest import IngestConfig, ingest, read_manifest
from selfgeom.stages.match import match
from selfgeom.stages.predict import GUARD_FILE, PredictConfig, run_predict
from selfgeom.stages.select_views import SelectViewsConfig, run_select_views

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ABS_REL_RATIO = 0.95
"""Adapted AbsRel must be at most this share of the baseline's (measured 0.399 / 0.427 = 0.93)."""
AUC30_FLOOR = 0.5
"""Adapted AUC@30 must be at least this share of the baseline's (measured 0.137 / 0.221 = 0.62)."""


def _prepare(root: Path) -> tuple[RunLayout, str]:
    manifest = load_synthetic(sample_scene_dir())
    layout, scene = RunLayout(root), manifest.scene_id
    ingest(IngestConfig(), layout, manifest)
    run_baseline(BaselineConfig(), layout, scene)
    match(MatcherConfig(backend="sift"), layout, scene)
    run_filter(FilterStageConfig(), layout, scene)
    run_select_views(SelectViewsConfig(), layout, scene)
    return layout, scene


def _gt_metrics(layout: RunLayout, scene: str, stage: str) -> dict[str, float]:
    p = read_predictions(layout, scene, stage)
    gt = ground_truth_from_manifest(read_manifest(layout, scene), with_geometry=False)
    r = evaluate_scene(
        PredictedScene(cam_from_world=p.cam_from_world, K=p.K, depth=p.depth),
        gt,
        "synthetic",
        modes=("pose", "sim3", "depth"),
    )
    e = r.pose_errors
    return {
        "auc03": r.metrics["pose"]["auc03"],
        "auc30": r.metrics["pose"]["auc30"],
        "abs_rel": r.metrics["depth"]["abs_rel"],
        "rot_med_deg": float(np.median(e.rotation_deg)),
        "trans_med_deg": float(np.median(e.translation_deg)),
    }


def _repeated_subset_ec(layout: RunLayout, scene: str) -> tuple[float, float]:
    """Mean raw EC of the first and the last run of every view subset the sampler repeated."""
    rows = [
        r for r in read_history(layout, scene).to_pylist() if r["skipped"] is None and not math.isnan(r["raw_ec_px"])
    ]
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    for r in rows:
        first.setdefault(r["views"], r["raw_ec_px"])
        last[r["views"]] = r["raw_ec_px"]
    keys = [k for k in first if sum(r["views"] == k for r in rows) > 1]
    assert keys, "no view subset was sampled twice"
    return float(np.mean([first[k] for k in keys])), float(np.mean([last[k] for k in keys]))


def test_self_geometry_end_to_end_on_sg_tiny(tmp_path, capsys) -> None:
    layout, scene = _prepare(tmp_path / "run")
    run_adapt(AdaptConfig.preset("sg-tiny"), layout, scene)
    run_predict(PredictConfig(guard=False), layout, scene)
    first, last = _repeated_subset_ec(layout, scene)
    base, final = _gt_metrics(layout, scene, "baseline"), _gt_metrics(layout, scene, "predict")
    adapted = read_predictions(layout, scene, "predict")
    adapted_cams, adapted_depth = np.array(adapted.cam_from_world), np.array(adapted.depth)
    run_predict(PredictConfig(), layout, scene)
    guard = json.loads(layout.stage_file(scene, "predict", GUARD_FILE).read_text())
    with capsys.disabled():
        print(f"\nEC on repeated view subsets {first:.2f} -> {last:.2f} px; guard {guard}")
        print(f"GT baseline {base}\nGT adapted  {final}")
    assert last < first
    assert final["auc30"] >= AUC30_FLOOR * base["auc30"] and base["auc30"] > 0
    assert final["abs_rel"] <= ABS_REL_RATIO * base["abs_rel"]
    assert guard["checked"] and guard["n_matches"] > 0
    written = read_predictions(layout, scene, "predict")
    if guard["source"] == "baseline":
        kept = read_predictions(layout, scene, "baseline")
        expected_cams, expected_depth = np.array(kept.cam_from_world), np.array(kept.depth)
    else:
        expected_cams, expected_depth = adapted_cams, adapted_depth
    assert guard["accepted"] == (guard["source"] == "adapted")
    assert np.array_equal(np.array(written.cam_from_world), expected_cams)
    assert np.array_equal(np.array(written.depth), expected_depth)
