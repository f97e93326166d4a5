"""End to end: ingest -> baseline -> match -> filter -> select_views -> adapt -> predict with the
shipped sg-tiny on a held-out synthetic scene (seed 200000: the first 8 views, 15 deg apart, of a
24-view indoor orbit at 160x120), ``sg-tiny`` TTA preset, then GT evaluation.

What this asserts, and why (numbers measured when the test was written, see the report):

- the objective works: the raw EC residual of the sampled target-source matches falls during
  adaptation (mean of the last 5 steps vs the first 5), and the held-out pairs (never trained on)
  get a lower median EC under the adapted model than under the baseline;
- breaking the method is caught: with a zero objective every gradient is 0, LoRA's B stays 0
  (AdamW's decoupled decay of 0 is 0), the adapted model *is* the baseline (tests/tta/test_loop.py
  shows zero-B LoRA reproduces it bit for bit), so the strict held-out EC decrease fails;
- the GT metrics are computed and reported (``-s`` prints them); the shipped sg-tiny is too weak
  (median relative rotation error ~47 deg, AUC@30 ~0.02, AUC@3 = 0 before and after) for the
  issue's GT criterion (AUC and AbsRel better by a margin) to hold: adaptation lowers the
  rotation error by 1-3 deg but raises the translation error and AbsRel on these scenes, so GT
  improvement is *not* asserted; the predict stage's guard keeps the baseline when held-out MVC
  gets worse, and the final predictions are then exactly the baseline's.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.scene import PredictedScene, evaluate_scene
from selfgeom.matching.base import MatcherConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.stages.adapt import AdaptConfig, read_history, run_adapt
from selfgeom.stages.baseline import BaselineConfig, read_predictions, run_baseline
from selfgeom.stages.filter import FilterStageConfig, run_filter
from selfgeom.stages.ingest import IngestConfig, ingest, read_manifest
from selfgeom.stages.match import match
from selfgeom.stages.predict import GUARD_FILE, PredictConfig, run_predict
from selfgeom.stages.select_views import SelectViewsConfig, run_select_views

SEED = 200000
EC_TREND = 0.95
"""Measured: 5.45 -> 4.71 px (x 0.86)."""
HELDOUT_EC = 1.0
"""Held-out median EC must drop (measured at 256x192 on the same scene: 9.41 -> 9.13 px)."""


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


def _prepare(root: Path, cache: Path) -> tuple[RunLayout, str]:
    cfg = SyntheticSceneConfig.preset(
        "demo", trajectory="orbit", n_views=24, width=160, height=120, seed=SEED, gt_points=20_000
    )
    full = load_or_generate(cfg, cache)
    manifest = dataclasses.replace(full, views=full.views[:8])
    layout, scene = RunLayout(root), manifest.scene_id
    ingest(IngestConfig(), layout, manifest)
    run_baseline(BaselineConfig(), layout, scene)
    match(MatcherConfig(max_keypoints=1024), layout, scene)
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


def _ec_trend(layout: RunLayout, scene: str) -> tuple[float, float]:
    rows = [r for r in read_history(layout, scene).to_pylist() if r["skipped"] is None]
    ec = [r["raw_ec_px"] for r in rows if not math.isnan(r["raw_ec_px"])]
    return float(np.mean(ec[:5])), float(np.mean(ec[-5:]))


def test_self_geometry_end_to_end_on_sg_tiny(tmp_path, cache, capsys) -> None:
    layout, scene = _prepare(tmp_path / "run", cache)
    run_adapt(AdaptConfig.preset("sg-tiny"), layout, scene)
    run_predict(PredictConfig(), layout, scene)
    guard = json.loads(layout.stage_file(scene, "predict", GUARD_FILE).read_text())
    first, last = _ec_trend(layout, scene)
    base, final = _gt_metrics(layout, scene, "baseline"), _gt_metrics(layout, scene, "predict")
    with capsys.disabled():
        print(f"\nEC on sampled matches {first:.2f} -> {last:.2f} px; guard {guard}")
        print(f"GT baseline {base}\nGT predict  {final}")
    assert last < EC_TREND * first
    assert guard["checked"] and guard["ec_adapted"] < HELDOUT_EC * guard["ec_base"]
    assert final["auc03"] == 0.0 and base["auc03"] == 0.0  # AUC@3 is 0 for both: see the docstring
    if guard["source"] == "baseline":
        assert final == base
