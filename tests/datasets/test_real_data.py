"""Real scenes with GT (``../shared/data/real``, skipped without it): they load, and their GT poses
agree with the images.

Self-consistency: SIFT matches (ratio test) + RANSAC inliers of a pair must lie on the epipolar
lines of the fundamental matrix built from the GT K and poses. Fountain is matched at 1/4
resolution (JPEG DCT-domain reduction, 768x512; K rescaled with the centre convention), the
Middlebury temple at full 640x480. Rotating one GT camera by 0.5 degree about the baseline must
break the check.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from selfgeom.datasets.registry import list_scenes, load_scene
from selfgeom.geometry.camera import scale_intrinsics
from selfgeom.geometry.epipolar import fundamental_from_poses, sampson_distance
from selfgeom.schemas.manifest import SceneManifest
from tests.real_matches import sift_inliers

MEDIAN_MAX_PX = 1.5
MIN_INLIERS = 50


@pytest.fixture(scope="module")
def fountain(real_data_dir: Path) -> SceneManifest:
    return load_scene("strecha", real_data_dir, scene="fountain-P11")


@pytest.fixture(scope="module")
def temple(real_data_dir: Path) -> SceneManifest:
    return load_scene("middlebury", real_data_dir, scene="templeSparseRing")


def _view_inputs(m: SceneManifest, k: int, reduce: int) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    v = m.views[k]
    flag = cv2.IMREAD_REDUCED_GRAYSCALE_4 if reduce == 4 else cv2.IMREAD_GRAYSCALE
    img = cv2.imread(str(m.resolve(v.image_path)), flag)
    assert img is not None
    K = torch.tensor(v.gt.K, dtype=torch.float64)
    K = scale_intrinsics(K, (v.height, v.width), img.shape[:2])
    return img, K, torch.tensor(v.gt.cam_from_world, dtype=torch.float64)


def _rotate_about_baseline(T_j: torch.Tensor, T_i: torch.Tensor, angle_deg: float) -> torch.Tensor:
    """Camera ``j`` rotated in place about the baseline axis (towards camera ``i``): every ray of
    ``j`` leaves its epipolar plane, so matches move across, not along, their epipolar lines."""
    c_i = -T_i[:3, :3].T @ T_i[:3, 3]
    axis = T_j[:3, :3] @ c_i + T_j[:3, 3]  # camera i's centre in camera j's frame
    rotvec = axis / axis.norm() * np.deg2rad(angle_deg)
    R = torch.from_numpy(cv2.Rodrigues(rotvec.numpy())[0])
    out = T_j.clone()
    out[:3, :3] = R @ T_j[:3, :3]
    out[:3, 3] = R @ T_j[:3, 3]
    return out


def _check_pair(m: SceneManifest, i: int, j: int, reduce: int) -> None:
    img_i, K_i, T_i = _view_inputs(m, i, reduce)
    img_j, K_j, T_j = _view_inputs(m, j, reduce)
    uv_i, uv_j = sift_inliers(img_i, img_j, nfeatures=4000)
    assert len(uv_i) >= MIN_INLIERS
    err = sampson_distance(fundamental_from_poses(K_i, T_i, K_j, T_j), uv_i, uv_j).sqrt()
    median = float(err.median())
    assert median < MEDIAN_MAX_PX, f"{m.scene_id} ({i}, {j}): median epipolar error {median:.3f} px"
    T_wrong = _rotate_about_baseline(T_j, T_i, 0.5)
    wrong = float(sampson_distance(fundamental_from_poses(K_i, T_i, K_j, T_wrong), uv_i, uv_j).sqrt().median())
    print(
        f"{m.scene_id} ({i}, {j}) at {img_i.shape[1]}x{img_i.shape[0]}: {len(uv_i)} inliers, "
        f"median {median:.3f} px (GT rotated 0.5 deg: {wrong:.2f} px)"
    )
    assert wrong > max(MEDIAN_MAX_PX, 10 * median)


def test_fountain_loads(fountain: SceneManifest, real_data_dir: Path) -> None:
    assert list_scenes("strecha", real_data_dir) == ["fountain-P11"]
    assert len(fountain.views) == 11 and [v.name for v in fountain.views][:2] == ["0000.jpg", "0001.jpg"]
    assert all((v.width, v.height) == (3072, 2048) for v in fountain.views)
    K = np.array(fountain.views[0].gt.K)
    np.testing.assert_allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], [2759.48, 2764.16, 1520.69, 1006.81])
    # Camera centres are the files' line 8: C = -R^T t.
    T = np.array(fountain.views[0].gt.cam_from_world)
    # (R has 6 decimals, so R R^T = I only to ~1e-6.)
    np.testing.assert_allclose(-T[:3, :3].T @ T[:3, 3], [-7.28137, -7.57667, 0.204446], atol=1e-4)


def test_temple_loads(temple: SceneManifest) -> None:
    assert len(temple.views) == 16 and temple.views[0].name == "templeSR0001.png"
    assert all((v.width, v.height) == (640, 480) for v in temple.views)
    # The README's tight bounding-box centre is in front of and inside every view.
    centre = np.array([(-0.073568 + 0.028855) / 2, (0.021728 + 0.181892) / 2, (-0.012445 + 0.062736) / 2])
    for v in temple.views:
        T, K = np.array(v.gt.cam_from_world), np.array(v.gt.K)
        x = T[:3, :3] @ centre + T[:3, 3]
        u, w = (K @ x)[:2] / x[2], x[2]
        assert w > 0 and 0 <= u[0] < 640 and 0 <= u[1] < 480


@pytest.mark.parametrize(("i", "j"), [(0, 1), (5, 6)])
def test_fountain_gt_is_epipolar_consistent(fountain: SceneManifest, i: int, j: int) -> None:
    _check_pair(fountain, i, j, reduce=4)


@pytest.mark.parametrize(("i", "j"), [(0, 1), (7, 8)])
def test_temple_gt_is_epipolar_consistent(temple: SceneManifest, i: int, j: int) -> None:
    _check_pair(temple, i, j, reduce=1)
