"""Pinhole cameras: rigid poses, projection, unprojection, pixel grids, intrinsics scaling.

Conventions (the whole package follows them; other conventions are converted in
:mod:`selfgeom.geometry.conventions`):

- Camera axes are OpenCV: x right, y down, z forward. ``cam_from_world`` maps world points to
  camera points, ``x_cam = R x_world + t``; poses are ``(*B, 4, 4)`` or ``(*B, 3, 4)``.
- ``K`` is in pixels, upper triangular with last row ``(0, 0, 1)``.
- Pixel convention: ``*_px`` coordinates are centre-origin: the centre of the top-left pixel
  is ``(0, 0)`` and pixel ``(row r, col c)`` covers ``[c - 0.5, c + 0.5] x [r - 0.5, r + 0.5]``
  (OpenCV). ``u`` is the column (x), ``v`` the row (y). COLMAP's corner origin (first centre at
  ``(0.5, 0.5)``) appears only at COLMAP I/O.
- Depth is z-depth (distance along the optical axis), not ray length.

All functions are pure torch, batched over leading dims ``*B`` that broadcast between
arguments, keep the input dtype (float32 or float64), and raise
:class:`~selfgeom.errors.ShapeError` on bad shapes or mixed dtypes.
"""

from __future__ import annotations

import logging

import torch

from selfgeom.errors import ShapeError
from selfgeom.geometry.checks import (
    broadcast_batch,
    check_pose,
    check_same_dtype,
    check_tensor,
)

logger = logging.getLogger(__name__)

__all__ = [
    "camera_centers",
    "depth_to_world_points",
    "intrinsics_from_params",
    "invert_pose",
    "pixel_grid",
    "project_points",
    "relative_pose",
    "scale_intrinsics",
    "to_homogeneous_pose",
    "transform_points",
    "unproject_depth_map",
    "unproject_pixels",
]


