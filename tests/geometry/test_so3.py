"""Tests of selfgeom.geometry.so3: geodesic angle, quaternions, axis-angle, 6D, SVD projection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from selfgeom.errors import ShapeError
from selfgeom.geometry.so3 import (
    axis_angle_to_rotmat,
    geodesic_angle_rad,
    project_to_so3,
    quat_wxyz_to_rotmat,
    quat_xyzw_to_rotmat,
    rotation_6d_to_rotmat,
    rotmat_to_axis_angle,
    rotmat_to_quat_wxyz,
    rotmat_to_quat_xyzw,
    rotmat_to_rotation_6d,
)
from tests.geometry._helpers import F64, SEEDS, property_settings

PROPERTY = property_settings(80)
COMPONENT = st.floats(-1.0, 1.0, allow_nan=False)
QUATS = st.tuples(COMPONENT, COMPONENT, COMPONENT, COMPONENT).filter(
    lambda q: sum(c * c for c in q) > 1e-4
)
RZ90 = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=F64)


def random_rotations(seed: int, n: int, dtype=F64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_xyzw_to_rotmat(torch.randn(n, 4, generator=g, dtype=F64)).to(dtype)


def rotations_near_pi(dtype=F64) -> torch.Tensor:
    """180-degree rotations (and 180 - 1e-9, 180 - 1e-4) about axes that exercise every
    Shepperd branch and the diagonal directions."""
    axes = torch.tensor(
        [
            [1.0, 0, 0],
            [0, 1, 0],
            [0, 0, 1],
            [1, 1, 0],
            [1, 1, 1],
            [0.3, -0.2, 0.9],
            [-1, 2, -3],
        ],
        dtype=F64,
    )
    axes = axes / axes.norm(dim=-1, keepdim=True)
    angles = torch.tensor([math.pi, math.pi - 1e-9, math.pi - 1e-4], dtype=F64)
    return axis_angle_to_rotmat(
        (axes[:, None] * angles[None, :, None]).reshape(-1, 3)
    ).to(dtype)


def assert_rotation(R: torch.Tensor, atol: float) -> None:
    eye = torch.eye(3, dtype=R.dtype).expand(R.shape)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=atol, rtol=0)
    torch.testing.assert_close(
        torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=atol, rtol=0
    )


# ---------------------------------------------------------------- quaternions


def test_quaternion_orders_known_answer() -> None:
    s = math.sqrt(0.5)
    q_xyzw = torch.tensor([0.0, 0.0, s, s], dtype=F64)  # 90 deg about +z
    q_wxyz = torch.tensor([s, 0.0, 0.0, s], dtype=F64)
    torch.testing.assert_close(quat_xyzw_to_rotmat(q_xyzw), RZ90)
    torch.testing.assert_close(quat_wxyz_to_rotmat(q_wxyz), RZ90)
    torch.testing.assert_close(rotmat_to_quat_xyzw(RZ90), q_xyzw)
    torch.testing.assert_close(rotmat_to_quat_wxyz(RZ90), q_wxyz)
    # Not unit: normalised first. Negated: same rotation.
    torch.testing.assert_close(quat_xyzw_to_rotmat(-3 * q_xyzw), RZ90)


@PROPERTY
@given(q=QUATS)
def test_quat_to_rotmat_to_quat_equal_up_to_sign(
    q: tuple[float, float, float, float],
) -> None:
    q_xyzw = torch.tensor(q, dtype=F64)
    unit = q_xyzw / q_xyzw.norm()
    R = quat_xyzw_to_rotmat(q_xyzw)
    assert_rotation(R, 1e-12)
    back = rotmat_to_quat_xyzw(R)
    assert abs(float(back.norm()) - 1) < 1e-12
    assert float(back[3]) >= 0  # canonical sign
    assert (
        min(float((back - unit).abs().max()), float((back + unit).abs().max())) < 1e-12
    )
    back_wxyz = rotmat_to_quat_wxyz(R)
    torch.testing.assert_close(back_wxyz, back.roll(1, dims=-1))
    torch.testing.assert_close(quat_wxyz_to_rotmat(back_wxyz), R, atol=1e-12, rtol=0)


def test_quaternions_match_scipy() -> None:
    """scipy's Rotation uses scalar-last (x, y, z, w) quaternions."""
    R = random_rotations(0, 500)
    ref = Rotation.from_matrix(R.numpy()).as_quat()
    ref = np.where(ref[:, 3:] < 0, -ref, ref)
    np.testing.assert_allclose(rotmat_to_quat_xyzw(R).numpy(), ref, atol=1e-12)
    q = torch.randn(500, 4, generator=torch.Generator().manual_seed(1), dtype=F64)
    np.testing.assert_allclose(
        quat_xyzw_to_rotmat(q).numpy(),
        Rotation.from_quat(q.numpy()).as_matrix(),
        atol=1e-12,
    )


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 2e-6), (torch.float64, 1e-13)])
def test_quaternion_round_trip_near_180_degrees(dtype: torch.dtype, tol: float) -> None:
    R = rotations_near_pi(dtype)
    q = rotmat_to_quat_xyzw(R)
    assert q.dtype == dtype
    assert torch.isfinite(q).all()
    assert (q[..., 3] >= 0).all()
    torch.testing.assert_close(quat_xyzw_to_rotmat(q), R, atol=tol, rtol=0)


