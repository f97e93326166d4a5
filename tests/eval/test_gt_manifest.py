"""End to end on the shipped synthetic scene: GT read from its manifest, GT as prediction.

A perfect prediction expressed in an arbitrary Sim(3) frame must score pose AUC 1, recover the
scale exactly, give AbsRel 0 and F1 close to 1 (the GT cloud holds only observed surface);
a known depth-scale error must show up as exactly that AbsRel.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from selfgeom.errors import BadInputError
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.eval.presets import get_preset
from selfgeom.eval.scene import PredictedScene, evaluate_scene
from selfgeom.schemas.manifest import SceneManifest

from .deps import require_open3d

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample_scene" / "manifest.json"


@pytest.fixture(scope="module")
def gt():
    require_open3d()
    return ground_truth_from_manifest(SceneManifest.load(SAMPLE))


def _in_other_frame(gt, s: float, depth_factor: float = 1.0) -> PredictedScene:
    """GT cameras in a world scaled by ``s``, rotated and shifted; depth scaled by ``s * depth_factor``."""
    angle = 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    t = np.array([0.3, -1.2, 2.0])
    # x_new = s R x_world + t and camera units scaled by s: cam_from_new = [Rc R^T | s tc - Rc R^T t].
    Rc, tc = gt.cam_from_world[:, :3, :3], gt.cam_from_world[:, :3, 3]
    cams = np.tile(np.eye(4), (len(Rc), 1, 1))
    cams[:, :3, :3] = Rc @ R.T
    cams[:, :3, 3] = s * tc - (Rc @ R.T) @ t
    return PredictedScene(cam_from_world=cams, K=gt.K.copy(), depth=gt.depth * s * depth_factor)


def test_sample_scene_gt_is_complete(gt) -> None:
    n = len(SceneManifest.load(SAMPLE).views)
    assert gt.cam_from_world.shape == (n, 4, 4) and gt.K.shape == (n, 3, 3)
    assert gt.depth.shape == (n, *gt.image_hw) and gt.valid.any() and gt.points.shape[1] == 3


def test_gt_as_prediction_scores_perfectly(gt) -> None:
    preset = get_preset("synthetic", num_sample_points=100_000)
    result = evaluate_scene(_in_other_frame(gt, s=0.5), gt, preset)
    m = result.metrics
    assert all(v == 1.0 for k, v in m["pose"].items())
    assert m["sim3"]["scale"] == pytest.approx(2.0, rel=1e-6)
    assert m["depth"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    for mode in ("recon_unposed", "recon_posed"):
        # measured 0.988 / 0.997: TSDF of 192x144 depth with 2 cm voxels, 5 cm threshold
        assert m[mode]["precision"] > 0.98 and m[mode]["recall"] > 0.99, m[mode]


def test_depth_scale_error_is_measured_exactly(gt) -> None:
    result = evaluate_scene(_in_other_frame(gt, s=0.5, depth_factor=1.2), gt, "synthetic", modes=("pose", "sim3", "depth"))
    assert result.metrics["depth"]["abs_rel"] == pytest.approx(0.2, abs=1e-5)
    assert result.metrics["depth"]["abs_rel_median_scaled"] == pytest.approx(0.0, abs=1e-5)


def test_depth_scale_error_destroys_the_fscore(gt) -> None:
    preset = get_preset("synthetic", num_sample_points=100_000)
    result = evaluate_scene(_in_other_frame(gt, s=0.5, depth_factor=1.1), gt, preset, modes=("recon_posed",))
    assert result.metrics["recon_posed"]["fscore"] < 0.05  # surfaces 10% off in depth, cameras right


def test_manifest_without_gt_is_rejected() -> None:
    m = SceneManifest.load(SAMPLE)
    bare = dataclasses.replace(m, views=tuple(dataclasses.replace(v, gt=None) for v in m.views))
    with pytest.raises(BadInputError, match="GT poses"):
        ground_truth_from_manifest(bare)


def test_scattered_depth_is_refused_instead_of_exhausting_memory(gt) -> None:
    from selfgeom.eval.recon import estimate_tsdf_blocks

    coherent = estimate_tsdf_blocks(gt.depth, gt.K, gt.cam_from_world, voxel_length_m=0.02, depth_trunc_m=1e4)
    rng = np.random.default_rng(0)
    scattered_depth = rng.uniform(0.1, 500.0, size=gt.depth.shape).astype(np.float32)
    scattered = estimate_tsdf_blocks(scattered_depth, gt.K, gt.cam_from_world, voxel_length_m=0.02, depth_trunc_m=1e4)
    assert 4 * coherent < scattered, (coherent, scattered)
    preset = get_preset("synthetic", max_tsdf_blocks=2 * coherent)
    pred = PredictedScene(cam_from_world=gt.cam_from_world, K=gt.K, depth=scattered_depth)
    result = evaluate_scene(pred, gt, preset, modes=("recon_posed",))
    assert result.metrics["recon_posed"]["fscore"] == 0.0
    assert any("fusion refused" in n for n in result.notes)
