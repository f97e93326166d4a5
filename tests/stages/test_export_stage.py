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

from selfgeom.artifacts.export import EXPORT_FILES, model_dir, read_export_info, read_exported_model
from selfgeom.artifacts.filter import read_filtered
from selfgeom.errors import ArtifactError
from selfgeom.export.colmap import ColmapExportOptions
from selfgeom.export.ply import read_ply
from selfgeom.pipeline.layout import RunLayout
from selfgeom.stages.export import ExportConfig, run_export

from .export_worker import EXPORT_CONFIG, prepare_run

WORKER = Path(__file__).with_name("export_worker.py")
KILL_POINTS = ("after-model", "before-rename")


def _text_model(export_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((export_dir / EXPORT_FILES["model"]).iterdir())}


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
    assert {p.name for p in out.iterdir()} == {"sparse", "predicted", "points.ply", "predictions.zarr", "export.json"}
    assert model_dir(layout, scene) == out / "sparse" / "0"
    rec = pycolmap.Reconstruction(model_dir(layout, scene))  # the path users are given opens as it is
    predicted = pycolmap.Reconstruction(out / "predicted")
    assert read_exported_model(layout, scene).num_points3D() == rec.num_points3D()
    assert rec.num_images() == predicted.num_images() == 12 and rec.num_cameras() == 1
    assert info["model_dir"] == "sparse/0" and info["refined"] and info["refinement_rejected"] is None
    assert info["num_points"] == rec.num_points3D() >= 50, info
    assert info["num_images"] == 12 and info["num_images_with_points"] >= 10
    assert info["num_observations"] == rec.compute_num_observations()
    assert info["mean_track_length"] == pytest.approx(rec.compute_mean_track_length())
    assert info["mean_reproj_px"] == pytest.approx(rec.compute_mean_reprojection_error())
    assert info["mean_reproj_px"] < 1.0
    assert info["predicted_cameras"]["num_points"] == predicted.num_points3D()
    assert info["cameras"][0]["params"][0] == pytest.approx(rec.cameras[1].params[0])
    assert len(info["rounds"]) == ColmapExportOptions().rounds and info["limit_scale"] == 1.0
    # The focal length moves towards the sample scene's GT (166.3 px) from sg-tiny's prediction.
    gt_focal = 166.27687752661222
    predicted_focal = info["predicted_cameras"]["cameras"][0]["params"][0]
    assert abs(info["cameras"][0]["params"][0] - gt_focal) < abs(predicted_focal - gt_focal)
    kept = sum(int(p.keep.sum()) for p in read_filtered(layout, scene).usable_pairs())
    assert info["num_kept_matches"] == kept
    points, _colours = read_ply(out / "points.ply")
    assert len(points) == info["num_ply_points"] > 1000
    assert info["lora"] is False  # source baseline: nothing to copy
    # Cached: the same key skips; another config recomputes.
    assert run_export(EXPORT_CONFIG, layout, scene).skipped
    changed = run_export(ExportConfig(source="baseline", colmap=ColmapExportOptions(refine=False)), layout, scene)
    assert not changed.skipped and not (layout.export_dir(scene) / "predicted").exists()
    assert json.loads((layout.export_dir(scene) / "export.json").read_text())["rounds"] == []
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
