"""The match stage: default backend and its record, weight hashes in the key, the feature cache, pair
selection above the view count (a 4-view synthetic scene at 160x120, so each run takes seconds)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from selfgeom.artifacts.match import read_matches
from selfgeom.datasets.registry import load_synthetic
from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate
from selfgeom.matching import weights
from selfgeom.matching.base import MatcherConfig
from selfgeom.matching.pairs import PairSelectionConfig
from selfgeom.matching.storage import STATUS_FILE
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import read_run_record, run_scene
from selfgeom.pipeline.store import read_marker
from selfgeom.stages.ingest import IngestConfig, ingest
from selfgeom.stages.match import FEATURE_CACHE_DIR, match

PACKAGED = weights.packaged_weights_dir()
needs_package = pytest.mark.skipif(PACKAGED is None, reason=f"{weights.PACKAGE} is not installed")
SMALL = {"max_keypoints": 256, "device": "cpu"}


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    cfg = SyntheticSceneConfig.preset("demo", trajectory="walk", n_views=4, width=160, height=120, gt_points=0)
    return Path(load_or_generate(cfg, tmp_path_factory.mktemp("cache")).root)


def _ingested(root: Path, scene_dir: Path) -> tuple[RunLayout, str]:
    layout = RunLayout(root)
    manifest = load_synthetic(scene_dir)
    ingest(IngestConfig(), layout, manifest)
    return layout, manifest.scene_id


def _selection(layout: RunLayout, scene: str) -> dict:
    return json.loads((layout.stage_dir(scene, "match") / STATUS_FILE).read_text())["selection"]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@needs_package
def test_default_backend_weights_in_the_key_and_the_record(tmp_path, scene_dir) -> None:
    layout, scene = _ingested(tmp_path, scene_dir)
    result = match(MatcherConfig(**SMALL), layout, scene)
    sel = _selection(layout, scene)
    assert (sel["backend"], sel["features"]) == ("lightglue", "aliked") and "found" in sel["backend_reason"]
    assert sel["pairs"]["mode"] == "all" and sel["pairs"]["n_pairs"] == 6
    assert result.details["selection"] == sel and result.details["feature_cache_misses"] == 4
    marker = read_marker(layout, scene, "match")
    assert marker.code_version == "match-2"
    assert marker.config["matcher"]["backend"] == "lightglue"
    assert marker.config["weights"] == {
        "lightglue": f"aliked_lightglue.pth:{_sha(PACKAGED / 'aliked_lightglue.pth')}",
        "extractor": f"aliked-n16.pth:{_sha(PACKAGED / 'aliked-n16.pth')}",
    }
    assert "cache_features" not in marker.config["matcher"]
    assert read_matches(layout, scene).config.backend == "lightglue"


@needs_package
def test_another_weight_file_changes_the_key(tmp_path, scene_dir) -> None:
    layout, scene = _ingested(tmp_path / "run", scene_dir)
    wdir = tmp_path / "w"
    wdir.mkdir()
    shutil.copy(PACKAGED / "aliked_lightglue.pth", wdir)
    shutil.copy(PACKAGED / "aliked-n16.pth", wdir)
    cfg = MatcherConfig(weights_dir=str(wdir), **SMALL)
    first = match(cfg, layout, scene)
    assert match(cfg, layout, scene).skipped
    shutil.copy(PACKAGED / "aliked-n16rot.pth", wdir / "aliked-n16.pth")  # same name, other weights
    second = match(cfg, layout, scene)
    assert not second.skipped and second.key != first.key


@needs_package
def test_features_come_from_the_cache_when_only_matching_changes(tmp_path, scene_dir) -> None:
    layout, scene = _ingested(tmp_path, scene_dir)
    cfg = MatcherConfig(**SMALL)
    match(cfg, layout, scene)
    before = read_matches(layout, scene)
    assert len(list((layout.cache_dir() / FEATURE_CACHE_DIR).rglob("*.safetensors"))) == 4
    again = match(cfg.replace(filter_threshold=0.2), layout, scene)  # another key, the same features
    assert not again.skipped and again.details["feature_cache_hits"] == 4
    after = read_matches(layout, scene)
    for a, b in zip(before.keypoints_px, after.keypoints_px, strict=True):
        np.testing.assert_array_equal(a, b)
    assert sum(p.num_matches for p in after.pairs) <= sum(p.num_matches for p in before.pairs)


def test_sift_fallback_is_recorded_in_the_stage_output_and_the_run_record(tmp_path, scene_dir, monkeypatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.setattr(weights, "packaged_weights_dir", lambda: None)
    manifest = load_synthetic(scene_dir)
    run = RunConfig(work_dir=str(tmp_path / "run"), stages=("ingest", "match"), matcher=MatcherConfig(**SMALL))
    report = run_scene(run, run.layout(), manifest)
    assert report.ok
    sel = _selection(run.layout(), manifest.scene_id)
    assert sel["backend"] == "sift" and sel["backend_reason"].startswith("SIFT fallback")
    record = read_run_record(run.layout(), manifest.scene_id)
    assert record["stages"]["match"]["details"]["selection"] == sel


def test_long_capture_selection_above_the_view_count(tmp_path, scene_dir) -> None:
    layout, scene = _ingested(tmp_path, scene_dir)
    pairs = PairSelectionConfig(all_pairs_max_views=3, window=1, retrieval_k=0)
    match(MatcherConfig(backend="sift", pairs=pairs, **SMALL), layout, scene)
    sel = _selection(layout, scene)["pairs"]
    assert sel["mode"] == "sequential+retrieval" and "4 views > all_pairs_max_views=3" in sel["reason"]
    stored = [(p.i, p.j) for p in read_matches(layout, scene).pairs]
    assert stored == [(0, 1), (1, 2), (2, 3)] and sel["n_pairs"] == 3 and sel["n_pairs_all"] == 6
