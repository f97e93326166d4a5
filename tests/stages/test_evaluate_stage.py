"""Evaluate stage: several sources in one table, against GT, on a scene with GT poses and depth but no
GT geometry (default modes), and against a COLMAP reference on a scene without GT (the shipped sample
scene with its GT removed)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from selfgeom.artifacts.colmap_reference import read_colmap_reference
from selfgeom.artifacts.evaluate import read_scene_metrics
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.datasets.registry import load_synthetic
from selfgeom.errors import ArtifactError, BadInputError, ConfigError
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.pose import evaluate_poses
from selfgeom.eval.reference import ReconstructionPoses, predictions_from_reconstruction
from selfgeom.pipeline.layout import RunLayout
from selfgeom.resources import sample_scene_dir
from selfgeom.stages.baseline import BaselineConfig, run_baseline
from selfgeom.stages.colmap_reference import ColmapReferenceConfig, run_colmap_reference
from selfgeom.stages.evaluate import EvaluateConfig, evaluate, pose_auc_with_unregistered
from selfgeom.stages.ingest import IngestConfig, ingest


def _value(rows, method: str, mode: str, metric: str) -> float:
    (value,) = [r["value"] for r in rows if (r["method"], r["mode"], r["metric"]) == (method, mode, metric)]
    return value


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One run root: the sample scene with GT, a copy without, each with baseline and COLMAP, and a copy
    without GT geometry (labelled a Strecha scene) with a baseline only."""
    torch.set_num_threads(1)
    layout = RunLayout(tmp_path_factory.mktemp("eval"))
    with_gt = load_synthetic(sample_scene_dir())
    no_gt = dataclasses.replace(
        with_gt, scene_id="sample-no-gt", gt=None, views=tuple(dataclasses.replace(v, gt=None) for v in with_gt.views)
    )
    no_mesh = dataclasses.replace(with_gt, scene_id="sample-no-mesh", gt=None, dataset="strecha")
    for manifest in (with_gt, no_gt):
        ingest(IngestConfig(), layout, manifest)
        run_baseline(BaselineConfig(), layout, manifest.scene_id)
        run_colmap_reference(ColmapReferenceConfig.preset("small-images"), layout, manifest.scene_id)
    ingest(IngestConfig(), layout, no_mesh)
    run_baseline(BaselineConfig(), layout, no_mesh.scene_id)
    return layout, with_gt, no_gt, no_mesh


def test_against_gt_scores_baseline_and_colmap(run) -> None:
    layout, manifest, _, _ = run
    scene = manifest.scene_id
    config = EvaluateConfig(modes=("pose", "sim3", "depth"), sources=("baseline", "colmap_reference"))
    assert not evaluate(config, layout, scene).skipped
    rows, notes = read_scene_metrics(layout, scene)
    assert {r["method"] for r in rows} == {"baseline", "colmap"}
    assert {r["mode"] for r in rows if r["method"] == "baseline"} == {"pose", "sim3", "depth"}
    assert {r["mode"] for r in rows if r["method"] == "colmap"} == {"pose", "pose_registered", "sim3", "registration"}
    assert {r["dataset"] for r in rows} == {"synthetic"}

    gt = ground_truth_from_manifest(manifest, with_depth=False, with_geometry=False)
    poses = predictions_from_reconstruction(read_colmap_reference(layout, scene).reconstruction, manifest.view_names)
    assert 2 <= poses.num_registered < 12  # the small-images preset leaves views of the sample scene out
    expected = evaluate_poses(poses.cam_from_world, gt.cam_from_world[poses.indices]).auc
    for k, v in expected.items():
        assert _value(rows, "colmap", "pose_registered", k) == pytest.approx(v, abs=1e-12)
    # The headline counts the pairs of unregistered views as failed: at most the registered share of pairs.
    r = poses.num_registered
    share = r * (r - 1) / (12 * 11)
    for k in expected:
        assert _value(rows, "colmap", "pose", k) == pytest.approx(expected[k] * share, abs=1e-6)
    assert _value(rows, "colmap", "registration", "num_registered") == poses.num_registered
    assert _value(rows, "colmap", "registration", "ratio") == pytest.approx(poses.num_registered / 12)
    base = evaluate_poses(read_predictions(layout, scene).cam_from_world, gt.cam_from_world).auc
    assert _value(rows, "baseline", "pose", "auc30") == pytest.approx(base["auc30"], abs=1e-12)
    assert any(n.startswith("[colmap]") and "registered" in n for n in notes)
    assert any(not n.startswith("[") for n in notes)  # the auc01 note is common to both methods
    assert evaluate(config, layout, scene).skipped


