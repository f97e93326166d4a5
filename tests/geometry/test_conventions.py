"""Tests of selfgeom.geometry.conventions against the documented facts of each convention.

Each test quotes the fact it checks: ``docs/vfm-adapters.md`` (VGGT, pi3, DA3),
``docs/pipeline-notes.md`` and ``docs/da3-benchmark-protocol.md`` (COLMAP), and the READMEs of
the real scenes in ``../shared/data/real`` (Strecha fountain-P11, Middlebury templeSparseRing).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
from hypothesis import given

from selfgeom.errors import ShapeError
from selfgeom.geometry.camera import (
    camera_centers,
    intrinsics_from_params,
    invert_pose,
    pixel_grid,
    project_points,
    scale_intrinsics,
    transform_points,
)
from selfgeom.geometry.conventions import (
    K_from_colmap_K,
    cam_from_world_to_colmap,
    cam_from_world_to_opengl_world_from_cam,
    cam_from_world_to_pi3_camera_poses,
    cam_from_world_to_vggt_pose_encoding,
    colmap_K_from_K,
    colmap_px_from_px,
    colmap_to_cam_from_world,
    da3_extrinsics_to_cam_from_world,
    fov_from_intrinsics,
    intrinsics_from_fov,
    middlebury_to_cam_from_world,
    opengl_world_from_cam_to_cam_from_world,
    pi3_camera_poses_to_cam_from_world,
    px_from_colmap_px,
    strecha_to_cam_from_world,
    vggt_pose_encoding_to_cam_from_world,
)
from selfgeom.geometry.epipolar import fundamental_from_poses, sampson_distance
from selfgeom.geometry.so3 import axis_angle_to_rotmat, rotmat_to_quat_xyzw
from tests.geometry._helpers import F64, SEEDS, property_settings, random_pose
from tests.real_matches import sift_inliers

PROPERTY = property_settings(50)
REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


def scalar(v: float) -> torch.Tensor:
    return torch.tensor(v, dtype=F64)


# ---------------------------------------------------------------- VGGT


def test_vggt_fov_to_K_fact() -> None:
    """vfm-adapters §2: 'fx = (W/2) / tan(fov_w/2), fy = (H/2) / tan(fov_h/2); cx, cy are
    always W/2, H/2'. Non-square 280x518 input: fov_w = 2 atan(1/2) gives fx = W."""
    H, W = 280, 518
    fov_w = 2 * math.atan(0.5)
    fov_h = 2 * math.atan(1.0)  # fy = H/2
    K = intrinsics_from_fov(scalar(fov_h), scalar(fov_w), (H, W))
    expected = intrinsics_from_params(
        scalar(W), scalar(H / 2), scalar(W / 2), scalar(H / 2)
    )
    torch.testing.assert_close(K, expected)
    fh, fw = fov_from_intrinsics(K, (H, W))
    torch.testing.assert_close(
        torch.stack([fh, fw]), torch.tensor([fov_h, fov_w], dtype=F64)
    )


def test_vggt_pose_encoding_fact_layout_and_frame() -> None:
    """vfm-adapters §1: 'pose_enc [B,S,9]: T, quat xyzw, fov_h, fov_w -> w2c'; §2: 'The
    quaternion is scalar-last (xyzw)' and the extrinsics are 'OpenCV, camera-from-world'.

    A 90-degree rotation about +z written scalar-last, translation (1, 2, 3): the world
    origin must land at camera point t, and world +x at camera +y."""
    s = math.sqrt(0.5)
    enc = torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0, s, s, 1.0, 1.2], dtype=F64)
    T, K = vggt_pose_encoding_to_cam_from_world(enc, (252, 336))
    world = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=F64)
    torch.testing.assert_close(
        transform_points(T, world),
        torch.tensor([[1.0, 2.0, 3.0], [1.0, 3.0, 3.0]], dtype=F64),
    )
    assert T.shape == (4, 4) and K.shape == (3, 3)
    torch.testing.assert_close(
        K[:2, 2], torch.tensor([168.0, 126.0], dtype=F64)
    )  # (W/2, H/2)
    torch.testing.assert_close(
        K[1, 1], 126.0 / torch.tan(scalar(0.5))
    )  # fy uses fov_h = enc[7]
    torch.testing.assert_close(
        K[0, 0], 168.0 / torch.tan(scalar(0.6))
    )  # fx uses fov_w = enc[8]


