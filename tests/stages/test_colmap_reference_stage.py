"""colmap_reference on the shipped sample scene (12 views, 192x144): registration, accuracy against
GT, determinism, caching, and the typed failure of a scene COLMAP cannot reconstruct.

Measured (small-images preset, global mapping): 10 of 12 views registered, AUC@30 0.78, AUC@15
0.56 (COLMAP's rotation errors are a few degrees on images this small); the thresholds below
leave a margin for other pycolmap builds.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from selfgeom.artifacts.colmap_reference import read_colmap_reference
from selfgeom.datasets.folder import load_folder
from selfgeom.datasets.registry import load_synthetic
from selfgeom.errors import ArtifactError, BadInputError
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.pose import evaluate_poses
from selfgeom.eval.reference import ground_truth_from_reconstruction, predictions_from_reconstruction
from selfgeom.pipeline.layout import RunLayout
from selfgeom.resources import sample_scene_dir
from selfgeom.stages.colmap_reference import ColmapReferenceConfig, ReferenceReconstructionError, run_colmap_reference
from selfgeom.stages.ingest import IngestConfig, ingest

CONFIG = ColmapReferenceConfig.preset("small-images")


def _run(root: Path) -> tuple[RunLayout, str, object]:
    layout = RunLayout(root)
    manifest = load_synthetic(sample_scene_dir())
    ingest(IngestConfig(), layout, manifest)
    return layout, manifest.scene_id, run_colmap_reference(CONFIG, layout, manifest.scene_id)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("ref"))


def test_registers_most_views_with_accurate_poses(reference) -> None:
    layout, scene, result = reference
    assert not result.skipped
    ref = read_colmap_reference(layout, scene)
    manifest = load_synthetic(sample_scene_dir())
    poses = predictions_from_reconstruction(ref.reconstruction, manifest.view_names)
    assert poses.num_registered >= 9, ref.info
    assert ref.info["num_registered"] == poses.num_registered
    assert ref.info["registered"] == [manifest.view_names[i] for i in poses.indices]
    assert set(ref.info["registered"]) | set(ref.info["unregistered"]) == set(manifest.view_names)
    assert ref.info["num_points"] == ref.reconstruction.num_points3D() > 50
    assert 0 < ref.info["mean_reproj_px"] < 1.0
    gt = ground_truth_from_manifest(manifest, with_depth=False, with_geometry=False)
    auc = evaluate_poses(poses.cam_from_world, gt.cam_from_world[poses.indices]).auc
    assert auc["auc30"] >= 0.7 and auc["auc15"] >= 0.45, auc
    # Estimated focal length within 10 % of the GT one (the principal point is COLMAP's image centre).
    assert abs(poses.K[0, 0, 0] / gt.K[0, 0, 0] - 1) < 0.1
    np.testing.assert_allclose(poses.K[0, :2, 2], gt.K[0, :2, 2], atol=1e-9)


def test_reference_as_pose_only_ground_truth(reference) -> None:
    layout, scene, _ = reference
    manifest = load_synthetic(sample_scene_dir())
    rec = read_colmap_reference(layout, scene).reconstruction
    gt, idx = ground_truth_from_reconstruction(rec, manifest.view_names)
    assert gt.depth is None and gt.points is None and gt.mesh is None
    assert gt.cam_from_world.shape == (len(idx), 4, 4) and gt.image_hw == (144, 192)
    shuffled = list(reversed(manifest.view_names))
    _, idx_rev = ground_truth_from_reconstruction(rec, shuffled)
    assert sorted(shuffled[i] for i in idx_rev) == sorted(manifest.view_names[i] for i in idx)
    with pytest.raises(BadInputError):
        ground_truth_from_reconstruction(rec, ["not-a-view"])


def test_rerun_skips_and_another_run_is_identical(reference, tmp_path) -> None:
    layout, scene, _first = reference
    assert run_colmap_reference(CONFIG, layout, scene).skipped
    other_layout, _, _ = _run(tmp_path / "again")
    a = read_colmap_reference(layout, scene).reconstruction
    b = read_colmap_reference(other_layout, scene).reconstruction
    assert {im.name for im in a.images.values()} == {im.name for im in b.images.values()}
    for im in a.images.values():
        other = b.find_image_with_name(im.name)
        np.testing.assert_array_equal(im.cam_from_world().matrix(), other.cam_from_world().matrix())
    assert a.num_points3D() == b.num_points3D()


def test_unreconstructable_scene_raises_typed_error(tmp_path) -> None:
    images = tmp_path / "blank"
    images.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):  # flat grey with faint noise: no SIFT features to match
        cv2.imwrite(
            str(images / f"img{k}.png"),
            np.full((96, 128, 3), 127, np.uint8) + rng.integers(0, 2, (96, 128, 3), dtype=np.uint8),
        )
    layout = RunLayout(tmp_path / "run")
    manifest = load_folder(images)
    ingest(IngestConfig(), layout, manifest)
    with pytest.raises(ReferenceReconstructionError) as info:
        run_colmap_reference(ColmapReferenceConfig(), layout, manifest.scene_id)
    assert info.value.scene == manifest.scene_id and info.value.fix
    assert not layout.stage_dir(manifest.scene_id, "colmap_reference").exists()
    assert layout.stale_siblings(manifest.scene_id, "colmap_reference") == []
    with pytest.raises(ArtifactError):
        read_colmap_reference(layout, manifest.scene_id)
