"""Two-view geometry: essential and fundamental matrices, epipolar residuals, reprojection.

Notation follows the paper's Supplementary (epipolar geometry): view ``i`` is the target and
view ``j`` the source; ``(R, t) = cami_from_camj``; ``E_{i<-j} = [t]x R`` and
``F_{i<-j} = K_i^-T E_{i<-j} K_j^-1``, so that corresponding homogeneous pixels satisfy
``x_i^T F_{i<-j} x_j = 0``. ``F x_j`` is the epipolar line in image ``i``; ``F^T x_i`` the line
in image ``j``. Swapping the views transposes F: ``F_{j<-i} = F_{i<-j}^T``.

Pixels are centre-origin (``(0, 0)`` is the centre of the top-left pixel, OpenCV); poses are
``cam_from_world`` with OpenCV axes. Pure torch, batched over broadcasting leading dims ``*B``,
float32 and float64.
"""

from __future__ import annotations

import logging

import torch

from selfgeom.errors import ShapeError
from selfgeom.geometry.camera import (
    project_points,
    relative_pose,
    transform_points,
    unproject_pixels,
)
from selfgeom.geometry.checks import (
    broadcast_batch,
    check_pose,
    check_same_dtype,
    check_tensor,
)
from selfgeom.geometry.so3 import skew

logger = logging.getLogger(__name__)

__all__ = [
    "epipolar_lines",
    "essential_from_poses",
    "fundamental_from_poses",
    "reproject_pixels",
    "sampson_distance",
    "skew",
    "symmetric_epipolar_distance",
]


def essential_from_poses(
    cam_from_world_i: torch.Tensor, cam_from_world_j: torch.Tensor
) -> torch.Tensor:
    """Essential matrix ``E_{i<-j} = [t]x R`` with ``(R, t) = cami_from_camj``.

    Normalised camera coordinates ``y = (x/z, y/z, 1)`` of one scene point satisfy
    ``y_i^T E y_j = 0``. E is not normalised: its scale is ``|t|``.

    Args:
        cam_from_world_i, cam_from_world_j: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 3, 3)``.
    """
    T = relative_pose(cam_from_world_i, cam_from_world_j)
    return skew(T[..., :3, 3]) @ T[..., :3, :3]


def fundamental_from_poses(
    K_i: torch.Tensor,
    cam_from_world_i: torch.Tensor,
    K_j: torch.Tensor,
    cam_from_world_j: torch.Tensor,
) -> torch.Tensor:
    """Fundamental matrix ``F_{i<-j} = K_i^-T [t]x R K_j^-1`` (paper Eq. fundamental).

    Pixels ``x_i``, ``x_j`` (homogeneous, centre-origin) of one scene point satisfy
    ``x_i^T F x_j = 0``. The inverses are applied with ``torch.linalg.solve``; F is not
    normalised (its scale follows ``|t|`` and the focal lengths).

    Args:
        K_i, K_j: ``(*B, 3, 3)``.
        cam_from_world_i, cam_from_world_j: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 3, 3)``.
    """
    check_tensor("K_i", K_i, (3, 3))
    check_tensor("K_j", K_j, (3, 3))
    E = essential_from_poses(cam_from_world_i, cam_from_world_j)
    check_same_dtype(K_i=K_i, K_j=K_j, E=E)
    broadcast_batch(K_i=K_i.shape[:-2], K_j=K_j.shape[:-2], poses=E.shape[:-2])
    # K_i^-T E = solve(K_i^T, E);  (K_i^-T E) K_j^-1 = solve(K_j^T, (K_i^-T E)^T)^T.
    A = torch.linalg.solve(K_i.transpose(-1, -2), E)
    return torch.linalg.solve(K_j.transpose(-1, -2), A.transpose(-1, -2)).transpose(
        -1, -2
    )


def _homogeneous(uv: torch.Tensor) -> torch.Tensor:
    return torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)


def _check_pair(F: torch.Tensor, uv_i: torch.Tensor, uv_j: torch.Tensor) -> None:
    check_tensor("F", F, (3, 3))
    check_tensor("uv_i", uv_i, (None, 2))
    check_tensor("uv_j", uv_j, (None, 2))
    check_same_dtype(F=F, uv_i=uv_i, uv_j=uv_j)
    if uv_i.shape[-2] != uv_j.shape[-2]:
        raise ShapeError(
            f"uv_i and uv_j must hold the same number of correspondences N, got "
            f"{tuple(uv_i.shape)} and {tuple(uv_j.shape)}"
        )
    broadcast_batch(F=F.shape[:-2], uv_i=uv_i.shape[:-2], uv_j=uv_j.shape[:-2])


def epipolar_lines(F: torch.Tensor, uv_j: torch.Tensor) -> torch.Tensor:
    """Epipolar lines ``l_i = F x_j`` in image ``i`` of pixels ``uv_j`` of image ``j``
    (paper Eq. epi_line). For lines in image ``j`` of pixels of image ``i``, pass ``F^T``.

    A line ``(a, b, c)`` holds the pixels with ``a u + b v + c = 0``; it is not normalised (the
    point-line distance is ``|a u + b v + c| / sqrt(a^2 + b^2)``).

    Args:
        F: ``(*B, 3, 3)`` = ``F_{i<-j}``.
        uv_j: ``(*B, N, 2)``.

    Returns:
        ``(*B, N, 3)``.
    """
    check_tensor("F", F, (3, 3))
    check_tensor("uv_j", uv_j, (None, 2))
    check_same_dtype(F=F, uv_j=uv_j)
    broadcast_batch(F=F.shape[:-2], uv_j=uv_j.shape[:-2])
    return _homogeneous(uv_j) @ F.transpose(-1, -2)


