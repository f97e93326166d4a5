"""Tests of selfgeom.geometry.camera: poses, projection, unprojection, grids, intrinsics scaling."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from selfgeom.errors import ShapeError
from selfgeom.geometry.camera import (
    camera_centers,
    depth_to_world_points,
    intrinsics_from_params,
    invert_pose,
    pixel_grid,
    project_points,
    relative_pose,
    scale_intrinsics,
    to_homogeneous_pose,
    transform_points,
    unproject_depth_map,
    unproject_pixels,
)
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from tests.geometry._helpers import F64, SEEDS, property_settings, random_pose

PROPERTY = property_settings(60)


def random_K(
    g: torch.Generator, batch: tuple[int, ...] = (), dtype=F64, skew: bool = False
):
    f = 200 + 600 * torch.rand(*batch, 2, generator=g, dtype=dtype)
    c = 100 + 400 * torch.rand(*batch, 2, generator=g, dtype=dtype)
    K = intrinsics_from_params(f[..., 0], f[..., 1], c[..., 0], c[..., 1])
    if skew:
        K = K.clone()
        K[..., 0, 1] = 5 * torch.randn(batch, generator=g, dtype=dtype)
    return K


def points_in_front(g: torch.Generator, batch: tuple[int, ...], n: int, dtype=F64):
    xy = torch.randn(*batch, n, 2, generator=g, dtype=dtype)
    z = 0.5 + 10 * torch.rand(*batch, n, 1, generator=g, dtype=dtype)
    return torch.cat([xy * z, z], dim=-1)


# ---------------------------------------------------------------- poses


@PROPERTY
@given(seed=SEEDS, as_3x4=st.booleans())
def test_invert_pose_is_rigid_inverse(seed: int, as_3x4: bool) -> None:
    g = torch.Generator().manual_seed(seed)
    T = random_pose(g, (5,))
    T_in = T[..., :3, :] if as_3x4 else T
    eye = torch.eye(4, dtype=F64)
    torch.testing.assert_close(
        invert_pose(T_in) @ T, eye.expand(5, 4, 4), atol=1e-12, rtol=0
    )
    torch.testing.assert_close(
        T @ invert_pose(T_in), eye.expand(5, 4, 4), atol=1e-12, rtol=0
    )
    torch.testing.assert_close(
        invert_pose(T_in), torch.linalg.inv(T), atol=1e-12, rtol=0
    )


def test_to_homogeneous_pose_known_answer() -> None:
    T34 = torch.arange(12, dtype=F64).reshape(3, 4)
    T = to_homogeneous_pose(T34)
    assert T.shape == (4, 4)
    torch.testing.assert_close(T[:3], T34)
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0, 0, 1], dtype=F64))
    T44 = torch.eye(4, dtype=F64)
    assert to_homogeneous_pose(T44) is T44


def test_transform_points_known_answer() -> None:
    # 90 deg about +z maps x to y; then translate by (1, 2, 3).
    T = torch.tensor([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3]], dtype=F64)
    p = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=F64)
    expected = torch.tensor([[1.0, 3, 3], [0, 2, 3], [1, 2, 4]], dtype=F64)
    torch.testing.assert_close(transform_points(T, p), expected)


@PROPERTY
@given(seed=SEEDS)
def test_relative_pose_composes(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    T_i, T_j = random_pose(g, (3,)), random_pose(g, (3,))
    T_ij = relative_pose(T_i, T_j)
    torch.testing.assert_close(T_ij @ T_j, T_i, atol=1e-12, rtol=0)
    p_world = torch.randn(3, 7, 3, generator=g, dtype=F64)
    via_world = transform_points(T_i, p_world)
    via_j = transform_points(T_ij, transform_points(T_j, p_world))
    torch.testing.assert_close(via_j, via_world, atol=1e-11, rtol=0)


def test_camera_centers_map_to_camera_origin() -> None:
    g = torch.Generator().manual_seed(0)
    T = random_pose(g, (4, 2))
    C = camera_centers(T)
    assert C.shape == (4, 2, 3)
    torch.testing.assert_close(
        transform_points(T, C[..., None, :])[..., 0, :],
        torch.zeros(4, 2, 3, dtype=F64),
        atol=1e-12,
        rtol=0,
    )
    torch.testing.assert_close(camera_centers(T[..., :3, :]), C)
    # Known answer: identity rotation, t = (1, 2, 3) -> centre (-1, -2, -3).
    T0 = torch.eye(4, dtype=F64)
    T0[:3, 3] = torch.tensor([1.0, 2, 3])
    torch.testing.assert_close(
        camera_centers(T0), torch.tensor([-1.0, -2, -3], dtype=F64)
    )


# ---------------------------------------------------------------- projection


def test_project_points_known_answer() -> None:
    K = intrinsics_from_params(
        *(torch.tensor(v, dtype=F64) for v in (100.0, 200.0, 10.0, 20.0))
    )
    p = torch.tensor([[1.0, 2.0, 4.0], [0.0, 0.0, 2.0]], dtype=F64)
    uv, z = project_points(p, K)
    torch.testing.assert_close(
        uv, torch.tensor([[35.0, 120.0], [10.0, 20.0]], dtype=F64)
    )
    torch.testing.assert_close(z, torch.tensor([4.0, 2.0], dtype=F64))
    # The principal point is where the optical axis lands (centre-origin pixel coordinates).
    back = unproject_pixels(
        torch.tensor([[10.0, 20.0]], dtype=F64), torch.tensor([3.0], dtype=F64), K
    )
    torch.testing.assert_close(back, torch.tensor([[0.0, 0.0, 3.0]], dtype=F64))


def test_project_points_behind_camera_stays_finite_and_reports_z() -> None:
    K = torch.eye(3, dtype=F64)
    p = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, -2.0]], dtype=F64)
    uv, z = project_points(p, K, eps=1e-6)
    assert torch.isfinite(uv).all()
    torch.testing.assert_close(z, torch.tensor([0.0, -2.0], dtype=F64))
    torch.testing.assert_close(uv[0], torch.tensor([1e6, 1e6], dtype=F64))


@PROPERTY
@given(seed=SEEDS, skew=st.booleans())
def test_project_then_unproject_is_identity(seed: int, skew: bool) -> None:
    g = torch.Generator().manual_seed(seed)
    K = random_K(g, (2,), skew=skew)
    p = points_in_front(g, (2,), 9)
    uv, z = project_points(p, K)
    torch.testing.assert_close(unproject_pixels(uv, z, K), p, atol=1e-10, rtol=1e-10)
    uv2, z2 = project_points(unproject_pixels(uv, z, K), K)
    torch.testing.assert_close(uv2, uv, atol=1e-9, rtol=0)
    torch.testing.assert_close(z2, z)


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)], ids=["no_batch", "B", "BC"])
def test_batch_shapes(batch: tuple[int, ...]) -> None:
    g = torch.Generator().manual_seed(1)
    K = random_K(g, batch)
    p = points_in_front(g, batch, 5)
    T = random_pose(g, batch)
    uv, z = project_points(p, K)
    assert uv.shape == (*batch, 5, 2) and z.shape == (*batch, 5)
    assert unproject_pixels(uv, z, K).shape == (*batch, 5, 3)
    assert transform_points(T, p).shape == (*batch, 5, 3)
    assert invert_pose(T).shape == (*batch, 4, 4)
    assert relative_pose(T, T).shape == (*batch, 4, 4)
    assert camera_centers(T).shape == (*batch, 3)
    depth = 1 + torch.rand(*batch, 4, 6, generator=g, dtype=F64)
    assert unproject_depth_map(depth, K).shape == (*batch, 4, 6, 3)
    assert depth_to_world_points(depth, K, T).shape == (*batch, 4, 6, 3)
    assert scale_intrinsics(K, (4, 6), (8, 12)).shape == (*batch, 3, 3)
    # Every batch element equals the unbatched computation.
    if batch:
        flat_uv = project_points(p.reshape(-1, 5, 3)[-1], K.reshape(-1, 3, 3)[-1])[0]
        torch.testing.assert_close(uv.reshape(-1, 5, 2)[-1], flat_uv)


def test_batch_dims_broadcast() -> None:
    g = torch.Generator().manual_seed(2)
    K = random_K(g)  # one camera for a (4, 5) batch of point sets
    p = points_in_front(g, (4, 5), 3)
    uv, _ = project_points(p, K)
    assert uv.shape == (4, 5, 3, 2)
    torch.testing.assert_close(uv[2, 1], project_points(p[2, 1], K)[0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_is_kept(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(3)
    K = random_K(g, dtype=dtype)
    p = points_in_front(g, (), 8, dtype=dtype)
    T = random_pose(g, dtype=dtype)
    uv, z = project_points(p, K)
    assert uv.dtype == z.dtype == dtype
    back = unproject_pixels(uv, z, K)
    assert back.dtype == dtype
    assert transform_points(T, p).dtype == invert_pose(T).dtype == dtype
    assert pixel_grid(2, 3, dtype=dtype).dtype == dtype
    assert scale_intrinsics(K, (2, 2), (4, 4)).dtype == dtype
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(back, p, atol=tol, rtol=tol)


# ---------------------------------------------------------------- grids and depth maps


def test_pixel_grid_is_centre_origin_u_col_v_row() -> None:
    grid = pixel_grid(3, 4, dtype=F64)
    assert grid.shape == (3, 4, 2)
    torch.testing.assert_close(grid[0, 0], torch.tensor([0.0, 0.0], dtype=F64))
    torch.testing.assert_close(
        grid[2, 1], torch.tensor([1.0, 2.0], dtype=F64)
    )  # (u=col, v=row)
    torch.testing.assert_close(
        grid[..., 0].mean(), torch.tensor(1.5, dtype=F64)
    )  # (W-1)/2
    with pytest.raises(ShapeError):
        pixel_grid(0, 4)


def test_unproject_depth_map_matches_pixelwise_unprojection() -> None:
    g = torch.Generator().manual_seed(4)
    K = random_K(g, (2,), skew=True)
    depth = 1 + 5 * torch.rand(2, 3, 5, generator=g, dtype=F64)
    pts = unproject_depth_map(depth, K)
    uv = pixel_grid(3, 5, dtype=F64)
    expected = unproject_pixels(
        uv.reshape(1, 15, 2).expand(2, 15, 2), depth.reshape(2, 15), K
    )
    torch.testing.assert_close(pts, expected.reshape(2, 3, 5, 3))
    torch.testing.assert_close(pts[..., 2], depth)
    # Reprojecting the points lands on the grid: pixel (r, c) at (u, v) = (c, r).
    uv_back, _ = project_points(pts.reshape(2, 15, 3), K)
    torch.testing.assert_close(
        uv_back, uv.reshape(1, 15, 2).expand(2, 15, 2), atol=1e-9, rtol=0
    )


def test_depth_to_world_points_round_trip() -> None:
    g = torch.Generator().manual_seed(5)
    K, T = random_K(g, (2,)), random_pose(g, (2,))
    depth = 1 + 5 * torch.rand(2, 4, 3, generator=g, dtype=F64)
    world = depth_to_world_points(depth, K, T[..., :3, :])
    cam = transform_points(T, world.reshape(2, 12, 3)).reshape(2, 4, 3, 3)
    torch.testing.assert_close(cam, unproject_depth_map(depth, K), atol=1e-10, rtol=0)


# ---------------------------------------------------------------- intrinsics scaling


def test_scale_intrinsics_known_answer_centre_convention() -> None:
    # A 4x4 image with the principal point at its exact centre (1.5, 1.5), halved to 2x2:
    # the centre becomes (0.5, 0.5), not 0.75.
    K = intrinsics_from_params(
        *(torch.tensor(v, dtype=F64) for v in (10.0, 20.0, 1.5, 1.5))
    )
    K2 = scale_intrinsics(K, (4, 4), (2, 2))
    expected = intrinsics_from_params(
        *(torch.tensor(v, dtype=F64) for v in (5.0, 10.0, 0.5, 0.5))
    )
    torch.testing.assert_close(K2, expected)
    # Anisotropic: (H, W) = (480, 640) -> (240, 320) and (120, 640).
    K3 = scale_intrinsics(K, (480, 640), (120, 640))
    torch.testing.assert_close(K3[0], K[0])
    torch.testing.assert_close(
        K3[1, 1:], torch.tensor([5.0, (1.5 + 0.5) / 4 - 0.5], dtype=F64)
    )


@PROPERTY
@given(
    seed=SEEDS,
    h0=st.integers(8, 1000),
    w0=st.integers(8, 1000),
    h1=st.integers(8, 1000),
    w1=st.integers(8, 1000),
)
def test_scale_intrinsics_maps_pixel_edges_to_pixel_edges(seed, h0, w0, h1, w1) -> None:
    g = torch.Generator().manual_seed(seed)
    K = random_K(g, skew=True)
    p = points_in_front(g, (), 6)
    uv0, _ = project_points(p, K)
    uv1, _ = project_points(p, scale_intrinsics(K, (h0, w0), (h1, w1)))
    s = torch.tensor([w1 / w0, h1 / h0], dtype=F64)
    torch.testing.assert_close(uv1, (uv0 + 0.5) * s - 0.5, atol=1e-8, rtol=1e-10)
    back = scale_intrinsics(scale_intrinsics(K, (h0, w0), (h1, w1)), (h1, w1), (h0, w0))
    torch.testing.assert_close(back, K, atol=1e-9, rtol=1e-12)


# ---------------------------------------------------------------- gradients


def test_gradcheck_project_unproject_transform() -> None:
    g = torch.Generator().manual_seed(6)
    p = points_in_front(g, (2,), 3).requires_grad_()
    K = random_K(g, (2,), skew=True).requires_grad_()
    assert torch.autograd.gradcheck(lambda p_, K_: project_points(p_, K_), (p, K))
    uv = (300 * torch.rand(2, 3, 2, generator=g, dtype=F64)).requires_grad_()
    depth = (1 + torch.rand(2, 3, generator=g, dtype=F64)).requires_grad_()
    assert torch.autograd.gradcheck(unproject_pixels, (uv, depth, K))
    T = random_pose(g, (2,))[..., :3, :].clone().requires_grad_()
    assert torch.autograd.gradcheck(transform_points, (T, p))
    d_map = (1 + torch.rand(2, 2, 3, generator=g, dtype=F64)).requires_grad_()
    assert torch.autograd.gradcheck(depth_to_world_points, (d_map, K, T))


# ---------------------------------------------------------------- errors


def test_shape_errors_are_clear() -> None:
    K = torch.eye(3, dtype=F64)
    with pytest.raises(
        ShapeError, match=r"points_cam must have shape \(\*B, \?, 3\), got \(5, 2\)"
    ):
        project_points(torch.zeros(5, 2, dtype=F64), K)
    with pytest.raises(ShapeError, match="K must have shape"):
        project_points(torch.zeros(5, 3, dtype=F64), torch.eye(4, dtype=F64))
    with pytest.raises(ShapeError, match=r"\(\*B, 3, 4\) or \(\*B, 4, 4\)"):
        invert_pose(torch.eye(3, dtype=F64))
    with pytest.raises(ShapeError, match="must be a torch.Tensor"):
        invert_pose([[1.0, 0.0]])  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="floating dtype"):
        project_points(torch.zeros(5, 3, dtype=torch.int64), K)
    with pytest.raises(ShapeError, match="share one dtype"):
        project_points(torch.zeros(5, 3, dtype=torch.float32), K)
    with pytest.raises(ShapeError, match="do not broadcast"):
        project_points(torch.zeros(2, 5, 3, dtype=F64), K.expand(3, 3, 3))
    with pytest.raises(ShapeError, match="disagree"):
        unproject_pixels(torch.zeros(5, 2, dtype=F64), torch.ones(4, dtype=F64), K)
    with pytest.raises(ShapeError, match="positive"):
        scale_intrinsics(K, (0, 4), (2, 2))
    with pytest.raises(ShapeError):
        transform_points(torch.eye(4, dtype=F64), torch.zeros(3, dtype=F64))


def test_large_rotation_pose_inverse_float32() -> None:
    R = axis_angle_to_rotmat(
        torch.tensor([0.0, 0.0, math.pi * 0.999], dtype=torch.float32)
    )
    T = to_homogeneous_pose(
        torch.cat([R, torch.tensor([[100.0], [-50.0], [3.0]])], dim=-1)
    )
    torch.testing.assert_close(invert_pose(T) @ T, torch.eye(4), atol=1e-5, rtol=0)