def to_homogeneous_pose(T: torch.Tensor) -> torch.Tensor:
    """Append the row ``(0, 0, 0, 1)`` to a ``(*B, 3, 4)`` pose; a ``(*B, 4, 4)`` is returned as is.

    Args:
        T: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 4, 4)``.
    """
    check_pose("T", T)
    if T.shape[-2] == 4:
        return T
    bottom = torch.zeros(*T.shape[:-2], 1, 4, dtype=T.dtype, device=T.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([T, bottom], dim=-2)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Rigid inverse ``[R^T | -R^T t]`` (assumes ``R`` orthonormal; no general matrix inverse).

    Args:
        T: ``(*B, 3, 4)`` or ``(*B, 4, 4)``, e.g. ``cam_from_world``.

    Returns:
        ``(*B, 4, 4)``, e.g. ``world_from_cam``.
    """
    check_pose("T", T)
    R_inv = T[..., :3, :3].transpose(-1, -2)
    t_inv = -(R_inv @ T[..., :3, 3:4])
    return to_homogeneous_pose(torch.cat([R_inv, t_inv], dim=-1))


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a rigid transform to points: ``R p + t``.

    Args:
        T: ``(*B, 3, 4)`` or ``(*B, 4, 4)``, maps frame ``a`` to frame ``b`` (``b_from_a``).
        points: ``(*B, N, 3)`` in frame ``a``.

    Returns:
        ``(*B, N, 3)`` in frame ``b``.
    """
    check_pose("T", T)
    check_tensor("points", points, (None, 3))
    check_same_dtype(T=T, points=points)
    broadcast_batch(T=T.shape[:-2], points=points.shape[:-2])
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return points @ R.transpose(-1, -2) + t[..., None, :]


def relative_pose(
    cam_from_world_i: torch.Tensor, cam_from_world_j: torch.Tensor
) -> torch.Tensor:
    """Pose of camera ``j`` expressed in camera ``i``: ``cami_from_camj = T_i @ T_j^-1``.

    Args:
        cam_from_world_i, cam_from_world_j: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 4, 4)`` mapping camera-``j`` points to camera-``i`` points.
    """
    Ti = to_homogeneous_pose(check_pose("cam_from_world_i", cam_from_world_i))
    Tj_inv = invert_pose(check_pose("cam_from_world_j", cam_from_world_j))
    check_same_dtype(cam_from_world_i=Ti, cam_from_world_j=Tj_inv)
    broadcast_batch(cam_from_world_i=Ti.shape[:-2], cam_from_world_j=Tj_inv.shape[:-2])
    return Ti @ Tj_inv


def camera_centers(cam_from_world: torch.Tensor) -> torch.Tensor:
    """Camera centres in world coordinates, ``C = -R^T t``.

    Args:
        cam_from_world: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 3)``.
    """
    check_pose("cam_from_world", cam_from_world)
    R = cam_from_world[..., :3, :3]
    t = cam_from_world[..., :3, 3:4]
    return -(R.transpose(-1, -2) @ t)[..., 0]


def intrinsics_from_params(
    fx: torch.Tensor, fy: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor
) -> torch.Tensor:
    """Zero-skew ``K`` from focal lengths and principal point, all in pixels.

    Args:
        fx, fy, cx, cy: ``(*B,)`` tensors of one dtype (batch dims broadcast).

    Returns:
        ``(*B, 3, 3)``.
    """
    for name, value in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
        check_tensor(name, value, ())
    check_same_dtype(fx=fx, fy=fy, cx=cx, cy=cy)
    broadcast_batch(fx=fx.shape, fy=fy.shape, cx=cx.shape, cy=cy.shape)
    fx, fy, cx, cy = torch.broadcast_tensors(fx, fy, cx, cy)
    o = torch.zeros_like(fx)
    i = torch.ones_like(fx)
    return torch.stack([fx, o, cx, o, fy, cy, o, o, i], dim=-1).reshape(*fx.shape, 3, 3)


def project_points(
    points_cam: torch.Tensor, K: torch.Tensor, eps: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective projection of camera-frame points to pixels.

    ``uv = (K[:2] @ p) / max(z, eps)``. The clamp keeps the division finite for points on or
    behind the image plane; their ``uv`` is meaningless, so callers mask them with the returned
    (unclamped) ``z``, e.g. ``z > eps``.

    Args:
        points_cam: ``(*B, N, 3)`` in the camera frame.
        K: ``(*B, 3, 3)`` in pixels.
        eps: smallest depth used in the division (same length unit as ``points_cam``).

    Returns:
        ``uv_px`` ``(*B, N, 2)`` (centre-origin) and ``z`` ``(*B, N)``.
    """
    check_tensor("points_cam", points_cam, (None, 3))
    check_tensor("K", K, (3, 3))
    check_same_dtype(points_cam=points_cam, K=K)
    broadcast_batch(points_cam=points_cam.shape[:-2], K=K.shape[:-2])
    z = points_cam[..., 2]
    image = points_cam @ K[..., :2, :].transpose(
        -1, -2
    )  # (*B, N, 2) = (fx x + s y + cx z, ...)
    uv = image / z.clamp_min(eps)[..., None]
    return uv, z


def unproject_pixels(
    uv_px: torch.Tensor, depth: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """Lift pixels with z-depth to camera-frame points, ``p = depth * K^-1 (u, v, 1)``.

    Uses the closed-form inverse of the upper-triangular ``K`` (skew allowed).

    Args:
        uv_px: ``(*B, N, 2)`` centre-origin pixels.
        depth: ``(*B, N)`` z-depth.
        K: ``(*B, 3, 3)``.

    Returns:
        ``points_cam`` ``(*B, N, 3)``.
    """
    check_tensor("uv_px", uv_px, (None, 2))
    check_tensor("depth", depth, (None,))
    check_tensor("K", K, (3, 3))
    check_same_dtype(uv_px=uv_px, depth=depth, K=K)
    if uv_px.shape[-2] != depth.shape[-1]:
        raise ShapeError(
            f"uv_px (*B, N, 2) and depth (*B, N) disagree: {tuple(uv_px.shape)} vs "
            f"{tuple(depth.shape)}"
        )
    broadcast_batch(uv_px=uv_px.shape[:-2], depth=depth.shape[:-1], K=K.shape[:-2])
    fx, s, cx = K[..., 0, 0, None], K[..., 0, 1, None], K[..., 0, 2, None]
    fy, cy = K[..., 1, 1, None], K[..., 1, 2, None]
    y = (uv_px[..., 1] - cy) / fy
    x = (uv_px[..., 0] - cx - s * y) / fx
    x, y = x * depth, y * depth
    return torch.stack([x, y, depth.expand_as(x)], dim=-1)


def pixel_grid(
    height: int,
    width: int,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Centre-origin pixel coordinates of every pixel: ``grid[r, c] = (u=c, v=r)``.

    Returns:
        ``(H, W, 2)``.
    """
    if height <= 0 or width <= 0:
        raise ShapeError(
            f"pixel_grid needs positive height and width, got {height}x{width}"
        )
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def unproject_depth_map(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame point map of a z-depth map (pixel ``(r, c)`` sits at ``(u, v) = (c, r)``).

    Args:
        depth: ``(*B, H, W)``.
        K: ``(*B, 3, 3)``.

    Returns:
        ``points_cam`` ``(*B, H, W, 3)``.
    """
    check_tensor("depth", depth, (None, None))
    check_tensor("K", K, (3, 3))
    H, W = depth.shape[-2:]
    batch = broadcast_batch(depth=depth.shape[:-2], K=K.shape[:-2])
    uv = pixel_grid(H, W, dtype=depth.dtype, device=depth.device).reshape(H * W, 2)
    depth = depth.expand(*batch, H, W)
    points = unproject_pixels(
        uv.expand(*batch, H * W, 2), depth.reshape(*batch, H * W), K
    )
    return points.reshape(*batch, H, W, 3)


def depth_to_world_points(
    depth: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor
) -> torch.Tensor:
    """World-frame point map of a z-depth map.

    Args:
        depth: ``(*B, H, W)``.
        K: ``(*B, 3, 3)``.
        cam_from_world: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, H, W, 3)``.
    """
    check_pose("cam_from_world", cam_from_world)
    points_cam = unproject_depth_map(depth, K)
    batch, (H, W) = points_cam.shape[:-3], points_cam.shape[-3:-1]
    world_from_cam = invert_pose(cam_from_world)
    flat = transform_points(world_from_cam, points_cam.reshape(*batch, H * W, 3))
    return flat.reshape(*flat.shape[:-2], H, W, 3)


def scale_intrinsics(
    K: torch.Tensor, src_hw: tuple[int, int], dst_hw: tuple[int, int]
) -> torch.Tensor:
    """Intrinsics of an image resized from ``src_hw`` to ``dst_hw`` (``(height, width)``).

    With scale ``s = dst / src`` per axis, the pixel edges map to pixel edges, so a centre-origin
    coordinate maps as ``c' = (c + 0.5) s - 0.5``: ``f' = f s``, skew ``s_x``-scaled,
    ``c'_x = (c_x + 0.5) s_x - 0.5``, ``c'_y = (c_y + 0.5) s_y - 0.5``.

    Args:
        K: ``(*B, 3, 3)``.
        src_hw, dst_hw: image sizes in pixels.

    Returns:
        ``(*B, 3, 3)``.
    """
    check_tensor("K", K, (3, 3))
    (h0, w0), (h1, w1) = src_hw, dst_hw
    if min(h0, w0, h1, w1) <= 0:
        raise ShapeError(
            f"image sizes must be positive, got src_hw={src_hw}, dst_hw={dst_hw}"
        )
    sx, sy = w1 / w0, h1 / h0
    A = torch.tensor(
        [[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]],
        dtype=K.dtype,
        device=K.device,
    )
    return A @ K
