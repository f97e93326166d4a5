"""Every camera convention selfgeom meets, converted to and from its own.

selfgeom's convention (see :mod:`selfgeom.geometry.camera`): ``cam_from_world`` (4x4, OpenCV
axes x right, y down, z forward, ``x_cam = R x_world + t``), ``K`` in pixels, centre-origin
pixels (the centre of the top-left pixel is ``(0, 0)``). Conversions happen once, at the
boundary where foreign data enters or leaves; nothing else in the package flips axes or adds
half pixels.

Foreign conventions handled here (facts from ``docs/vfm-adapters.md`` and the dataset READMEs):

- VGGT ``pose_enc [..., 9]`` = ``(t (3), quat xyzw (4), fov_h, fov_w)``; decoded extrinsics are
  ``cam_from_world`` (OpenCV); ``fx = (W/2)/tan(fov_w/2)``, ``fy = (H/2)/tan(fov_h/2)``,
  principal point always ``(W/2, H/2)``.
- DA3 ``extrinsics [..., 3, 4]`` are world-to-camera (OpenCV); its ``intrinsics`` follow the same
  FoV rule as VGGT with principal point ``(W/2, H/2)``.
- pi3 ``camera_poses [..., 4, 4]`` are camera-to-world (OpenCV); pi3 has no intrinsics output,
  so ``K`` is fit to its camera-frame ``local_points`` by least squares
  (:func:`intrinsics_from_local_points`).
- COLMAP: ``images.txt`` ``qvec`` is scalar-first ``(qw, qx, qy, qz)`` and ``(qvec, tvec)`` is
  ``cam_from_world``; pixel coordinates are corner-origin (the centre of the top-left pixel is
  ``(0.5, 0.5)``), so ``cx_colmap = cx + 0.5``.
- OpenGL / NeRF (Blender, nerfstudio ``transform_matrix``): camera-to-world with camera axes
  x right, y up, z backward (the camera looks down -z).
- Strecha (fountain-P11 ``.camera``): ``R`` is camera-to-world (columns = camera axes in world),
  ``t`` is the camera centre in world coordinates.
- Middlebury multi-view (``*_par.txt``): ``P = K [R | t]``, i.e. ``(R, t)`` is cam_from_world.

Principal-point convention of the model intrinsics: VGGT and DA3 put the principal point at
``(W/2, H/2)`` and both use that ``K`` with an integer pixel-index grid
(``arange(W)``, ``arange(H)``) when they unproject depth (VGGT ``depth_to_cam_coords_points``
at the pinned revision, cf. vggt#354: "the model was trained with the same function"; DA3
``unproject_depth``). That is selfgeom's centre-origin convention, so their ``K`` is used
verbatim: the principal point lies half a pixel right of and below the geometric image centre
``((W-1)/2, (H-1)/2)``, as in the models themselves. No half-pixel correction is applied.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from selfgeom.errors import GeometryError, ShapeError
from selfgeom.geometry.camera import (
    intrinsics_from_params,
    invert_pose,
    pixel_grid,
    relative_pose,
    to_homogeneous_pose,
)
from selfgeom.geometry.checks import (
    broadcast_batch,
    check_pose,
    check_same_dtype,
    check_tensor,
)
from selfgeom.geometry.so3 import (
    quat_wxyz_to_rotmat,
    quat_xyzw_to_rotmat,
    rotmat_to_quat_xyzw,
)

logger = logging.getLogger(__name__)

__all__ = [
    "K_from_colmap_K",
    "cam_from_world_to_colmap",
    "cam_from_world_to_opengl_world_from_cam",
    "cam_from_world_to_pi3_camera_poses",
    "cam_from_world_to_vggt_pose_encoding",
    "colmap_K_from_K",
    "colmap_px_from_px",
    "colmap_to_cam_from_world",
    "da3_extrinsics_to_cam_from_world",
    "fov_from_intrinsics",
    "in_first_camera_frame",
    "intrinsics_from_fov",
    "intrinsics_from_local_points",
    "middlebury_to_cam_from_world",
    "opengl_world_from_cam_to_cam_from_world",
    "original_to_model_px",
    "pi3_camera_poses_to_cam_from_world",
    "px_from_colmap_px",
    "strecha_to_cam_from_world",
    "vggt_pose_encoding_to_cam_from_world",
]


def _check_hw(image_hw: tuple[int, int]) -> tuple[int, int]:
    if len(image_hw) != 2 or min(image_hw) <= 0:
        raise ShapeError(f"image_hw must be (height, width) > 0, got {image_hw}")
    return int(image_hw[0]), int(image_hw[1])


def intrinsics_from_fov(
    fov_h_rad: torch.Tensor, fov_w_rad: torch.Tensor, image_hw: tuple[int, int]
) -> torch.Tensor:
    """VGGT/DA3 intrinsics from fields of view: ``fx = (W/2)/tan(fov_w/2)``,
    ``fy = (H/2)/tan(fov_h/2)``, ``(cx, cy) = (W/2, H/2)`` (see the module docstring for the
    pixel convention of this principal point).

    Args:
        fov_h_rad, fov_w_rad: ``(*B,)`` vertical and horizontal field of view.
        image_hw: ``(H, W)`` of the image the model saw.

    Returns:
        ``(*B, 3, 3)``.
    """
    H, W = _check_hw(image_hw)
    check_tensor("fov_h_rad", fov_h_rad, ())
    check_tensor("fov_w_rad", fov_w_rad, ())
    check_same_dtype(fov_h_rad=fov_h_rad, fov_w_rad=fov_w_rad)
    broadcast_batch(fov_h_rad=fov_h_rad.shape, fov_w_rad=fov_w_rad.shape)
    fx = (W / 2.0) / torch.tan(fov_w_rad / 2.0)
    fy = (H / 2.0) / torch.tan(fov_h_rad / 2.0)
    fx, fy = torch.broadcast_tensors(fx, fy)
    return intrinsics_from_params(
        fx, fy, torch.full_like(fx, W / 2.0), torch.full_like(fx, H / 2.0)
    )


def fov_from_intrinsics(
    K: torch.Tensor, image_hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`intrinsics_from_fov` for the focal lengths:
    ``fov_h = 2 atan((H/2)/fy)``, ``fov_w = 2 atan((W/2)/fx)``. The principal point is ignored.

    Args:
        K: ``(*B, 3, 3)``.
        image_hw: ``(H, W)``.

    Returns:
        ``fov_h_rad`` and ``fov_w_rad``, each ``(*B,)``.
    """
    H, W = _check_hw(image_hw)
    check_tensor("K", K, (3, 3))
    fov_h = 2.0 * torch.atan((H / 2.0) / K[..., 1, 1])
    fov_w = 2.0 * torch.atan((W / 2.0) / K[..., 0, 0])
    return fov_h, fov_w