@PROPERTY
@given(seed=SEEDS)
def test_vggt_pose_encoding_round_trip(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    enc = torch.cat(
        [
            torch.randn(2, 5, 7, generator=g, dtype=F64),
            0.5 + 1.5 * torch.rand(2, 5, 2, generator=g, dtype=F64),
        ],
        dim=-1,
    )
    T, K = vggt_pose_encoding_to_cam_from_world(enc, (294, 518))
    back = cam_from_world_to_vggt_pose_encoding(T, K, (294, 518))
    q = enc[..., 3:7] / enc[..., 3:7].norm(dim=-1, keepdim=True)
    q = torch.where(q[..., 3:] < 0, -q, q)
    torch.testing.assert_close(back[..., :3], enc[..., :3])
    torch.testing.assert_close(back[..., 3:7], q, atol=1e-12, rtol=0)
    torch.testing.assert_close(back[..., 7:], enc[..., 7:], atol=1e-12, rtol=0)
    T2, K2 = vggt_pose_encoding_to_cam_from_world(back, (294, 518))
    torch.testing.assert_close(T2, T, atol=1e-12, rtol=0)
    torch.testing.assert_close(K2, K)


def test_vggt_principal_point_is_half_a_pixel_off_the_grid_centre() -> None:
    """Module docstring: VGGT/DA3 use K with an arange pixel grid, so (W/2, H/2) is kept
    verbatim in our centre-origin convention, half a pixel from the grid centre."""
    H, W = 4, 6
    K = intrinsics_from_fov(scalar(1.0), scalar(1.0), (H, W))
    grid_centre = pixel_grid(H, W, dtype=F64).reshape(-1, 2).mean(0)
    torch.testing.assert_close(
        K[:2, 2] - grid_centre, torch.tensor([0.5, 0.5], dtype=F64)
    )


# ---------------------------------------------------------------- pi3 and DA3


@PROPERTY
@given(seed=SEEDS)
def test_pi3_camera_poses_fact(seed: int) -> None:
    """vfm-adapters §3: 'points = camera_poses @ local_points' and 'camera_poses [B,N,4,4]
    c2w, OpenCV': our cam_from_world must map pi3's global points back to local_points."""
    g = torch.Generator().manual_seed(seed)
    camera_poses = random_pose(g, (2, 3))
    local = torch.randn(2, 3, 10, 3, generator=g, dtype=F64)
    local_h = torch.cat([local, torch.ones_like(local[..., :1])], dim=-1)
    points = (camera_poses[..., None, :, :] @ local_h[..., None])[
        ..., :3, 0
    ]  # camera_poses @ local
    T = pi3_camera_poses_to_cam_from_world(camera_poses)
    torch.testing.assert_close(transform_points(T, points), local, atol=1e-12, rtol=0)
    torch.testing.assert_close(
        cam_from_world_to_pi3_camera_poses(T), camera_poses, atol=1e-12, rtol=0
    )


def test_da3_extrinsics_fact() -> None:
    """vfm-adapters §4.2: 'extrinsics [B,N,3,4] w2c OpenCV'; DA3 projects x ~ K [R | t] X."""
    g = torch.Generator().manual_seed(0)
    w2c = random_pose(g, (1, 2))[..., :3, :]
    K = intrinsics_from_fov(
        torch.full((1, 2), 1.1, dtype=F64),
        torch.full((1, 2), 1.3, dtype=F64),
        (280, 504),
    )
    T = da3_extrinsics_to_cam_from_world(w2c)
    assert T.shape == (1, 2, 4, 4)
    torch.testing.assert_close(T[..., :3, :], w2c)
    in_front = torch.randn(1, 2, 5, 3, generator=g, dtype=F64) + torch.tensor(
        [0.0, 0.0, 4.0], dtype=F64
    )
    X = transform_points(invert_pose(w2c), in_front)
    Xh = torch.cat([X, torch.ones_like(X[..., :1])], -1)
    x = (K[..., None, :, :] @ w2c[..., None, :, :] @ Xh[..., None])[
        ..., 0
    ]  # K [R | t] X
    uv, _ = project_points(transform_points(T, X), K)
    torch.testing.assert_close(uv, x[..., :2] / x[..., 2:], atol=1e-9, rtol=0)
    torch.testing.assert_close(da3_extrinsics_to_cam_from_world(T), T)


# ---------------------------------------------------------------- COLMAP


@PROPERTY
@given(seed=SEEDS)
def test_colmap_pose_matches_pycolmap(seed: int) -> None:
    """pipeline-notes §5: 'pycolmap.Rotation3d(xyzw=…) names the quaternion order'; COLMAP's
    images.txt qvec is (QW, QX, QY, QZ) of cam_from_world."""
    g = torch.Generator().manual_seed(seed)
    T = random_pose(g)
    rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3].numpy()), T[:3, 3].numpy())
    qvec, tvec = cam_from_world_to_colmap(T)
    xyzw = np.asarray(rigid.rotation.quat)
    xyzw = xyzw if xyzw[3] >= 0 else -xyzw
    np.testing.assert_allclose(qvec.numpy(), np.roll(xyzw, 1), atol=1e-12)  # wxyz
    np.testing.assert_allclose(tvec.numpy(), np.asarray(rigid.translation), atol=1e-12)
    np.testing.assert_allclose(
        colmap_to_cam_from_world(qvec, tvec)[:3].numpy(), rigid.matrix(), atol=1e-12
    )
    from_pycolmap_quat = colmap_to_cam_from_world(
        torch.from_numpy(np.roll(xyzw, 1)), tvec
    )
    torch.testing.assert_close(from_pycolmap_quat, T, atol=1e-12, rtol=0)


