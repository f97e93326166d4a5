"""RunLayout derives every path; scene ids and stage names are checked."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.pipeline.layout import MARKER_NAME, STAGES, RunLayout
from selfgeom.schemas.manifest import sanitize_scene_id

SCENE = "eth3d-courtyard"


def artifact_methods() -> dict[str, str]:
    """Artifact method name -> the stage whose directory it lives in (from its signature default)."""
    return {
        "manifest": "ingest",
        "images": "ingest",
        "keypoints": "match",
        "matches": "match",
        "filtered_matches": "filter",
        "pair_summary": "filter",
        "filter_info": "filter",
        "selected_views": "select_views",
        "lora_dir": "adapt",
        "adapt_history": "adapt",
        "adapt_result": "adapt",
        "guard": "predict",
        "export_dir": "export",
        "colmap_reference_dir": "colmap_reference",
        "colmap_reference_info": "colmap_reference",
        "metrics": "evaluate",
        "metric_notes": "evaluate",
    }


def test_paths_follow_root_scene_stage(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    assert layout.scene_dir(SCENE) == tmp_path / SCENE
    for stage in STAGES:
        assert layout.stage_dir(SCENE, stage) == tmp_path / SCENE / stage
        assert layout.marker(SCENE, stage) == tmp_path / SCENE / stage / MARKER_NAME
    for method, stage in artifact_methods().items():
        path = getattr(layout, method)(SCENE)
        assert path.parent == tmp_path / SCENE / stage, method
    assert layout.predictions(SCENE) == tmp_path / SCENE / "predict" / "predictions.zarr"
    assert layout.predictions(SCENE, "baseline") == tmp_path / SCENE / "baseline" / "predictions.zarr"
    assert layout.lock(SCENE) == tmp_path / SCENE / ".lock"
    assert layout.logs(SCENE) == tmp_path / SCENE / "_logs"
    assert layout.cache_dir() == tmp_path / "_cache"
    assert not (tmp_path / SCENE).exists()  # deriving paths creates nothing


def test_every_public_artifact_method_is_covered() -> None:
    public = {n for n, _ in inspect.getmembers(RunLayout, inspect.isfunction) if not n.startswith("_")}
    infra = {
        "cache_dir",
        "scene_ids",
        "scene_dir",
        "lock",
        "logs",
        "run_logs",
        "stage_dir",
        "marker",
        "stage_tmp",
        "stage_old",
        "stage_partial",
        "stale_siblings",
        "stage_file",
        "predictions",
        "report_dir",
        "batch_report_dir",
    }
    assert public == infra | set(artifact_methods())


def test_artifact_paths_are_distinct(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    paths = [getattr(layout, m)(SCENE) for m in artifact_methods()]
    paths += [layout.predictions(SCENE, "baseline"), layout.predictions(SCENE, "predict")]
    assert len(set(paths)) == len(paths)


def test_within_replaces_the_stage_directory(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    tmp = tmp_path / SCENE / ".match.tmp-abc"
    assert layout.matches(SCENE, within=tmp) == tmp / "matches.parquet"
    assert layout.predictions(SCENE, "baseline", within=tmp) == tmp / "predictions.zarr"
    assert layout.stage_file(SCENE, "adapt", "views.zarr", within=tmp) == tmp / "views.zarr"
    assert layout.stage_file(SCENE, "adapt", "views.zarr") == tmp_path / SCENE / "adapt" / "views.zarr"


def test_siblings_and_their_listing(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    assert layout.stage_tmp(SCENE, "match", "abc") == tmp_path / SCENE / ".match.tmp-abc"
    assert layout.stage_old(SCENE, "match", "abc") == tmp_path / SCENE / ".match.old-abc"
    assert layout.stage_partial(SCENE, "adapt") == tmp_path / SCENE / ".adapt.partial"
    assert layout.stale_siblings(SCENE, "match") == []
    for p in (
        layout.stage_tmp(SCENE, "match", "1"),
        layout.stage_old(SCENE, "match", "2"),
        layout.stage_tmp(SCENE, "filter", "3"),
        layout.stage_partial(SCENE, "match"),
        layout.stage_dir(SCENE, "match"),
    ):
        p.mkdir(parents=True)
    assert [p.name for p in layout.stale_siblings(SCENE, "match")] == [".match.old-2", ".match.tmp-1"]
    with pytest.raises(BadInputError):
        layout.stage_tmp(SCENE, "match", "../x")


@pytest.mark.parametrize("bad", ["a/b", "../a", ".hidden", "_x", "a b", "", "e\u0301"])
def test_unsanitised_scene_ids_are_refused(tmp_path: Path, bad: str) -> None:
    layout = RunLayout(tmp_path)
    with pytest.raises(BadInputError):
        layout.scene_dir(bad)
    with pytest.raises(BadInputError):
        layout.matches(bad)


def test_stage_and_name_checks(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    with pytest.raises(ConfigError, match="unknown stage 'matching'"):
        layout.stage_dir(SCENE, "matching")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="predictions are written by"):
        layout.predictions(SCENE, "adapt")  # type: ignore[arg-type]
    for name in ("../x", "a/b", ".x", "_x", "", MARKER_NAME):
        with pytest.raises(BadInputError):
            layout.stage_file(SCENE, "match", name)


def test_layout_is_frozen_and_absolute(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    layout = RunLayout(Path("runs"))
    assert layout.root == tmp_path / "runs" and layout.root.is_absolute()
    assert RunLayout("runs") == layout  # a str root is accepted
    with pytest.raises(dataclasses.FrozenInstanceError):
        layout.root = Path("/")  # type: ignore[misc]


def test_scene_ids_lists_only_scene_directories(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    assert layout.scene_ids() == []
    for d in ("b-scene", "a", "_cache", ".trash"):
        (tmp_path / d).mkdir()
    (tmp_path / "file.txt").write_text("x")
    assert layout.scene_ids() == ["a", "b-scene"]


@settings(max_examples=60, deadline=None)
@given(st.text(min_size=1, max_size=60))
def test_any_sanitised_id_is_one_directory_below_root(raw: str) -> None:
    try:
        sid = sanitize_scene_id(raw)
    except BadInputError:
        return
    layout = RunLayout(Path("/runs"))
    d = layout.scene_dir(sid)
    assert d.parent == Path("/runs") and d.name == sid
    assert sid not in ("_cache", "_logs") and not sid.startswith(".")