def vggt_pose_encoding_to_cam_from_world(
    pose_enc: torch.Tensor, image_hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Decode VGGT's ``absT_quaR_FoV`` pose encoding.

    Args:
        pose_enc: ``(*B, 9)`` = ``(t (3), quat_xyzw (4), fov_h, fov_w)``; the quaternion need
            not be unit (it is normalised, as VGGT's ``quat_to_mat`` does).
        image_hw: ``(H, W)`` of the image fed to VGGT.

    Returns:
        ``cam_from_world`` ``(*B, 4, 4)`` (OpenCV) and ``K`` ``(*B, 3, 3)`` with principal point
        ``(W/2, H/2)``.
    """
    check_tensor("pose_enc", pose_enc, (9,))
    R = quat_xyzw_to_rotmat(pose_enc[..., 3:7])
    T = to_homogeneous_pose(torch.cat([R, pose_enc[..., :3, None]], dim=-1))
    K = intrinsics_from_fov(pose_enc[..., 7], pose_enc[..., 8], image_hw)
    return T, K


def cam_from_world_to_vggt_pose_encoding(
    cam_from_world: torch.Tensor, K: torch.Tensor, image_hw: tuple[int, int]
) -> torch.Tensor:
    """Encode a camera as VGGT's ``absT_quaR_FoV`` vector (e.g. to compare with ``pose_enc``).

    The encoding keeps only the focal lengths of ``K`` (as fields of view); principal point and
    skew are dropped. The quaternion is canonical (``w >= 0``).

    Args:
        cam_from_world: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.
        K: ``(*B, 3, 3)``.
        image_hw: ``(H, W)``.

    Returns:
        ``(*B, 9)``.
    """
    check_pose("cam_from_world", cam_from_world)
    check_same_dtype(cam_from_world=cam_from_world, K=check_tensor("K", K, (3, 3)))
    fov_h, fov_w = fov_from_intrinsics(K, image_hw)
    quat = rotmat_to_quat_xyzw(cam_from_world[..., :3, :3])
    t = cam_from_world[..., :3, 3]
    batch = broadcast_batch(cam_from_world=t.shape[:-1], K=fov_h.shape)
    parts = [
        t.expand(*batch, 3),
        quat.expand(*batch, 4),
        fov_h.expand(batch)[..., None],
        fov_w.expand(batch)[..., None],
    ]
    return torch.cat(parts, dim=-1)


def in_first_camera_frame(cam_from_world: torch.Tensor) -> torch.Tensor:
    """``(N, 4, 4)`` poses re-expressed with camera 0's frame as the world: ``T_i T_0^-1``, and
    ``T_0`` exactly the identity (every adapter's output frame; relative poses are unchanged)."""
    T = check_pose("cam_from_world", cam_from_world)
    if T.ndim != 3:
        raise ShapeError(f"cam_from_world must be (N, 4, 4) or (N, 3, 4), got {tuple(T.shape)}")
    rel = relative_pose(T, T[:1])
    eye = torch.eye(4, dtype=rel.dtype, device=rel.device)[None]
    return torch.cat([eye, rel[1:]], dim=0)


def pi3_camera_poses_to_cam_from_world(camera_poses: torch.Tensor) -> torch.Tensor:
    """pi3 / Pi3X ``camera_poses`` (camera-to-world, OpenCV) to ``cam_from_world``.

    Args:
        camera_poses: ``(*B, 4, 4)`` or ``(*B, 3, 4)`` world_from_cam.

    Returns:
        ``(*B, 4, 4)``.
    """
    return invert_pose(check_pose("camera_poses", camera_poses))


def cam_from_world_to_pi3_camera_poses(cam_from_world: torch.Tensor) -> torch.Tensor:
    """``cam_from_world`` to pi3's camera-to-world (OpenCV), e.g. for Pi3X pose priors.

    Args:
        cam_from_world: ``(*B, 4, 4)`` or ``(*B, 3, 4)``.

    Returns:
        ``(*B, 4, 4)`` world_from_cam.
    """
    return invert_pose(check_pose("cam_from_world", cam_from_world))


def intrinsics_from_local_points(
    local_points: torch.Tensor,
    weights: torch.Tensor | None = None,
    *,
    center_principal_point: bool = False,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Zero-skew ``K`` fit by weighted least squares to a camera-frame point map (pi3
    ``local_points``): ``u = fx x/z + cx``, ``v = fy y/z + cy`` over the centre-origin pixel grid
    (pixel ``(r, c)`` at ``(u, v) = (c, r)``), each axis a closed-form line fit, so the result is
    differentiable in the points.

    Args:
        local_points: ``(*B, H, W, 3)`` points in the camera frame (OpenCV axes).
        weights: ``(*B, H, W)`` non-negative weights, or ``None`` for uniform. Pixels with
            ``z <= eps`` always get weight 0.
        center_principal_point: fix ``(cx, cy) = (W/2, H/2)`` (the VGGT/DA3 rule) and fit only
            the focal lengths.

    Returns:
        ``(*B, 3, 3)``.

    Raises:
        GeometryError: no valid pixel, or the normalised coordinates have no spread along an
            axis (the focal length is then undetermined).
    """
    check_tensor("local_points", local_points, (None, None, 3))
    H, W = int(local_points.shape[-3]), int(local_points.shape[-2])
    z = local_points[..., 2]
    valid = z > eps
    w = valid.to(local_points.dtype)
    if weights is not None:
        check_tensor("weights", weights, (H, W))
        check_same_dtype(local_points=local_points, weights=weights)
        w = w * weights
    z_safe = torch.where(valid, z, torch.ones_like(z))
    grid = pixel_grid(H, W, dtype=local_points.dtype, device=local_points.device)
    total = w.sum(dim=(-2, -1))
    if bool((total <= 0).any()):
        raise GeometryError("intrinsics fit: no pixel with positive depth and weight")

    def fit(coord: torch.Tensor, pix: torch.Tensor, center: float) -> tuple[torch.Tensor, torch.Tensor]:
        if center_principal_point:
            m_coord, m_pix = torch.zeros_like(total), torch.full_like(total, center)
            dc, dp = coord, pix - center
        else:
            m_coord = (w * coord).sum(dim=(-2, -1)) / total
            m_pix = (w * pix).sum(dim=(-2, -1)) / total
            dc, dp = coord - m_coord[..., None, None], pix - m_pix[..., None, None]
        den = (w * dc * dc).sum(dim=(-2, -1))
        if bool((den <= torch.finfo(den.dtype).eps * total).any()):
            raise GeometryError("intrinsics fit: the point map has no spread along an image axis")
        f = (w * dc * dp).sum(dim=(-2, -1)) / den
        return f, m_pix - f * m_coord

    fx, cx = fit(local_points[..., 0] / z_safe, grid[..., 0], W / 2.0)
    fy, cy = fit(local_points[..., 1] / z_safe, grid[..., 1], H / 2.0)
    return intrinsics_from_params(fx, fy, cx, cy)


def da3_extrinsics_to_cam_from_world(extrinsics: torch.Tensor) -> torch.Tensor:
    """DA3 ``extrinsics`` (world-to-camera, OpenCV) to a 4x4 ``cam_from_world``.

    DA3's w2c already is selfgeom's ``cam_from_world``; only the bottom row is added. The
    4x4 result is also what DA3 accepts as input ``extrinsics``.

    Args:
        extrinsics: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 4, 4)``.
    """
    return to_homogeneous_pose(check_pose("extrinsics", extrinsics))


def _rt(R: torch.Tensor, t: torch.Tensor, names: tuple[str, str]) -> torch.Tensor:
    """``[R | t]`` ``(*B, 3, 4)`` of ``R`` ``(*B, 3, 3)`` and ``t`` ``(*B, 3)``, their batch dims
    broadcast (``names``: the caller's argument names, for the error)."""
    batch = broadcast_batch(**{names[0]: R.shape[:-2], names[1]: t.shape[:-1]})
    return torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3)[..., None]], dim=-1)


def colmap_to_cam_from_world(
    qvec_wxyz: torch.Tensor, tvec: torch.Tensor
) -> torch.Tensor:
    """COLMAP ``images.txt`` pose ``(QW, QX, QY, QZ, TX, TY, TZ)`` to ``cam_from_world``.

    Args:
        qvec_wxyz: ``(*B, 4)`` scalar-first quaternion of ``R_cam_from_world``.
        tvec: ``(*B, 3)`` ``t_cam_from_world``.

    Returns:
        ``(*B, 4, 4)``.
    """
    check_tensor("qvec_wxyz", qvec_wxyz, (4,))
    check_tensor("tvec", tvec, (3,))
    check_same_dtype(qvec_wxyz=qvec_wxyz, tvec=tvec)
    return to_homogeneous_pose(_rt(quat_wxyz_to_rotmat(qvec_wxyz), tvec, ("qvec_wxyz", "tvec")))


def cam_from_world_to_colmap(
    cam_from_world: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``cam_from_world`` to COLMAP ``(qvec_wxyz, tvec)``; the quaternion has ``qw >= 0``.

    Args:
        cam_from_world: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``qvec_wxyz`` ``(*B, 4)`` and ``tvec`` ``(*B, 3)``.
    """
    check_pose("cam_from_world", cam_from_world)
    qvec = rotmat_to_quat_xyzw(cam_from_world[..., :3, :3]).roll(1, dims=-1)
    return qvec, cam_from_world[..., :3, 3]


def colmap_px_from_px(uv_px: torch.Tensor) -> torch.Tensor:
    """Centre-origin pixels to COLMAP's corner-origin pixels: ``+ 0.5`` on both axes.

    Args:
        uv_px: ``(*B, N, 2)`` or ``(*B, 2)``.

    Returns:
        Same shape.
    """
    return check_tensor("uv_px", uv_px, (2,)) + 0.5


def px_from_colmap_px(uv_colmap_px: torch.Tensor) -> torch.Tensor:
    """COLMAP corner-origin pixels to centre-origin pixels: ``- 0.5`` on both axes.

    Args:
        uv_colmap_px: ``(*B, N, 2)`` or ``(*B, 2)``.

    Returns:
        Same shape.
    """
    return check_tensor("uv_colmap_px", uv_colmap_px, (2,)) - 0.5


def original_to_model_px(uv_px: np.ndarray, original_hw: tuple[int, int], model_hw: tuple[int, int]) -> np.ndarray:
    """Centre-origin pixels ``(M, 2)`` of an image of size ``original_hw`` in the same image resized
    (no crop) to ``model_hw``: ``u' = (u + 0.5) * s - 0.5`` per axis, ``s = model / original``.

    NumPy float64 in and out: it moves stored match coordinates (original-image px) to the model
    input (:mod:`selfgeom.models.preprocess` resizes without cropping).
    """
    (h0, w0), (h1, w1) = original_hw, model_hw
    s = np.array([w1 / w0, h1 / h0], dtype=np.float64)
    return (np.asarray(uv_px, dtype=np.float64) + 0.5) * s - 0.5


def _shift_principal_point(K: torch.Tensor, shift: float) -> torch.Tensor:
    A = torch.eye(3, dtype=K.dtype, device=K.device)
    A[0, 2] = shift
    A[1, 2] = shift
    return A @ K


def colmap_K_from_K(K: torch.Tensor) -> torch.Tensor:
    """Intrinsics for COLMAP's corner-origin pixels: ``cx + 0.5``, ``cy + 0.5`` (focal and skew
    unchanged).

    Args:
        K: ``(*B, 3, 3)`` centre-origin.

    Returns:
        ``(*B, 3, 3)``.
    """
    return _shift_principal_point(check_tensor("K", K, (3, 3)), 0.5)


def K_from_colmap_K(K_colmap: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`colmap_K_from_K`: ``cx - 0.5``, ``cy - 0.5``.

    Args:
        K_colmap: ``(*B, 3, 3)`` corner-origin (COLMAP ``PINHOLE`` ``fx, fy, cx, cy``).

    Returns:
        ``(*B, 3, 3)``.
    """
    return _shift_principal_point(check_tensor("K_colmap", K_colmap, (3, 3)), -0.5)


def _gl_flip(like: torch.Tensor) -> torch.Tensor:
    return torch.diag(
        torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=like.dtype, device=like.device)
    )


