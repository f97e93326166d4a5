"""Rotations: geodesic angle, quaternions, axis-angle, 6D and 9D parametrisations.

All functions are pure torch, batched over leading dims ``*B``, and keep the input dtype
(float32 or float64). Rotation matrices act on column vectors (``x' = R x``).

Quaternion orders are explicit in every name: ``quat_xyzw`` is scalar-last (VGGT, pycolmap's
``Rotation3d(xyzw=...)``, scipy), ``quat_wxyz`` is scalar-first (COLMAP ``images.txt`` qvec,
kornia). Quaternions returned by this module are unit and canonical: ``w >= 0``.
"""

from __future__ import annotations

import logging

import torch

from selfgeom.geometry.checks import check_tensor

logger = logging.getLogger(__name__)

__all__ = [
    "axis_angle_to_rotmat",
    "geodesic_angle_rad",
    "project_to_so3",
    "quat_wxyz_to_rotmat",
    "quat_xyzw_to_rotmat",
    "rotation_6d_to_rotmat",
    "rotmat_to_axis_angle",
    "rotmat_to_quat_wxyz",
    "rotmat_to_quat_xyzw",
    "rotmat_to_rotation_6d",
    "skew",
]

# Below this angle (rad) the Rodrigues coefficients use their Taylor series; the truncation
# error of the kept terms is O(theta^6) < 1e-18, far below float64 resolution.
_SMALL_ANGLE_RAD = 1e-3


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]x`` with ``[v]x @ w == cross(v, w)``.

    Args:
        v: ``(*B, 3)``.

    Returns:
        ``(*B, 3, 3)``.
    """
    check_tensor("v", v, (3,))
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(
        *v.shape[:-1], 3, 3
    )


def _vee(m: torch.Tensor) -> torch.Tensor:
    """``(m[2,1] - m[1,2], m[0,2] - m[2,0], m[1,0] - m[0,1])``: twice the axial vector of the
    antisymmetric part of ``m`` (``(*B, 3, 3) -> (*B, 3)``)."""
    return torch.stack(
        [
            m[..., 2, 1] - m[..., 1, 2],
            m[..., 0, 2] - m[..., 2, 0],
            m[..., 1, 0] - m[..., 0, 1],
        ],
        dim=-1,
    )


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last dim whose gradient is 0 (not NaN) at the zero vector."""
    sq = (v * v).sum(-1)
    pos = sq > 0
    return torch.where(
        pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq)
    )


def _angle_of(m: torch.Tensor) -> torch.Tensor:
    """Rotation angle of ``m`` (*B,3,3) in [0, pi] as ``atan2(2 sin, 2 cos)``."""
    cos2 = m.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0  # 2 cos(theta)
    sin2 = _safe_norm(_vee(m))  # 2 sin(theta) >= 0
    return torch.atan2(sin2, cos2)


def geodesic_angle_rad(R_i: torch.Tensor, R_j: torch.Tensor) -> torch.Tensor:
    """Geodesic distance on SO(3): the angle of ``R_i @ R_j^T``, in radians, in ``[0, pi]``.

    For exact rotations this equals ``arccos((tr(R_i R_j^T) - 1) / 2)``. It is evaluated as
    ``atan2(||vee(M - M^T)||, tr(M) - 1)`` with ``M = R_i R_j^T`` (both arguments are
    ``2 sin`` and ``2 cos`` of the angle). Unlike the clamped arccos, whose derivative is
    infinite at 0 and pi, this form has a bounded gradient everywhere and full precision near
    both ends. At exactly zero angle the norm's gradient is defined as 0, so the gradient is
    finite (zero) at the identity. For inputs that are not exactly orthonormal the two formulas
    differ at the level of the orthonormality error.

    Args:
        R_i, R_j: ``(*B, 3, 3)`` rotation matrices (batch dims broadcast).

    Returns:
        ``(*B,)`` angle in radians.
    """
    check_tensor("R_i", R_i, (3, 3))
    check_tensor("R_j", R_j, (3, 3))
    return _angle_of(R_i @ R_j.transpose(-1, -2))