def test_colmap_pixel_convention_fact() -> None:
    """pipeline-notes §5.1: 'Keypoints use COLMAP pixel coordinates: the centre of the top-left
    pixel is (0.5, 0.5)'. pycolmap's default principal point (W/2, H/2), the exact image centre,
    is the mean of our pixel grid ((W-1)/2, (H-1)/2) after conversion."""
    W, H = 640, 480
    cam = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 500.0, W, H
    )
    pp_colmap = torch.tensor([cam.principal_point_x, cam.principal_point_y], dtype=F64)
    torch.testing.assert_close(
        px_from_colmap_px(pp_colmap), pixel_grid(H, W, dtype=F64).reshape(-1, 2).mean(0)
    )
    torch.testing.assert_close(
        colmap_px_from_px(torch.zeros(2, dtype=F64)),
        torch.tensor([0.5, 0.5], dtype=F64),
    )


def test_colmap_K_fact_and_projection_agree_with_pycolmap() -> None:
    """da3-benchmark-protocol: COLMAP 'K = params[:4] with cx,cy -= 0.5'. Projecting with
    pycolmap (corner origin) equals our projection plus half a pixel."""
    fx, fy, cx_c, cy_c = 500.0, 510.0, 321.0, 239.0
    cam = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 500.0, 640, 480
    )
    cam.params = [fx, fy, cx_c, cy_c]
    K_colmap = intrinsics_from_params(
        scalar(fx), scalar(fy), scalar(cx_c), scalar(cy_c)
    )
    K = K_from_colmap_K(K_colmap)
    torch.testing.assert_close(
        K[:2, 2], torch.tensor([cx_c - 0.5, cy_c - 0.5], dtype=F64)
    )
    torch.testing.assert_close(colmap_K_from_K(K), K_colmap)
    p = torch.tensor([[0.1, -0.2, 1.0], [1.0, 0.5, 3.0]], dtype=F64)
    uv, _ = project_points(p, K)
    ref = np.asarray(cam.img_from_cam(p.numpy()))
    np.testing.assert_allclose(colmap_px_from_px(uv).numpy(), ref, atol=1e-9)
    torch.testing.assert_close(px_from_colmap_px(colmap_px_from_px(uv)), uv)