def test_reconstruction_auc_counts_unregistered_views_as_failed() -> None:
    rng = np.random.default_rng(0)
    gt = np.stack([np.eye(4)] * 6)
    gt[:, :3, 3] = rng.normal(size=(6, 3))
    names = tuple(f"v{k}" for k in range(6))
    every = ReconstructionPoses(names, np.ones(6, bool), np.arange(6), gt, np.stack([np.eye(3)] * 6), ((4, 4),) * 6)
    assert pose_auc_with_unregistered(every, gt) == evaluate_poses(gt, gt).auc  # bit-exact when all are registered
    some = dataclasses.replace(every, registered=np.arange(6) < 3, indices=np.arange(3), cam_from_world=gt[:3])
    auc = pose_auc_with_unregistered(some, gt)
    assert auc["auc30"] == pytest.approx(3 / 15)  # 3 of the 15 pairs are perfect, 12 are failed
    none = dataclasses.replace(every, registered=np.zeros(6, bool), indices=np.zeros(0, int), cam_from_world=gt[:0])
    assert pose_auc_with_unregistered(none, gt)["auc30"] == 0.0


def test_scene_without_gt_geometry_gets_pose_and_depth_by_default(run) -> None:
    layout, _, _, manifest = run
    scene = manifest.scene_id
    result = evaluate(EvaluateConfig(sources=("baseline",)), layout, scene)  # default modes: all of them
    assert not result.skipped
    rows, notes = read_scene_metrics(layout, scene)
    assert {r["mode"] for r in rows} == {"pose", "sim3", "depth"}
    assert {r["dataset"] for r in rows} == {"strecha"}  # the loader's dataset, not "synthetic"
    assert any("no GT geometry" in n for n in notes)


def test_scene_without_gt_is_scored_against_colmap(run) -> None:
    layout, _, manifest, _ = run
    scene = manifest.scene_id
    # auto -> COLMAP; the colmap source is dropped (it is the reference).
    evaluate(EvaluateConfig(sources=("baseline", "colmap_reference")), layout, scene)
    rows, notes = read_scene_metrics(layout, scene)
    assert {r["method"] for r in rows} == {"baseline"}
    assert {r["mode"] for r in rows} == {"pose", "sim3", "reference_coverage"}
    rec = read_colmap_reference(layout, scene).reconstruction
    ref = predictions_from_reconstruction(rec, manifest.view_names)
    pred = read_predictions(layout, scene)
    expected = evaluate_poses(pred.cam_from_world[ref.indices], ref.cam_from_world).auc
    assert _value(rows, "baseline", "pose", "auc30") == pytest.approx(expected["auc30"], abs=1e-12)
    assert _value(rows, "baseline", "reference_coverage", "num_reference_views") == ref.num_registered
    assert 0 <= _value(rows, "baseline", "sim3", "centre_rmse_m") and _value(rows, "baseline", "sim3", "scale") > 0
    assert any("COLMAP" in n for n in notes) and any("not computed" in n for n in notes)
    # The same scene cannot be scored against GT.
    with pytest.raises(BadInputError):
        evaluate(EvaluateConfig(sources=("baseline",), reference="gt", modes=("pose",)), layout, scene)


def test_gt_scene_against_colmap_reference_and_bad_configs(run) -> None:
    layout, manifest, _, _ = run
    scene = manifest.scene_id
    evaluate(EvaluateConfig(sources=("baseline",), reference="colmap", modes=("pose",)), layout, scene)
    rows, _ = read_scene_metrics(layout, scene)
    assert {(r["method"], r["mode"]) for r in rows} == {("baseline", "pose"), ("baseline", "reference_coverage")}
    with pytest.raises(ConfigError):
        evaluate(EvaluateConfig(sources=("colmap_reference",), reference="colmap"), layout, scene)
    with pytest.raises(ArtifactError):  # the predict stage never ran
        evaluate(EvaluateConfig(sources=("baseline", "predict"), modes=("pose",)), layout, scene)
    with pytest.raises(ConfigError):
        EvaluateConfig(sources=())
    assert np.isfinite([r["value"] for r in rows]).all()
