"""Export stage on the sample scene (sg-tiny baseline, SIFT, filter): files, counts, BA, caching, and
SIGKILL mid-export (no partial output; the rerun gives the same bytes)."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pycolmap
import pytest

from selfgeom.errors import ArtifactError
from selfgeom.export.ply import read_ply
from selfgeom.pipeline.layout import RunLayout
from selfgeom.stages.export import EXPORT_FILES, ExportConfig, read_export_info, run_export
from selfgeom.stages.filter import read_filtered

from .export_worker import EXPORT_CONFIG, prepare_run

WORKER = Path(__file__).with_name("export_worker.py")
KILL_POINTS = ("after-model", "before-rename")


def _text_model(export_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((export_dir / EXPORT_FILES["sparse_txt"]).iterdir())}


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """(root, scene, text-model bytes, export.json) of a prepared run with one uninterrupted export."""
    root = tmp_path_factory.mktemp("export") / "run"
    layout, scene = prepare_run(root)
    run_export(EXPORT_CONFIG, layout, scene)
    reference = _text_model(layout.export_dir(scene))
    info = read_export_info(layout, scene)
    return root, scene, reference, info


def test_export_writes_a_readable_model(prepared, tmp_path) -> None:
    root, scene, _reference, info = prepared
    work = tmp_path / "run"
    shutil.copytree(root, work)
    layout = RunLayout(work)
    out = layout.export_dir(scene)
    names = {p.name for p in out.iterdir()}
    assert names == {"sparse", "sparse_txt", "sparse_ba", "points.ply", "predictions.zarr", "export.json"}
    binary = pycolmap.Reconstruction(out / "sparse")
    text = pycolmap.Reconstruction(out / "sparse_txt")
    refined = pycolmap.Reconstruction(out / "sparse_ba")
    for rec in (binary, text, refined):
        assert rec.num_images() == rec.num_cameras() == 12
    assert binary.num_points3D() == text.num_points3D() == info["num_points"]
    assert refined.num_points3D() == info["ba"]["num_points_after"] <= info["num_points"]
    assert info["num_points"] >= 20, info
    assert info["num_observations"] == binary.compute_num_observations()
    assert info["mean_track_length"] == pytest.approx(binary.compute_mean_track_length())
    kept = sum(int(p.keep.sum()) for p in read_filtered(layout, scene).usable_pairs())
    assert info["num_kept_matches"] == kept
    assert info["num_tracks"] == (info["num_points"] + info["num_tracks_dropped_reprojection"])
    ba = info["ba"]
    assert ba["usable"] and ba["mean_reproj_px_after"] <= ba["mean_reproj_px_before"]
    assert ba["mean_reproj_px_before"] == pytest.approx(info["mean_reproj_px"])
    assert refined.compute_mean_reprojection_error() == pytest.approx(ba["mean_reproj_px_after"])
    points, _colours = read_ply(out / "points.ply")
    assert len(points) == info["num_ply_points"] > 1000
    assert info["lora"] is False  # source baseline: nothing to copy
    # Cached: the same key skips; another config recomputes.
    assert run_export(EXPORT_CONFIG, layout, scene).skipped
    changed = run_export(ExportConfig(source="baseline", max_reproj_px=30.0, run_ba=False), layout, scene)
    assert not changed.skipped and not (layout.export_dir(scene) / "sparse_ba").exists()
    assert json.loads((layout.export_dir(scene) / "export.json").read_text())["ba"] is None
    with pytest.raises(ArtifactError):  # no predict stage in this run
        run_export(ExportConfig(source="predict"), layout, scene)


def test_sigkill_mid_export_leaves_nothing_and_rerun_is_identical(prepared, tmp_path) -> None:
    root, scene, reference, _ = prepared
    procs = []
    for point in KILL_POINTS:
        work = tmp_path / point
        shutil.copytree(root, work)
        shutil.rmtree(RunLayout(work).stage_dir(scene, "export"))
        cmd = [sys.executable, str(WORKER), str(work), scene, "--kill-at", point]
        procs.append((point, work, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
    for point, work, proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == -signal.SIGKILL, f"{point}: rc={proc.returncode} {err[-2000:]}"
        layout = RunLayout(work)
        assert not layout.stage_dir(scene, "export").exists(), point
        assert layout.stale_siblings(scene, "export"), f"{point}: the killed attempt left no temporary directory"
        result = run_export(EXPORT_CONFIG, layout, scene)
        assert not result.skipped and layout.stale_siblings(scene, "export") == []
        assert _text_model(layout.export_dir(scene)) == reference, point