def test_colmap_K_shift_holds_with_skew() -> None:
    K = intrinsics_from_params(
        scalar(400.0), scalar(420.0), scalar(100.0), scalar(80.0)
    ).clone()
    K[0, 1] = 3.0
    p = torch.tensor([[0.3, 0.7, 2.0]], dtype=F64)
    torch.testing.assert_close(
        project_points(p, colmap_K_from_K(K))[0],
        colmap_px_from_px(project_points(p, K)[0]),
    )


# ---------------------------------------------------------------- OpenGL / NeRF


def test_opengl_known_answer() -> None:
    """OpenGL/NeRF camera-to-world: x right, y up, z back (the camera looks down -z). A GL camera
    at (0, 0, 5) with identity rotation looks at the origin: the origin is 5 units in front
    (+z in OpenCV) and a point above it (+y world) is above the image centre (v < cy)."""
    c2w_gl = torch.eye(4, dtype=F64)
    c2w_gl[2, 3] = 5.0
    T = opengl_world_from_cam_to_cam_from_world(c2w_gl)
    pts = transform_points(
        T, torch.tensor([[0.0, 0, 0], [0, 1, 0], [1, 0, 0]], dtype=F64)
    )
    torch.testing.assert_close(
        pts, torch.tensor([[0.0, 0, 5], [0, -1, 5], [1, 0, 5]], dtype=F64)
    )
    K = intrinsics_from_params(scalar(100.0), scalar(100.0), scalar(50.0), scalar(50.0))
    uv, _ = project_points(pts, K)
    assert uv[1, 1] < 50.0 and uv[2, 0] > 50.0
    torch.testing.assert_close(
        camera_centers(T), torch.tensor([0.0, 0.0, 5.0], dtype=F64)
    )


@PROPERTY
@given(seed=SEEDS)
def test_opengl_round_trip(seed: int) -> None:
    T = random_pose(torch.Generator().manual_seed(seed), (3,))
    gl = cam_from_world_to_opengl_world_from_cam(T)
    torch.testing.assert_close(
        opengl_world_from_cam_to_cam_from_world(gl), T, atol=1e-12, rtol=0
    )
    # Same camera centre; optical axis = -z of the GL frame = +z of the OpenCV frame.
    torch.testing.assert_close(gl[..., :3, 3], camera_centers(T), atol=1e-12, rtol=0)
    torch.testing.assert_close(
        -gl[..., :3, 2], invert_pose(T)[..., :3, 2], atol=1e-12, rtol=0
    )


# ---------------------------------------------------------------- Strecha and Middlebury


def test_strecha_fact_known_answer() -> None:
    """fountain-P11 README: 'R = camera-to-world rotation (columns = camera axes in world)',
    't = camera CENTRE in world coordinates', 'Projection: x ~ K [R^T | -R^T t] X_world'."""
    R = axis_angle_to_rotmat(torch.tensor([0.2, -0.5, 1.0], dtype=F64))
    C = torch.tensor([1.0, -2.0, 3.0], dtype=F64)
    T = strecha_to_cam_from_world(R, C)
    torch.testing.assert_close(T[:3, :3], R.T)
    torch.testing.assert_close(T[:3, 3], -R.T @ C)
    torch.testing.assert_close(camera_centers(T), C)
    # The camera's z axis (third column of R) points along the optical axis.
    torch.testing.assert_close(
        transform_points(T, (C + 2 * R[:, 2])[None])[0],
        torch.tensor([0.0, 0, 2], dtype=F64),
    )