# ---------------------------------------------------------------- geodesic angle


def test_geodesic_angle_known_answers() -> None:
    eye = torch.eye(3, dtype=F64)
    torch.testing.assert_close(
        geodesic_angle_rad(RZ90, eye), torch.tensor(math.pi / 2, dtype=F64)
    )
    torch.testing.assert_close(
        geodesic_angle_rad(eye, RZ90), torch.tensor(math.pi / 2, dtype=F64)
    )
    assert float(geodesic_angle_rad(eye, eye)) == 0.0
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64))  # 180 deg about x
    torch.testing.assert_close(
        geodesic_angle_rad(flip, eye),
        torch.tensor(math.pi, dtype=F64),
        atol=1e-15,
        rtol=0,
    )


@pytest.mark.parametrize(
    "theta", [1e-9, 1e-7, 1e-4, 0.3, 2.0, math.pi - 1e-4, math.pi - 1e-8]
)
def test_geodesic_angle_accurate_near_0_and_pi(theta: float) -> None:
    """A clamped arccos loses about sqrt(eps) ~ 1e-8 rad at both ends; atan2 keeps full
    relative precision."""
    R_base = random_rotations(3, 6)
    axes = torch.nn.functional.normalize(
        torch.randn(6, 3, generator=torch.Generator().manual_seed(4), dtype=F64), dim=-1
    )
    R = axis_angle_to_rotmat(theta * axes) @ R_base
    angle = geodesic_angle_rad(R, R_base)
    torch.testing.assert_close(
        angle, torch.full((6,), theta, dtype=F64), rtol=1e-6, atol=1e-15
    )


@PROPERTY
@given(seed=SEEDS)
def test_geodesic_angle_is_a_bi_invariant_metric(seed: int) -> None:
    R_i, R_j, Q = random_rotations(seed, 3).unbind(0)
    d = geodesic_angle_rad(R_i, R_j)
    torch.testing.assert_close(geodesic_angle_rad(R_j, R_i), d)
    torch.testing.assert_close(
        geodesic_angle_rad(Q @ R_i, Q @ R_j), d, atol=1e-12, rtol=0
    )
    torch.testing.assert_close(
        geodesic_angle_rad(R_i @ Q, R_j @ Q), d, atol=1e-12, rtol=0
    )
    # Equals the textbook clamped arccos away from the ends; triangle inequality holds.
    cos = (((R_i @ R_j.T).trace() - 1) / 2).clamp(-1, 1)
    if 1e-3 < float(d) < math.pi - 1e-3:
        torch.testing.assert_close(d, torch.arccos(cos), atol=1e-10, rtol=0)
    assert (
        float(d)
        <= float(geodesic_angle_rad(R_i, Q) + geodesic_angle_rad(Q, R_j)) + 1e-12
    )


def test_geodesic_angle_gradient_is_finite_at_identity_and_pi() -> None:
    for R0 in (
        torch.eye(3, dtype=F64),
        torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64)),
    ):
        R = R0.clone().requires_grad_()
        angle = geodesic_angle_rad(R, torch.eye(3, dtype=F64))
        torch.testing.assert_close(
            angle.detach(), geodesic_angle_rad(R0, torch.eye(3, dtype=F64))
        )
        (grad,) = torch.autograd.grad(angle, R)
        assert torch.isfinite(grad).all()
    # Gradient through the rotation parametrisation used by a pose loss: finite at zero too.
    w = torch.zeros(3, dtype=F64, requires_grad=True)
    angle = geodesic_angle_rad(axis_angle_to_rotmat(w), torch.eye(3, dtype=F64))
    assert angle.item() == 0.0
    (grad,) = torch.autograd.grad(angle, w)
    assert torch.isfinite(grad).all()