def quat_xyzw_to_rotmat(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a quaternion ``(x, y, z, w)``; the input is normalised first.

    Args:
        quat_xyzw: ``(*B, 4)``, any non-zero norm; ``q`` and ``-q`` give the same matrix.

    Returns:
        ``(*B, 3, 3)``.
    """
    check_tensor("quat_xyzw", quat_xyzw, (4,))
    q = quat_xyzw / torch.linalg.vector_norm(quat_xyzw, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat_xyzw(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix.

    Shepperd's method: of the four algebraically equivalent formulas, the one whose pivot
    (``1 + tr``, ``1 + 2 R_kk - tr``) is largest is used. That pivot is >= 1 for any rotation,
    so no branch divides by a small number, including near 180 degrees. The result is
    normalised, which also absorbs a slightly non-orthonormal input.

    Args:
        R: ``(*B, 3, 3)``.

    Returns:
        ``(*B, 4)``; for 180-degree rotations (``w == 0``) the sign is the one Shepperd's
        branch produces (``q`` and ``-q`` are then both canonical).
    """
    check_tensor("R", R, (3, 3))
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2) from the diagonal.
    pivots = torch.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    # Each candidate row is 4 * (branch component) * (x, y, z, w).
    candidates = torch.stack(
        [
            torch.stack(
                [m21 - m12, m02 - m20, m10 - m01, pivots[..., 0]], dim=-1
            ),  # w branch
            torch.stack(
                [pivots[..., 1], m01 + m10, m02 + m20, m21 - m12], dim=-1
            ),  # x branch
            torch.stack(
                [m01 + m10, pivots[..., 2], m12 + m21, m02 - m20], dim=-1
            ),  # y branch
            torch.stack(
                [m02 + m20, m12 + m21, pivots[..., 3], m10 - m01], dim=-1
            ),  # z branch
        ],
        dim=-2,
    )
    # Unselected branches may have pivots <= 0; clamping keeps their (discarded) values and
    # gradients finite. The selected pivot is >= 1, so the clamp never touches it.
    denom = 2.0 * torch.sqrt(pivots.clamp_min(0.1))
    candidates = candidates / denom[..., None]
    best = pivots.argmax(dim=-1)
    idx = best[..., None, None].expand(*best.shape, 1, 4)
    q = candidates.gather(-2, idx).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quat_wxyz_to_rotmat(quat_wxyz: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a scalar-first quaternion ``(w, x, y, z)`` (COLMAP qvec order).

    Args:
        quat_wxyz: ``(*B, 4)``, any non-zero norm.

    Returns:
        ``(*B, 3, 3)``.
    """
    check_tensor("quat_wxyz", quat_wxyz, (4,))
    return quat_xyzw_to_rotmat(quat_wxyz.roll(-1, dims=-1))


def rotmat_to_quat_wxyz(R: torch.Tensor) -> torch.Tensor:
    """Unit scalar-first quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Args:
        R: ``(*B, 3, 3)``.

    Returns:
        ``(*B, 4)``.
    """
    return rotmat_to_quat_xyzw(R).roll(1, dims=-1)


def axis_angle_to_rotmat(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula ``R = I + a [v]x + b [v]x^2`` for a rotation vector ``v = theta * n``.

    ``a = sin(theta)/theta`` and ``b = (1 - cos(theta))/theta^2`` switch to their Taylor series
    below 1e-3 rad, so the map and its gradient are smooth through ``v = 0``.

    Args:
        axis_angle: ``(*B, 3)`` rotation vector in radians.

    Returns:
        ``(*B, 3, 3)``.
    """
    check_tensor("axis_angle", axis_angle, (3,))
    theta2 = (axis_angle * axis_angle).sum(-1)
    small = theta2 < _SMALL_ANGLE_RAD**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(
        small, 1 - theta2 / 6 + theta2 * theta2 / 120, torch.sin(theta) / theta
    )
    b = torch.where(
        small,
        0.5 - theta2 / 24 + theta2 * theta2 / 720,
        (1 - torch.cos(theta)) / (theta * theta),
    )
    K = skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def rotmat_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``theta * n`` (``theta`` in ``[0, pi]``) of a rotation matrix (log map).

    Below 90 degrees the axis comes from the antisymmetric part, ``vee(R - R^T) = 2 sin(theta) n``
    (with the series ``theta / (2 sin theta) ~ 1/2 + theta^2/12`` near 0). From 90 degrees on
    it comes from the symmetric part, ``(R + R^T)/2 - cos(theta) I = (1 - cos theta) n n^T``,
    whose largest-diagonal column is well conditioned up to and including 180 degrees; its sign
    is taken from the antisymmetric part. At exactly 180 degrees ``n`` and ``-n`` are the same
    rotation and either may be returned.

    Args:
        R: ``(*B, 3, 3)``.

    Returns:
        ``(*B, 3)`` in radians.
    """
    check_tensor("R", R, (3, 3))
    theta = _angle_of(R)
    w = _vee(R)  # 2 sin(theta) n
    # Small/medium angles.
    sin_theta = torch.sin(theta)
    small = theta < _SMALL_ANGLE_RAD
    safe_sin = torch.where(small, torch.ones_like(sin_theta), sin_theta)
    factor = torch.where(small, 0.5 + theta * theta / 12, theta / (2 * safe_sin))
    v_antisym = factor[..., None] * w
    # Large angles.
    cos_theta = torch.cos(theta)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    S = 0.5 * (R + R.transpose(-1, -2)) - cos_theta[..., None, None] * eye
    k = S.diagonal(dim1=-2, dim2=-1).argmax(-1)
    col = S.gather(-1, k[..., None, None].expand(*k.shape, 3, 1)).squeeze(-1)
    n = col / torch.linalg.vector_norm(col, dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where((n * w).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    v_sym = theta[..., None] * sign * n
    return torch.where((theta < torch.pi / 2)[..., None], v_antisym, v_sym)


def rotation_6d_to_rotmat(rot_6d: torch.Tensor) -> torch.Tensor:
    """6D representation (Zhou et al., CVPR 2019) to a rotation matrix.

    ``rot_6d = (a1, a2)`` holds the first two **columns** of the matrix (before
    orthonormalisation). Gram-Schmidt: ``b1 = a1/|a1|``, ``b2`` = normalised ``a2 - (b1.a2) b1``,
    ``b3 = b1 x b2``; the result has columns ``(b1, b2, b3)`` and determinant +1.

    Args:
        rot_6d: ``(*B, 6)``; ``a1`` and ``a2`` must not be parallel.

    Returns:
        ``(*B, 3, 3)``.
    """
    check_tensor("rot_6d", rot_6d, (6,))
    a1, a2 = rot_6d[..., :3], rot_6d[..., 3:]
    b1 = a1 / torch.linalg.vector_norm(a1, dim=-1, keepdim=True)
    u2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = u2 / torch.linalg.vector_norm(u2, dim=-1, keepdim=True)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def rotmat_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rotation_6d_to_rotmat`: the first two columns, concatenated.

    Args:
        R: ``(*B, 3, 3)``.

    Returns:
        ``(*B, 6)`` = ``(R[:, 0], R[:, 1])``.
    """
    check_tensor("R", R, (3, 3))
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def project_to_so3(M: torch.Tensor) -> torch.Tensor:
    """Closest rotation (Frobenius norm) to a 3x3 matrix: the 9D -> SO(3) map by SVD.

    ``M = U S V^T`` gives ``R = U diag(1, 1, det(U V^T)) V^T``; the determinant correction
    flips the axis of the smallest singular value so that ``det(R) = +1``. The SVD gradient
    is ill-conditioned when two singular values of ``M`` are (nearly) equal.

    Args:
        M: ``(*B, 3, 3)``, or ``(*B, 9)`` read row-major.

    Returns:
        ``(*B, 3, 3)``.
    """
    if isinstance(M, torch.Tensor) and M.ndim >= 1 and M.shape[-1] == 9:
        M = check_tensor("M", M, (9,)).reshape(*M.shape[:-1], 3, 3)
    check_tensor("M", M, (3, 3))
    U, _, Vh = torch.linalg.svd(M)
    d = torch.linalg.det(U @ Vh)
    ones = torch.ones_like(d)
    D = torch.diag_embed(torch.stack([ones, ones, d], dim=-1))
    return U @ D @ Vh
