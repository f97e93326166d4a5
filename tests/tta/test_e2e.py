"""End to end: ingest -> baseline -> match -> filter -> select_views -> adapt -> predict with the
shipped sg-tiny on the shipped synthetic sample scene (data/sample_scene: 12 views of an indoor
orbit at 192x144, exact GT), ``sg-tiny`` TTA preset, then GT evaluation.

What this asserts, and why (measured with the fifth sg-tiny release and the preset's recipe: all
views every iteration, every training pair supervised, the kept state chosen on one fixed batch,
re-estimated Huber deltas, 100 iterations):

- the method improves the model's poses and depth against GT: pose AUC@30 0.221 -> 0.391 with one
  torch thread and 0.221 -> 0.340 with two (the trajectory of an adaptation is chaotic in the
  last bits of its floats, so threads and CPUs land on different states of similar quality; over six
  TTA seeds with one thread, benchmarks/bench_demo_matchers.py: 0.285-0.672, every one kept), and
  depth AbsRel (Sim(3)-aligned, DA3 protocol) 0.427 -> 0.319 / 0.339. The bounds: AUC@30 at
  least 1.2x and AbsRel at most 0.95x the baseline's. With the recipe of the previous preset (the
  paper's target-source pairs and per-iteration view subsets, 50 iterations) this scene lost pose
  accuracy (0.221 -> 0.092) and the guard rejected it;
- the no-regression guard is wired in and keeps the adaptation: by its default signal, the
  bundle adjustments of the matches from either model's cameras agree (AUC@30 0.98 between them)
  and the adapted poses agree better with them (0.18 -> 0.40; one thread, GT AUC@30 0.221 -> 0.483
  on that machine); the held-out medians fall too (MVC 3.30 -> 2.16 / 2.65 / 3.03 px, EC 1.01 ->
  0.50 / 0.37 / 0.53 px over three runs); the written predictions are bit for bit those of its choice;
- breaking the method is caught: with a zero objective every gradient is 0, LoRA's B stays 0, the
  adapted model *is* the baseline (tests/tta/test_loop.py shows zero-B LoRA reproduces it bit for
  bit), and both the AUC@30 and the AbsRel bounds fail.

Run it with ``torch.set_num_threads(2)`` too (``SELFGEOM_E2E_THREADS=2``): the bounds hold for both.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from selfgeom.artifacts.adapt import read_adapt_result, read_history
from selfgeom.artifacts.ingest import read_manifest
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.datasets.registry import load_synthetic
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.scene import PredictedScene, evaluate_scene
from selfgeom.matching.base import MatcherConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.resources import sample_scene_dir
from selfgeom.stages.adapt import AdaptConfig, run_adapt
from selfgeom.stages.baseline import BaselineConfig, run_baseline
from selfgeom.stages.filter import FilterStageConfig, run_filter
from selfgeom.stages.ingest import IngestConfig, ingest
from selfgeom.stages.match import match
from selfgeom.stages.predict import PredictConfig, run_predict
from selfgeom.stages.select_views import SelectViewsConfig, run_select_views


@pytest.fixture(scope="module", autouse=True)
def e2e_threads():
    """torch threads for the module: ``SELFGEOM_E2E_THREADS`` (default 1)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(os.environ.get("SELFGEOM_E2E_THREADS", "1")))
    yield
    torch.set_num_threads(before)


ABS_REL_RATIO = 0.95
"""Adapted AbsRel must be at most this share of the baseline's (measured 0.75x / 0.79x with 1 / 2 threads)."""
AUC30_GAIN = 1.2
"""Adapted AUC@30 must be at least this multiple of the baseline's (measured 1.77x / 1.54x with 1 / 2 threads)."""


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


def _fixed_batch_consistency(layout: RunLayout, scene: str) -> tuple[float, float]:
    """The fixed batch's consistency (px) of the initial LoRA (iteration 0) and of the kept state."""
    rows = read_history(layout, scene).to_pylist()
    first = rows[0]["select_metric"]
    kept = read_adapt_result(layout, scene).best_metric
    assert first is not None and not math.isnan(first) and kept is not None
    return float(first), float(kept)


def test_self_geometry_end_to_end_on_sg_tiny(tmp_path, capsys) -> None:
    layout, scene = _prepare(tmp_path / "run")
    run_adapt(AdaptConfig.preset("sg-tiny"), layout, scene)
    run_predict(PredictConfig(guard=False), layout, scene)
    first, last = _fixed_batch_consistency(layout, scene)
    base, final = _gt_metrics(layout, scene, "baseline"), _gt_metrics(layout, scene, "predict")
    adapted = read_predictions(layout, scene, "predict")
    adapted_cams, adapted_depth = np.array(adapted.cam_from_world), np.array(adapted.depth)
    run_predict(PredictConfig(), layout, scene)
    guard = json.loads(layout.guard(scene).read_text())
    with capsys.disabled():
        print(f"\nfixed-batch consistency {first:.3f} -> {last:.3f} px; guard {guard}")
        print(f"GT baseline {base}\nGT adapted  {final}")
    assert last < first
    assert final["auc30"] >= AUC30_GAIN * base["auc30"] and base["auc30"] > 0
    assert final["abs_rel"] <= ABS_REL_RATIO * base["abs_rel"]
    assert guard["checked"] and guard["n_matches"] > 0
    assert guard["accepted"], guard  # the demo scene's adaptation is kept
    written = read_predictions(layout, scene, "predict")
    if guard["source"] == "baseline":
        kept = read_predictions(layout, scene, "baseline")
        expected_cams, expected_depth = np.array(kept.cam_from_world), np.array(kept.depth)
    else:
        expected_cams, expected_depth = adapted_cams, adapted_depth
    assert guard["accepted"] == (guard["source"] == "adapted")
    assert np.array_equal(np.array(written.cam_from_world), expected_cams)
    assert np.array_equal(np.array(written.depth), expected_depth)
