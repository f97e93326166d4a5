"""The demo's stages on a small synthetic scene: cached, keyed, resumable by deleting an output."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from selfgeom.artifacts.predictions import read_predictions
from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate
from selfgeom.demo import DemoConfig, run_demo_stages
from selfgeom.eval.tables import read_metrics
from selfgeom.matching.base import MatcherConfig
from selfgeom.models.registry import get_adapter
from selfgeom.models.sg_tiny.adapter import save_weights
from selfgeom.pipeline.layout import RunLayout
from selfgeom.stages.baseline import BaselineConfig
from selfgeom.stages.evaluate import EvaluateConfig


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    cfg = SyntheticSceneConfig.preset("demo", trajectory="walk", n_views=4, width=160, height=120, gt_points=20_000)
    manifest = load_or_generate(cfg, tmp_path_factory.mktemp("cache"))
    return Path(manifest.root)


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("w") / "sg_tiny_random.safetensors"
    save_weights(get_adapter("sg-tiny", random_init=True).module, path)
    return path


def _config(work: Path, scene_dir: Path, weights: Path) -> DemoConfig:
    return DemoConfig(
        work_dir=str(work),
        scene_dir=str(scene_dir),
        baseline=BaselineConfig(weights=str(weights)),
        matcher=MatcherConfig(max_keypoints=512),
        evaluate=EvaluateConfig(modes=("pose", "sim3", "depth")),
        stages=("ingest", "baseline", "match", "evaluate"),
    )


def test_stages_run_then_skip_then_resume(tmp_path, scene_dir, weights) -> None:
    cfg = _config(tmp_path / "run", scene_dir, weights)
    scene, first = run_demo_stages(cfg)
    assert list(first.stages) == ["ingest", "baseline", "match", "evaluate"]
    assert first.ok and "skipped" not in first.states().values()
    layout = RunLayout(tmp_path / "run")
    pred = read_predictions(layout, scene)
    assert pred.depth.shape[0] == 4 and pred.cam_from_world.shape == (4, 4, 4)
    rows = read_metrics(layout.metrics(scene))
    assert {r["mode"] for r in rows} == {"pose", "sim3", "depth"}

    _, second = run_demo_stages(cfg)
    assert set(second.states().values()) == {"skipped"}

    shutil.rmtree(layout.stage_dir(scene, "match"))
    _, third = run_demo_stages(cfg)
    assert third.states() == {"ingest": "skipped", "baseline": "skipped", "match": "done", "evaluate": "skipped"}


def test_changed_config_recomputes_downstream_only(tmp_path, scene_dir, weights) -> None:
    cfg = _config(tmp_path / "run", scene_dir, weights)
    run_demo_stages(cfg)
    changed = cfg.replace(evaluate=EvaluateConfig(modes=("pose",)))
    _, log = run_demo_stages(changed)
    assert log.states() == {"ingest": "skipped", "baseline": "skipped", "match": "skipped", "evaluate": "done"}


def test_edited_manifest_reingests(tmp_path, scene_dir) -> None:
    import dataclasses

    from selfgeom.artifacts.ingest import read_manifest
    from selfgeom.datasets.registry import load_synthetic
    from selfgeom.stages.ingest import IngestConfig, ingest

    layout = RunLayout(tmp_path / "run")
    manifest = load_synthetic(scene_dir)
    assert not ingest(IngestConfig(), layout, manifest).skipped
    assert ingest(IngestConfig(), layout, manifest).skipped
    v0 = manifest.views[0]
    K = list(map(list, v0.gt.K))
    K[0][0] *= 1.01
    edited = dataclasses.replace(
        manifest, views=(dataclasses.replace(v0, gt=dataclasses.replace(v0.gt, K=K)), *manifest.views[1:])
    )
    assert not ingest(IngestConfig(), layout, edited).skipped
    assert read_manifest(layout, manifest.scene_id).views[0].gt.K[0][0] == pytest.approx(K[0][0])


def test_new_model_code_recomputes_the_model_stages(tmp_path, scene_dir, weights, monkeypatch) -> None:
    # the same weights through a changed forward: cached predictions of the older code are not reused
    from selfgeom.models import registry

    cfg = _config(tmp_path / "run", scene_dir, weights)
    run_demo_stages(cfg)
    before = registry.model_code_version("sg-tiny")
    monkeypatch.setitem(registry._CODE_VERSIONS, "sg-tiny", registry._CODE_VERSIONS["sg-tiny"] + ".1")
    assert registry.model_code_version("sg-tiny") != before
    _, log = run_demo_stages(cfg)
    assert log.states() == {"ingest": "skipped", "baseline": "done", "match": "skipped", "evaluate": "done"}


def test_baseline_chunks_many_views_like_predict(tmp_path, scene_dir, weights) -> None:
    import torch

    from selfgeom.stages.model_inputs import load_scene_inputs
    from selfgeom.tta.loop import predict_all_views

    cfg = _config(tmp_path / "run", scene_dir, weights).replace(stages=("ingest", "baseline"))
    scene, _ = run_demo_stages(cfg)
    layout = RunLayout(tmp_path / "run")
    whole = read_predictions(layout, scene)
    chunked_cfg = cfg.replace(baseline={"chunk_size": 2})
    _, log = run_demo_stages(chunked_cfg)
    assert log.states()["baseline"] == "done"  # chunk_size is part of the key
    chunked = read_predictions(layout, scene)
    adapter = get_adapter("sg-tiny", weights=weights)
    inputs, _, _ = load_scene_inputs(layout, scene, adapter)
    ref = predict_all_views(adapter, inputs, chunk_size=2)  # chunks [0, 1], [0, 2], [0, 3]
    assert torch.equal(torch.from_numpy(chunked.depth), ref.depth)
    assert not torch.equal(torch.from_numpy(chunked.depth[1:]), torch.from_numpy(whole.depth[1:]))