def _unit_frobenius(F: torch.Tensor) -> torch.Tensor:
    norm = torch.linalg.matrix_norm(F, keepdim=True)
    return F / norm.clamp_min(torch.finfo(F.dtype).tiny)


def sampson_distance(
    F: torch.Tensor, uv_i: torch.Tensor, uv_j: torch.Tensor, eps: float = 1e-12
) -> torch.Tensor:
    """Sampson distance of correspondences, exactly the paper's Supplementary Eq. (sampson)::

        d = (x_i^T F x_j)^2 / (sum_{k=1,2} (F x_j)_k^2 + (F^T x_i)_k^2 + eps)

    It is a squared first-order geometric error, in squared pixels; the EC loss uses its square
    root. The value is invariant to the scale of F, so F is first divided by its Frobenius
    norm: this leaves ``d`` unchanged and makes ``eps`` a relative guard (against a zero
    denominator, i.e. a pixel at both epipoles or ``F = 0``) instead of one that depends on the
    baseline and focal length. Symmetric under swapping the views:
    ``sampson_distance(F, uv_i, uv_j) == sampson_distance(F^T, uv_j, uv_i)``.

    Args:
        F: ``(*B, 3, 3)`` = ``F_{i<-j}``.
        uv_i: ``(*B, N, 2)`` pixels in the target view ``i``.
        uv_j: ``(*B, N, 2)`` pixels in the source view ``j``.
        eps: added to the denominator (after normalising F).

    Returns:
        ``(*B, N)`` in px^2.
    """
    _check_pair(F, uv_i, uv_j)
    F = _unit_frobenius(F)
    x_i, x_j = _homogeneous(uv_i), _homogeneous(uv_j)
    Fx_j = x_j @ F.transpose(-1, -2)  # (*B, N, 3): F x_j
    Ftx_i = x_i @ F  # (*B, N, 3): F^T x_i
    num = (x_i * Fx_j).sum(-1) ** 2
    den = Fx_j[..., :2].pow(2).sum(-1) + Ftx_i[..., :2].pow(2).sum(-1)
    return num / (den + eps)


def symmetric_epipolar_distance(
    F: torch.Tensor, uv_i: torch.Tensor, uv_j: torch.Tensor, eps: float = 1e-12
) -> torch.Tensor:
    """Symmetric epipolar distance, the sum of squared point-to-epipolar-line distances in both
    images (Hartley & Zisserman Eq. 11.10)::

        d = r^2 / ((F x_j)_1^2 + (F x_j)_2^2 + eps) + r^2 / ((F^T x_i)_1^2 + (F^T x_i)_2^2 + eps)

    with ``r = x_i^T F x_j``. In px^2; F is normalised as in :func:`sampson_distance`.
    Invariant to swapping the views (``F -> F^T``, ``uv_i <-> uv_j``).

    Args:
        F: ``(*B, 3, 3)`` = ``F_{i<-j}``.
        uv_i, uv_j: ``(*B, N, 2)``.
        eps: added to each denominator.

    Returns:
        ``(*B, N)`` in px^2.
    """
    _check_pair(F, uv_i, uv_j)
    F = _unit_frobenius(F)
    x_i, x_j = _homogeneous(uv_i), _homogeneous(uv_j)
    Fx_j = x_j @ F.transpose(-1, -2)
    Ftx_i = x_i @ F
    r2 = (x_i * Fx_j).sum(-1) ** 2
    return r2 / (Fx_j[..., :2].pow(2).sum(-1) + eps) + r2 / (
        Ftx_i[..., :2].pow(2).sum(-1) + eps
    )


def reproject_pixels(
    uv_src: torch.Tensor,
    depth_src: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    eps: float = 1e-8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp source pixels into the target view through their source z-depth.

    ``uv_src`` is lifted with ``depth_src`` and ``K_src``, moved by
    ``tgt_from_src = T_tgt T_src^-1`` and projected with ``K_tgt``. Points with
    ``z_tgt <= eps`` are behind the target camera and their ``uv_tgt`` must be masked
    (see :func:`~selfgeom.geometry.camera.project_points`).

    Args:
        uv_src: ``(*B, N, 2)`` centre-origin pixels in the source view.
        depth_src: ``(*B, N)`` source z-depth.
        K_src, K_tgt: ``(*B, 3, 3)``.
        cam_from_world_src, cam_from_world_tgt: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.
        eps: depth clamp of the projection.

    Returns:
        ``uv_tgt`` ``(*B, N, 2)`` and ``z_tgt`` ``(*B, N)``.
    """
    check_pose("cam_from_world_src", cam_from_world_src)
    check_pose("cam_from_world_tgt", cam_from_world_tgt)
    points_src = unproject_pixels(uv_src, depth_src, K_src)
    tgt_from_src = relative_pose(cam_from_world_tgt, cam_from_world_src)
    points_tgt = transform_points(tgt_from_src, points_src)
    return project_points(points_tgt, K_tgt, eps=eps)