def test_gradcheck_geodesic_angle_away_from_0_and_pi() -> None:
    R_i = random_rotations(5, 4)
    R_j = (
        axis_angle_to_rotmat(
            torch.tensor(
                [[0.3, 0, 0], [0, 1.0, 0.5], [2.0, 0.5, 0.5], [0.01, 0, 0]], dtype=F64
            )
        )
        @ R_i
    )
    assert torch.autograd.gradcheck(
        geodesic_angle_rad, (R_i.requires_grad_(), R_j.requires_grad_())
    )
    # d angle / d w = w / |w| for R = exp(w): the gradient of the loss a TTA step would see.
    w = torch.tensor([0.2, -0.4, 0.1], dtype=F64, requires_grad=True)
    angle = geodesic_angle_rad(axis_angle_to_rotmat(w), torch.eye(3, dtype=F64))
    (grad,) = torch.autograd.grad(angle, w)
    torch.testing.assert_close(grad, (w / w.norm()).detach(), atol=1e-12, rtol=0)


# ---------------------------------------------------------------- axis-angle


@PROPERTY
@given(seed=SEEDS, scale=st.sampled_from([1e-9, 1e-5, 1e-3, 0.1, 1.0, 3.0]))
def test_axis_angle_round_trip(seed: int, scale: float) -> None:
    g = torch.Generator().manual_seed(seed)
    v = torch.nn.functional.normalize(torch.randn(8, 3, generator=g, dtype=F64), dim=-1)
    v = v * scale * (0.5 + 0.5 * torch.rand(8, 1, generator=g, dtype=F64))
    R = axis_angle_to_rotmat(v)
    assert_rotation(R, 1e-12)
    np.testing.assert_allclose(
        R.numpy(), Rotation.from_rotvec(v.numpy()).as_matrix(), atol=1e-14
    )
    torch.testing.assert_close(rotmat_to_axis_angle(R), v, atol=1e-12, rtol=1e-9)


def test_axis_angle_near_and_at_pi() -> None:
    R = rotations_near_pi()
    v = rotmat_to_axis_angle(R)
    assert torch.isfinite(v).all()
    assert (v.norm(dim=-1) <= math.pi + 1e-12).all()
    torch.testing.assert_close(axis_angle_to_rotmat(v), R, atol=1e-12, rtol=0)
    ref = Rotation.from_matrix(R.numpy()).as_rotvec()
    # Equal to scipy up to the sign ambiguity of exactly-180-degree rotations.
    err = np.minimum(np.abs(v.numpy() - ref).max(1), np.abs(v.numpy() + ref).max(1))
    assert err.max() < 1e-7


def test_axis_angle_taylor_branch_is_continuous() -> None:
    """Just below and above the 1e-3 rad switch both branches match scipy to 1e-15."""
    axis = torch.tensor([0.6, -0.8, 0.0], dtype=F64)
    for theta in (1e-3 * (1 - 1e-9), 1e-3 * (1 + 1e-9)):
        ours = axis_angle_to_rotmat(axis * theta).numpy()
        np.testing.assert_allclose(
            ours, Rotation.from_rotvec((axis * theta).numpy()).as_matrix(), atol=1e-15
        )
        back = rotmat_to_axis_angle(torch.from_numpy(ours))
        torch.testing.assert_close(back, axis * theta, atol=1e-15, rtol=1e-10)


def test_gradcheck_axis_angle_including_small_angles() -> None:
    v = torch.tensor(
        [[0.3, -0.2, 0.5], [2e-4, 1e-4, -3e-4], [0.0, 0.0, 0.0], [1.0, 2.0, -0.5]],
        dtype=F64,
        requires_grad=True,
    )
    assert torch.autograd.gradcheck(axis_angle_to_rotmat, (v,))


# ---------------------------------------------------------------- 6D and 9D


def test_rotation_6d_uses_columns_gram_schmidt() -> None:
    """Zhou et al.: the two vectors are the first two columns; Gram-Schmidt keeps the first."""
    d6 = torch.tensor([2.0, 0.0, 0.0, 1.0, 3.0, 0.0], dtype=F64)
    torch.testing.assert_close(rotation_6d_to_rotmat(d6), torch.eye(3, dtype=F64))
    d6 = torch.tensor([0.0, 5.0, 0.0, -1.0, 1.0, 0.0], dtype=F64)  # a1 = +y, a2 ~ -x
    torch.testing.assert_close(rotation_6d_to_rotmat(d6), RZ90)


@PROPERTY
@given(seed=SEEDS)
def test_rotation_6d_round_trip_and_validity(seed: int) -> None:
    R = random_rotations(seed, 6)
    torch.testing.assert_close(
        rotation_6d_to_rotmat(rotmat_to_rotation_6d(R)), R, atol=1e-12, rtol=0
    )
    raw = torch.randn(6, 6, generator=torch.Generator().manual_seed(seed), dtype=F64)
    out = rotation_6d_to_rotmat(raw)
    assert_rotation(out, 1e-12)
    first = raw[:, :3] / raw[:, :3].norm(dim=-1, keepdim=True)
    torch.testing.assert_close(out[..., :, 0], first)


