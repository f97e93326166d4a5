"""Tests of selfgeom.geometry.epipolar: E, F, epipolar lines, Sampson and symmetric distances,
reprojection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from selfgeom.errors import ShapeError
from selfgeom.geometry.camera import intrinsics_from_params, to_homogeneous_pose
from selfgeom.geometry.epipolar import (
    epipolar_lines,
    essential_from_poses,
    fundamental_from_poses,
    reproject_pixels,
    sampson_distance,
    skew,
    symmetric_epipolar_distance,
)
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.selfcheck import make_two_view_scene
from tests.geometry._helpers import F64, SEEDS, property_settings

PROPERTY = property_settings(50)


def scene(seed: int, n: int = 32, dtype: torch.dtype = F64):
    return make_two_view_scene(
        torch.Generator().manual_seed(seed), n_points=n, dtype=dtype
    )


def K_of(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return intrinsics_from_params(
        *(torch.tensor(v, dtype=F64) for v in (fx, fy, cx, cy))
    )


def translation_pose(t: tuple[float, float, float]) -> torch.Tensor:
    T = torch.eye(4, dtype=F64)
    T[:3, 3] = torch.tensor(t, dtype=F64)
    return T


# ---------------------------------------------------------------- known answers


@PROPERTY
@given(seed=SEEDS)
def test_skew_is_cross_product(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    v, w = torch.randn(2, 4, 3, generator=g, dtype=F64)
    torch.testing.assert_close(
        (skew(v) @ w[..., None])[..., 0], torch.linalg.cross(v, w)
    )
    torch.testing.assert_close(skew(v).transpose(-1, -2), -skew(v))


def test_rectified_stereo_known_answer() -> None:
    """Camera j sits 1 unit right of camera i (x_cam_j = x_cam_i - (1, 0, 0)); equal K with
    focal f. By hand: E = [t]x R with t = (1, 0, 0), so x_i^T F x_j = (v_j - v_i) / f, i.e.
    F = [[0, 0, 0], [0, 0, -1], [0, 1, 0]] / f, whatever the principal point."""
    f = 500.0
    K = K_of(f, f, 320.0, 240.0)
    T_i, T_j = torch.eye(4, dtype=F64), translation_pose((-1.0, 0.0, 0.0))
    E_expected = torch.tensor([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=F64)
    torch.testing.assert_close(essential_from_poses(T_i, T_j), E_expected)
    F = fundamental_from_poses(K, T_i, K, T_j)
    torch.testing.assert_close(F, E_expected / f, atol=1e-15, rtol=0)

    # A vertical disparity d gives Sampson d^2 / 2 and symmetric distance 2 d^2 (px^2).
    uv_j = torch.tensor([[100.0, 200.0], [400.0, 50.0]], dtype=F64)
    d = torch.tensor([3.0, -0.5], dtype=F64)
    uv_i = uv_j + torch.stack([torch.tensor([37.0, -12.0], dtype=F64), d], dim=-1)
    torch.testing.assert_close(sampson_distance(F, uv_i, uv_j), d**2 / 2)
    torch.testing.assert_close(symmetric_epipolar_distance(F, uv_i, uv_j), 2 * d**2)
    # The epipolar line of x_j in image i is the row v = v_j: (0, -1, v_j) / f.
    lines = epipolar_lines(F, uv_j)
    expected = (
        torch.stack([torch.zeros(2), -torch.ones(2), uv_j[:, 1].float()], -1).double()
        / f
    )
    torch.testing.assert_close(lines, expected)


def test_forward_motion_epipole_is_principal_point() -> None:
    """Camera j 1 unit behind camera i (same orientation): the epipoles are the principal
    points, so every epipolar line of image i passes through (cx_i, cy_i)."""
    K_i, K_j = K_of(400.0, 420.0, 300.0, 200.0), K_of(600.0, 610.0, 310.0, 250.0)
    F = fundamental_from_poses(
        K_i, torch.eye(4, dtype=F64), K_j, translation_pose((0.0, 0.0, 1.0))
    )
    uv_j = torch.tensor([[10.0, 20.0], [500.0, 90.0], [0.0, 470.0]], dtype=F64)
    lines = epipolar_lines(F, uv_j)
    at_pp = lines @ torch.tensor([300.0, 200.0, 1.0], dtype=F64)
    assert at_pp.abs().max() < 1e-12 * lines.abs().max()


def test_sampson_matches_opencv() -> None:
    """cv2.sampsonDistance(pt1, pt2, F) uses pt2^T F pt1, so pt1 = x_j and pt2 = x_i."""
    s = scene(7, n=20)
    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    g = torch.Generator().manual_seed(0)
    uv_i = s.uv_i + 3 * torch.randn(s.uv_i.shape, generator=g, dtype=F64)
    ours = sampson_distance(F, uv_i, s.uv_j).numpy()
    F_np = F.numpy()
    ones = np.ones((20, 1))
    xi, xj = np.hstack([uv_i.numpy(), ones]), np.hstack([s.uv_j.numpy(), ones])
    ref = np.array([cv2.sampsonDistance(xj[k], xi[k], F_np) for k in range(20)])
    np.testing.assert_allclose(ours, ref, rtol=1e-9)
    lines_ref = cv2.computeCorrespondEpilines(
        s.uv_j.numpy().reshape(-1, 1, 2), 1, F_np
    )[:, 0]
    ours_lines = epipolar_lines(F, s.uv_j).numpy()
    ours_lines /= np.linalg.norm(
        ours_lines[:, :2], axis=1, keepdims=True
    )  # a^2 + b^2 = 1, as cv2
    ours_lines *= np.sign((ours_lines[:, :2] * lines_ref[:, :2]).sum(1, keepdims=True))
    np.testing.assert_allclose(ours_lines, lines_ref, rtol=1e-5, atol=1e-4)


def test_sampson_is_invariant_to_scale_of_F() -> None:
    """F is normalised before eps is added, so a tiny F (short baseline, long focal) gives the
    same value as a unit one."""
    s = scene(3)
    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    uv_i = s.uv_i + 1.0
    ref = sampson_distance(F, uv_i, s.uv_j)
    assert ref.min() > 1e-3
    for scale in (1e-12, 1e-6, 1e6):
        torch.testing.assert_close(
            sampson_distance(F * scale, uv_i, s.uv_j), ref, rtol=1e-10, atol=0
        )
        torch.testing.assert_close(
            symmetric_epipolar_distance(F * scale, uv_i, s.uv_j),
            symmetric_epipolar_distance(F, uv_i, s.uv_j),
            rtol=1e-10,
            atol=0,
        )
    zero = sampson_distance(torch.zeros(3, 3, dtype=F64), uv_i, s.uv_j)
    assert torch.equal(zero, torch.zeros_like(zero))


# ---------------------------------------------------------------- properties


@PROPERTY
@given(seed=SEEDS)
def test_exact_correspondences_satisfy_epipolar_constraint(seed: int) -> None:
    s = scene(seed)
    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    assert sampson_distance(F, s.uv_i, s.uv_j).sqrt().max() < 1e-7
    assert symmetric_epipolar_distance(F, s.uv_i, s.uv_j).sqrt().max() < 1e-7
    # Lines pass through the corresponding points, in both images.
    ones = torch.ones(s.uv_i.shape[0], 1, dtype=F64)
    l_i = epipolar_lines(F, s.uv_j)
    l_j = epipolar_lines(F.T, s.uv_i)
    dist_i = (l_i * torch.cat([s.uv_i, ones], -1)).sum(-1) / l_i[:, :2].norm(dim=-1)
    dist_j = (l_j * torch.cat([s.uv_j, ones], -1)).sum(-1) / l_j[:, :2].norm(dim=-1)
    assert dist_i.abs().max() < 1e-7 and dist_j.abs().max() < 1e-7
    # Swapping the views transposes F.
    F_ji = fundamental_from_poses(s.K_j, s.cam_from_world_j, s.K_i, s.cam_from_world_i)
    torch.testing.assert_close(F_ji, F.T, atol=1e-12 * F.abs().max().item(), rtol=0)


@PROPERTY
@given(seed=SEEDS, noise=st.floats(0.1, 20.0))
def test_sampson_and_symmetric_distance_swap_views(seed: int, noise: float) -> None:
    s = scene(seed)
    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    g = torch.Generator().manual_seed(seed)
    uv_i = s.uv_i + noise * torch.randn(s.uv_i.shape, generator=g, dtype=F64)
    uv_j = s.uv_j + noise * torch.randn(s.uv_j.shape, generator=g, dtype=F64)
    d = sampson_distance(F, uv_i, uv_j)
    torch.testing.assert_close(
        sampson_distance(F.T, uv_j, uv_i), d, rtol=1e-10, atol=1e-14
    )
    sym = symmetric_epipolar_distance(F, uv_i, uv_j)
    torch.testing.assert_close(
        symmetric_epipolar_distance(F.T, uv_j, uv_i), sym, rtol=1e-10, atol=1e-14
    )
    # With a, b the two squared line-gradient norms, Sampson is r^2/(a+b) and the symmetric
    # distance r^2/a + r^2/b >= 4 r^2/(a+b) (AM-HM, equality at a = b); eps in the
    # denominators perturbs this by a relative eps/(a+b) << 1e-6.
    assert bool((4 * d <= sym * (1 + 1e-6)).all())
    assert bool((d > 0).all())


@PROPERTY
@given(seed=SEEDS)
def test_reprojection_of_exact_correspondences_is_zero(seed: int) -> None:
    s = scene(seed)
    uv, z = reproject_pixels(
        s.uv_j, s.depth_j, s.K_j, s.cam_from_world_j, s.K_i, s.cam_from_world_i
    )
    torch.testing.assert_close(uv, s.uv_i, atol=1e-9, rtol=0)
    torch.testing.assert_close(z, s.depth_i, atol=1e-12, rtol=1e-12)
    uv_back, z_back = reproject_pixels(
        uv, z, s.K_i, s.cam_from_world_i[:3], s.K_j, s.cam_from_world_j[:3]
    )
    torch.testing.assert_close(uv_back, s.uv_j, atol=1e-9, rtol=0)
    torch.testing.assert_close(z_back, s.depth_j, atol=1e-12, rtol=1e-12)


def test_reproject_known_answer_pure_forward_motion() -> None:
    """Target camera 1 unit ahead of the source: a pixel at depth 2 moves to depth 1, and its
    offset from the principal point doubles."""
    K = K_of(100.0, 100.0, 50.0, 40.0)
    uv = torch.tensor([[60.0, 30.0]], dtype=F64)
    uv_t, z_t = reproject_pixels(
        uv,
        torch.tensor([2.0], dtype=F64),
        K,
        torch.eye(4, dtype=F64),
        K,
        translation_pose((0.0, 0.0, -1.0)),
    )
    torch.testing.assert_close(uv_t, torch.tensor([[70.0, 20.0]], dtype=F64))
    torch.testing.assert_close(z_t, torch.tensor([1.0], dtype=F64))


# ---------------------------------------------------------------- batches and dtypes


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)], ids=["no_batch", "B", "BC"])
def test_batch_shapes(batch: tuple[int, ...]) -> None:
    scenes = [scene(k, n=6) for k in range(int(np.prod(batch)) if batch else 1)]

    def stack(name: str) -> torch.Tensor:
        return torch.stack([getattr(sc, name) for sc in scenes]).reshape(
            *batch, *getattr(scenes[0], name).shape
        )

    K_i, K_j, T_i, T_j = (
        stack("K_i"),
        stack("K_j"),
        stack("cam_from_world_i"),
        stack("cam_from_world_j"),
    )
    uv_i, uv_j, z_j = stack("uv_i"), stack("uv_j"), stack("depth_j")
    F = fundamental_from_poses(K_i, T_i, K_j, T_j)
    assert F.shape == (*batch, 3, 3)
    assert essential_from_poses(T_i, T_j).shape == (*batch, 3, 3)
    noisy = uv_i + 0.7
    d = sampson_distance(F, noisy, uv_j)
    assert d.shape == symmetric_epipolar_distance(F, noisy, uv_j).shape == (*batch, 6)
    assert epipolar_lines(F, uv_j).shape == (*batch, 6, 3)
    uv, z = reproject_pixels(uv_j, z_j, K_j, T_j, K_i, T_i)
    assert uv.shape == (*batch, 6, 2) and z.shape == (*batch, 6)
    # Each batch element equals its own unbatched computation.
    last = scenes[-1]
    F_last = fundamental_from_poses(
        last.K_i, last.cam_from_world_i, last.K_j, last.cam_from_world_j
    )
    torch.testing.assert_close(
        d.reshape(-1, 6)[-1], sampson_distance(F_last, last.uv_i + 0.7, last.uv_j)
    )


def test_one_F_broadcasts_over_many_match_sets() -> None:
    s = scene(11, n=8)
    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    uv_i = (s.uv_i + torch.arange(4, dtype=F64)[:, None, None]).expand(4, 8, 2)
    d = sampson_distance(F, uv_i, s.uv_j)
    assert d.shape == (4, 8)
    torch.testing.assert_close(d[2], sampson_distance(F, uv_i[2], s.uv_j))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_is_kept_and_float32_is_accurate(dtype: torch.dtype) -> None:
    s = scene(5, n=64, dtype=dtype)
    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    assert F.dtype == dtype
    d = sampson_distance(F, s.uv_i, s.uv_j)
    uv, z = reproject_pixels(
        s.uv_j, s.depth_j, s.K_j, s.cam_from_world_j, s.K_i, s.cam_from_world_i
    )
    assert (
        d.dtype
        == uv.dtype
        == z.dtype
        == symmetric_epipolar_distance(F, s.uv_i, s.uv_j).dtype
        == dtype
    )
    tol_px = 2e-2 if dtype == torch.float32 else 1e-8
    assert d.sqrt().max() < tol_px
    assert (uv - s.uv_i).abs().max() < tol_px


# ---------------------------------------------------------------- gradients


def test_gradcheck_loss_paths() -> None:
    s = scene(2, n=4)
    K_i, K_j = s.K_i.clone().requires_grad_(), s.K_j.clone().requires_grad_()
    T_i = s.cam_from_world_i[:3].clone().requires_grad_()
    T_j = s.cam_from_world_j[:3].clone().requires_grad_()
    assert torch.autograd.gradcheck(fundamental_from_poses, (K_i, T_i, K_j, T_j))
    assert torch.autograd.gradcheck(essential_from_poses, (T_i, T_j))

    # The residuals themselves on well-scaled inputs: with pixel-sized coordinates x^T F x is
    # so curved in F[:2, :2] that gradcheck's finite differences (step 1e-6) are inaccurate.
    g = torch.Generator().manual_seed(1)
    F = torch.randn(3, 3, generator=g, dtype=F64).requires_grad_()
    a, b = (2 * torch.randn(2, 5, 2, generator=g, dtype=F64)).unbind(0)
    a, b = a.requires_grad_(), b.requires_grad_()
    assert torch.autograd.gradcheck(sampson_distance, (F, a, b))
    assert torch.autograd.gradcheck(symmetric_epipolar_distance, (F, a, b))
    assert torch.autograd.gradcheck(epipolar_lines, (F, b))
    # Pixel coordinates of the real scene, for the gradient with respect to the matches.
    uv_i = (s.uv_i + torch.randn(s.uv_i.shape, generator=g, dtype=F64)).requires_grad_()
    uv_j = s.uv_j.clone().requires_grad_()
    F_s = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    assert torch.autograd.gradcheck(
        lambda x, y: sampson_distance(F_s, x, y), (uv_i, uv_j)
    )
    # The EC loss differentiates sqrt(Sampson) through F built from the poses.
    assert torch.autograd.gradcheck(
        lambda a, b: sampson_distance(
            fundamental_from_poses(a, T_i, K_j, b), uv_i, uv_j
        ).sqrt(),
        (K_i, T_j),
    )
    depth = s.depth_j.clone().requires_grad_()
    assert torch.autograd.gradcheck(reproject_pixels, (uv_j, depth, K_j, T_j, K_i, T_i))


# ---------------------------------------------------------------- errors


def test_shape_errors_are_clear() -> None:
    F = torch.eye(3, dtype=F64)
    uv = torch.zeros(5, 2, dtype=F64)
    with pytest.raises(ShapeError, match="same number of correspondences"):
        sampson_distance(F, uv, torch.zeros(4, 2, dtype=F64))
    with pytest.raises(ShapeError, match=r"uv_i must have shape \(\*B, \?, 2\)"):
        sampson_distance(F, torch.zeros(5, 3, dtype=F64), uv)
    with pytest.raises(ShapeError, match="F must have shape"):
        symmetric_epipolar_distance(torch.eye(4, dtype=F64), uv, uv)
    with pytest.raises(ShapeError, match="share one dtype"):
        sampson_distance(F.float(), uv, uv)
    with pytest.raises(ShapeError, match="do not broadcast"):
        sampson_distance(F.expand(3, 3, 3), uv.expand(2, 5, 2), uv)
    with pytest.raises(ShapeError, match="v must have shape"):
        skew(torch.zeros(4, dtype=F64))
    with pytest.raises(ShapeError, match="cam_from_world_tgt"):
        reproject_pixels(
            uv,
            torch.ones(5, dtype=F64),
            F,
            torch.eye(4, dtype=F64),
            F,
            torch.eye(3, dtype=F64),
        )
    with pytest.raises(ShapeError, match="K_i"):
        fundamental_from_poses(
            torch.eye(2, dtype=F64), torch.eye(4, dtype=F64), F, torch.eye(4, dtype=F64)
        )


def test_fundamental_handles_rotation_only_as_zero() -> None:
    """No baseline: E = 0, so F = 0 and Sampson is 0 (not NaN) thanks to eps."""
    R = axis_angle_to_rotmat(torch.tensor([0.1, 0.2, 0.3], dtype=F64))
    T_j = to_homogeneous_pose(torch.cat([R, torch.zeros(3, 1, dtype=F64)], -1))
    K = K_of(300.0, 300.0, 100.0, 100.0)
    F = fundamental_from_poses(K, torch.eye(4, dtype=F64), K, T_j)
    assert F.abs().max() == 0
    d = sampson_distance(F, torch.ones(2, 2, dtype=F64), torch.ones(2, 2, dtype=F64))
    assert torch.isfinite(d).all()


def test_sampson_equals_kornias_and_differs_only_without_a_baseline() -> None:
    """kornia's ``sampson_epipolar_distance`` (``x2^T F x1``, so pts1 = x_j, pts2 = x_i) gives the same
    values, in float64 and float32; but for F = 0 (no baseline, e.g. a pair the model places at one
    position) it returns inf, which would make the EC loss and the filter unusable, where ours is 0.
    Guarded against that, kornia was not faster on one pair's matches (the filter's case), so the project
    keeps its own."""
    from kornia.geometry.epipolar import sampson_epipolar_distance

    s = scene(11, n=500)
    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    g = torch.Generator().manual_seed(1)
    uv_i = s.uv_i + 5 * torch.randn(s.uv_i.shape, generator=g, dtype=F64)
    ours = sampson_distance(F, uv_i, s.uv_j)
    # rtol: our eps (1e-12 on the unit-norm F's denominator) alone moves values by up to ~1e-7
    torch.testing.assert_close(sampson_epipolar_distance(s.uv_j, uv_i, F), ours, rtol=1e-6, atol=1e-12)
    F32, ui32, uj32 = F.float(), uv_i.float(), s.uv_j.float()
    ref = ours.clamp_min(1e-3)
    err_ours, err_kornia = (
        float(((value.double() - ours).abs() / ref).median())
        for value in (sampson_distance(F32, ui32, uj32), sampson_epipolar_distance(uj32, ui32, F32))
    )
    assert err_ours < 1e-4 and err_kornia < 1e-4  # float32: both ~1e-5 relative (kornia's elementwise form ~2x less)
    zero = torch.zeros(3, 3, dtype=F64)
    assert torch.isinf(sampson_epipolar_distance(s.uv_j, uv_i, zero)).all()
    assert (sampson_distance(zero, uv_i, s.uv_j) == 0).all()