def test_middlebury_fact_known_answer() -> None:
    """templeSparseRing README: 'P = K [R | t] -> R,t are WORLD-TO-CAMERA (x_cam = R X + t)'."""
    R = axis_angle_to_rotmat(torch.tensor([1.0, 0.5, -0.2], dtype=F64))
    t = torch.tensor([0.1, 0.2, 0.6], dtype=F64)
    T = middlebury_to_cam_from_world(R, t)
    X = torch.tensor([[0.01, -0.02, 0.03]], dtype=F64)
    torch.testing.assert_close(transform_points(T, X), X @ R.T + t)


def _read_strecha(name: str) -> tuple[torch.Tensor, torch.Tensor]:
    rows = (
        (REAL / "fountain-P11" / "gt_dense_cameras" / f"{name}.camera")
        .read_text()
        .split("\n")
    )
    nums = [[float(x) for x in row.split()] for row in rows]
    K = torch.tensor(nums[0:3], dtype=F64)
    return K, strecha_to_cam_from_world(
        torch.tensor(nums[4:7], dtype=F64), torch.tensor(nums[7], dtype=F64)
    )


@pytest.mark.skipif(
    not (REAL / "fountain-P11").is_dir(), reason="shared real data not present"
)
def test_strecha_fountain_gt_explains_real_matches() -> None:
    """fountain-P11 README: 'SIFT matches at 1/4 res + RANSAC inliers, GT fundamental matrix
    from the above projection: median symmetric epipolar error 0.3-0.45 px'. With our Strecha
    conversion, fundamental_from_poses and scale_intrinsics (3072x2048 -> 768x512, decoded at
    1/4 by libjpeg), the inliers' GT Sampson distance is well below a pixel; reading R as
    world-to-camera instead would give tens of pixels."""
    imgs = [
        cv2.imread(
            str(REAL / "fountain-P11" / "images" / f"{k:04d}.jpg"),
            cv2.IMREAD_REDUCED_GRAYSCALE_4,
        )
        for k in (0, 1)
    ]
    hw = imgs[0].shape[:2]
    assert hw == (512, 768)
    uv_a, uv_b = sift_inliers(*imgs, nfeatures=2000)
    assert len(uv_a) > 100
    (K_a, T_a), (K_b, T_b) = _read_strecha("0000.jpg"), _read_strecha("0001.jpg")
    K_a, K_b = (
        scale_intrinsics(K_a, (2048, 3072), hw),
        scale_intrinsics(K_b, (2048, 3072), hw),
    )
    d = sampson_distance(fundamental_from_poses(K_a, T_a, K_b, T_b), uv_a, uv_b).sqrt()
    assert float(d.median()) < 0.3 and float(torch.quantile(d, 0.9)) < 1.0
    wrong_a = middlebury_to_cam_from_world(
        T_a[:3, :3].T, -T_a[:3, :3].T @ camera_centers(T_a)
    )
    wrong_b = middlebury_to_cam_from_world(
        T_b[:3, :3].T, -T_b[:3, :3].T @ camera_centers(T_b)
    )
    d_wrong = sampson_distance(
        fundamental_from_poses(K_a, wrong_a, K_b, wrong_b), uv_a, uv_b
    ).sqrt()
    assert float(d_wrong.median()) > 10.0


def _read_middlebury() -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    rows = (REAL / "templeSparseRing" / "templeSR_par.txt").read_text().split("\n")
    out = []
    for row in rows[1 : 1 + int(rows[0])]:
        name, *vals = row.split()
        v = torch.tensor([float(x) for x in vals], dtype=F64)
        out.append(
            (
                name,
                v[:9].reshape(3, 3),
                middlebury_to_cam_from_world(v[9:18].reshape(3, 3), v[18:21]),
            )
        )
    return out