def test_project_to_so3() -> None:
    R = random_rotations(8, 5)
    torch.testing.assert_close(project_to_so3(R), R, atol=1e-12, rtol=0)
    torch.testing.assert_close(project_to_so3(R.reshape(5, 9)), R, atol=1e-12, rtol=0)
    noisy = R + 0.05 * torch.randn(
        5, 3, 3, generator=torch.Generator().manual_seed(0), dtype=F64
    )
    P = project_to_so3(noisy)
    assert_rotation(P, 1e-12)
    # It is the closest rotation: no random rotation near it is closer in Frobenius norm.
    d = (P - noisy).flatten(-2).norm(dim=-1)
    others = (
        axis_angle_to_rotmat(
            0.05
            * torch.randn(
                5, 20, 3, dtype=F64, generator=torch.Generator().manual_seed(1)
            )
        )
        @ P[:, None]
    )
    assert (
        d[:, None] <= (others - noisy[:, None]).flatten(-2).norm(dim=-1) + 1e-12
    ).all()
    # Known answer with det correction: diag(3, 2, -1) is closest to I, not to a reflection.
    torch.testing.assert_close(
        project_to_so3(torch.diag(torch.tensor([3.0, 2.0, -1.0], dtype=F64))),
        torch.eye(3, dtype=F64),
        atol=1e-12,
        rtol=0,
    )


def test_gradcheck_rotation_parametrisations() -> None:
    g = torch.Generator().manual_seed(9)
    d6 = torch.randn(3, 6, generator=g, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(rotation_6d_to_rotmat, (d6,))
    q = torch.randn(3, 4, generator=g, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(quat_xyzw_to_rotmat, (q,))
    assert torch.autograd.gradcheck(quat_wxyz_to_rotmat, (q,))
    M = (
        random_rotations(2, 3) + 0.1 * torch.randn(3, 3, 3, generator=g, dtype=F64)
    ).requires_grad_()
    assert torch.autograd.gradcheck(project_to_so3, (M,))


# ---------------------------------------------------------------- batches, dtypes, errors


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)], ids=["no_batch", "B", "BC"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_shapes_and_dtypes(batch: tuple[int, ...], dtype: torch.dtype) -> None:
    n = int(np.prod(batch)) if batch else 1
    R = random_rotations(1, n, dtype).reshape(*batch, 3, 3)
    outputs = {
        "quat_xyzw": (rotmat_to_quat_xyzw(R), (*batch, 4)),
        "quat_wxyz": (rotmat_to_quat_wxyz(R), (*batch, 4)),
        "axis_angle": (rotmat_to_axis_angle(R), (*batch, 3)),
        "rot_6d": (rotmat_to_rotation_6d(R), (*batch, 6)),
        "angle": (geodesic_angle_rad(R, R), batch),
        "from_quat": (quat_xyzw_to_rotmat(rotmat_to_quat_xyzw(R)), (*batch, 3, 3)),
        "from_wxyz": (quat_wxyz_to_rotmat(rotmat_to_quat_wxyz(R)), (*batch, 3, 3)),
        "from_aa": (axis_angle_to_rotmat(rotmat_to_axis_angle(R)), (*batch, 3, 3)),
        "from_6d": (rotation_6d_to_rotmat(rotmat_to_rotation_6d(R)), (*batch, 3, 3)),
        "svd": (project_to_so3(R), (*batch, 3, 3)),
    }
    tol = 5e-6 if dtype == torch.float32 else 1e-12
    for name, (out, shape) in outputs.items():
        assert out.shape == shape, name
        assert out.dtype == dtype, name
        if name.startswith("from_") or name == "svd":
            torch.testing.assert_close(out, R, atol=tol, rtol=0, msg=name)
    assert outputs["angle"][0].abs().max() <= tol


def test_shape_errors_are_clear() -> None:
    with pytest.raises(
        ShapeError, match=r"quat_xyzw must have shape \(\*B, 4\), got \(3,\)"
    ):
        quat_xyzw_to_rotmat(torch.zeros(3))
    with pytest.raises(ShapeError, match="R_j must have shape"):
        geodesic_angle_rad(torch.eye(3), torch.eye(4))
    with pytest.raises(ShapeError, match="rot_6d"):
        rotation_6d_to_rotmat(torch.zeros(2, 5))
    with pytest.raises(ShapeError, match="M must have shape"):
        project_to_so3(torch.zeros(2, 8))
    with pytest.raises(ShapeError, match="axis_angle"):
        axis_angle_to_rotmat(torch.zeros(4))
    with pytest.raises(ShapeError, match="floating dtype"):
        rotmat_to_quat_xyzw(torch.eye(3, dtype=torch.int32))