def opengl_world_from_cam_to_cam_from_world(
    world_from_cam_gl: torch.Tensor,
) -> torch.Tensor:
    """OpenGL/NeRF camera-to-world (camera x right, y up, z back) to OpenCV ``cam_from_world``.

    The OpenGL camera frame is the OpenCV one with y and z negated, so
    ``world_from_cam_cv = world_from_cam_gl @ diag(1, -1, -1, 1)``, then invert.

    Args:
        world_from_cam_gl: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 4, 4)``.
    """
    T = to_homogeneous_pose(check_pose("world_from_cam_gl", world_from_cam_gl))
    return invert_pose(T @ _gl_flip(T))


def cam_from_world_to_opengl_world_from_cam(
    cam_from_world: torch.Tensor,
) -> torch.Tensor:
    """Inverse of :func:`opengl_world_from_cam_to_cam_from_world`.

    Args:
        cam_from_world: ``(*B, 3, 4)`` or ``(*B, 4, 4)``.

    Returns:
        ``(*B, 4, 4)`` OpenGL camera-to-world.
    """
    T = invert_pose(check_pose("cam_from_world", cam_from_world))
    return T @ _gl_flip(T)


def strecha_to_cam_from_world(
    R_world_from_cam: torch.Tensor, center_world: torch.Tensor
) -> torch.Tensor:
    """Strecha ``.camera`` pose (``R`` camera-to-world, ``t`` camera centre) to
    ``cam_from_world = [R^T | -R^T C]``.

    Args:
        R_world_from_cam: ``(*B, 3, 3)`` (lines 5-7 of a ``.camera`` file).
        center_world: ``(*B, 3)`` (line 8).

    Returns:
        ``(*B, 4, 4)``.
    """
    check_tensor("R_world_from_cam", R_world_from_cam, (3, 3))
    check_tensor("center_world", center_world, (3,))
    check_same_dtype(R_world_from_cam=R_world_from_cam, center_world=center_world)
    return invert_pose(_rt(R_world_from_cam, center_world, ("R_world_from_cam", "center_world")))


def middlebury_to_cam_from_world(
    R_cam_from_world: torch.Tensor, t_cam_from_world: torch.Tensor
) -> torch.Tensor:
    """Middlebury ``*_par.txt`` pose (``P = K [R | t]``, world-to-camera) to a 4x4 ``cam_from_world``.

    Args:
        R_cam_from_world: ``(*B, 3, 3)``.
        t_cam_from_world: ``(*B, 3)``.

    Returns:
        ``(*B, 4, 4)``.
    """
    check_tensor("R_cam_from_world", R_cam_from_world, (3, 3))
    check_tensor("t_cam_from_world", t_cam_from_world, (3,))
    check_same_dtype(
        R_cam_from_world=R_cam_from_world, t_cam_from_world=t_cam_from_world
    )
    return to_homogeneous_pose(_rt(R_cam_from_world, t_cam_from_world, ("R_cam_from_world", "t_cam_from_world")))