@pytest.mark.skipif(
    not (REAL / "templeSparseRing").is_dir(), reason="shared real data not present"
)
def test_middlebury_temple_gt_explains_real_matches() -> None:
    """templeSparseRing README: 'bounding-box centre projects in front of and inside the image
    in 16/16 views; SIFT matches vs GT fundamental matrix on two pairs: median epipolar error
    0.1-0.5 px'."""
    cams = _read_middlebury()
    assert len(cams) == 16
    lo, hi = (
        torch.tensor([-0.073568, 0.021728, -0.012445]),
        torch.tensor([0.028855, 0.181892, 0.062736]),
    )
    centre = ((lo + hi) / 2).double()[None]
    for _, K, T in cams:
        uv, z = project_points(transform_points(T, centre), K)
        assert float(z[0]) > 0
        assert 0 <= float(uv[0, 0]) < 640 and 0 <= float(uv[0, 1]) < 480
    (name_a, K_a, T_a), (name_b, K_b, T_b) = cams[0], cams[1]
    imgs = [
        cv2.imread(str(REAL / "templeSparseRing" / n), cv2.IMREAD_GRAYSCALE)
        for n in (name_a, name_b)
    ]
    uv_a, uv_b = sift_inliers(*imgs, nfeatures=2000)
    assert len(uv_a) > 50
    d = sampson_distance(fundamental_from_poses(K_a, T_a, K_b, T_b), uv_a, uv_b).sqrt()
    assert float(d.median()) < 0.5 and float(torch.quantile(d, 0.9)) < 1.5


# ---------------------------------------------------------------- batches, dtypes, errors


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_conversions_keep_dtype(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(3)
    T = random_pose(g, (2, 3)).to(dtype)
    K = intrinsics_from_fov(
        torch.full((2, 3), 1.0, dtype=dtype),
        torch.full((2, 3), 1.2, dtype=dtype),
        (280, 504),
    )
    enc = cam_from_world_to_vggt_pose_encoding(T, K, (280, 504))
    assert enc.shape == (2, 3, 9) and enc.dtype == dtype
    T2, K2 = vggt_pose_encoding_to_cam_from_world(enc, (280, 504))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(T2, T, atol=tol, rtol=0)
    torch.testing.assert_close(K2, K, atol=tol * 1e3, rtol=tol)
    qvec, tvec = cam_from_world_to_colmap(T)
    assert qvec.shape == (2, 3, 4) and qvec.dtype == dtype
    torch.testing.assert_close(
        colmap_to_cam_from_world(qvec, tvec), T, atol=tol, rtol=0
    )
    for out in (
        pi3_camera_poses_to_cam_from_world(T),
        cam_from_world_to_opengl_world_from_cam(T),
        da3_extrinsics_to_cam_from_world(T[..., :3, :]),
        colmap_K_from_K(K),
        strecha_to_cam_from_world(T[..., :3, :3], T[..., :3, 3]),
        middlebury_to_cam_from_world(T[..., :3, :3], T[..., :3, 3]),
    ):
        assert out.dtype == dtype and out.shape[:2] == (2, 3)
    assert torch.equal(rotmat_to_quat_xyzw(T[..., :3, :3]), enc[..., 3:7])


def test_shape_errors_are_clear() -> None:
    with pytest.raises(ShapeError, match=r"pose_enc must have shape \(\*B, 9\)"):
        vggt_pose_encoding_to_cam_from_world(torch.zeros(2, 8), (10, 10))
    with pytest.raises(ShapeError, match="image_hw"):
        vggt_pose_encoding_to_cam_from_world(torch.zeros(2, 9), (0, 10))
    with pytest.raises(ShapeError, match="camera_poses"):
        pi3_camera_poses_to_cam_from_world(torch.zeros(3, 3))
    with pytest.raises(ShapeError, match="qvec_wxyz"):
        colmap_to_cam_from_world(torch.zeros(3), torch.zeros(3))
    with pytest.raises(ShapeError, match="uv_px"):
        colmap_px_from_px(torch.zeros(4, 3))
    with pytest.raises(ShapeError, match="do not broadcast"):
        strecha_to_cam_from_world(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3))
    with pytest.raises(ShapeError, match="share one dtype"):
        middlebury_to_cam_from_world(torch.eye(3), torch.zeros(3, dtype=F64))
