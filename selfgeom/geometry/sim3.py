"""Sim(3) alignment: Umeyama's closed form and the DA3 benchmark's RANSAC variant.

A similarity ``(s, R, t)`` maps a point ``x`` to ``s R x + t``. :func:`umeyama_sim3` minimises
``sum_n ||dst_n - (s R src_n + t)||^2`` exactly as evo's ``geometry.umeyama_alignment`` (the
solver behind DA3's ``align_poses_umeyama``), including evo's reflection fix and its
degeneracy test (fewer than two singular values of the covariance above the dtype's machine
epsilon). :func:`ransac_umeyama_da3` and :func:`align_poses_umeyama` reproduce
``depth_anything_3/utils/pose_align.py`` (DA3 0.1.1) step by step: same pre-fit, threshold, seeded
numpy sampling, inlier test, tie-break and refit (protocol §3.1). Fits on camera centres run in
float64 (evo's covariance is float64 whatever the input dtype); results come back in the input
dtype.

Poses are ``cam_from_world`` (OpenCV axes); the camera centre is ``-R^T t``.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from selfgeom.errors import GeometryError, ShapeError
from selfgeom.geometry.camera import camera_centers
from selfgeom.geometry.checks import check_pose, check_tensor

logger = logging.getLogger(__name__)

__all__ = [
    "align_poses_umeyama",
    "apply_sim3_to_cam_from_world",
    "apply_sim3_to_points",
    "ransac_umeyama_da3",
    "umeyama_sim3",
]


def umeyama_sim3(
    src: torch.Tensor, dst: torch.Tensor, with_scale: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares similarity with ``dst ≈ s R src + t`` (Umeyama 1991, evo semantics).

    Args:
        src: ``(*B, N, 3)`` points to be mapped.
        dst: ``(*B, N, 3)`` target points, same shape and dtype.
        with_scale: if False, ``s`` is fixed to 1 (rigid fit).

    Returns:
        ``s (*B,)``, ``R (*B, 3, 3)`` (det +1), ``t (*B, 3)``, in the input dtype.

    Raises:
        ShapeError: shapes or dtypes differ.
        GeometryError: non-finite input, or a degenerate configuration (coincident or collinear
            points) where fewer than two singular values of the cross-covariance exceed
            ``torch.finfo(dtype).eps``, evo's test.
    """
    check_tensor("src", src, (None, 3))
    check_tensor("dst", dst, (None, 3))
    if src.shape != dst.shape:
        raise ShapeError(f"src and dst must have the same shape, got {tuple(src.shape)} and {tuple(dst.shape)}")
    if src.dtype != dst.dtype:
        raise ShapeError(f"src and dst must share one dtype, got {src.dtype} and {dst.dtype}")
    n = src.shape[-2]
    if n == 0:
        raise GeometryError("Umeyama alignment needs at least one point pair, got none")
    if not (torch.isfinite(src).all() and torch.isfinite(dst).all()):
        raise GeometryError("Umeyama alignment got non-finite points")

    mean_x = src.mean(dim=-2)
    mean_y = dst.mean(dim=-2)
    xc = src - mean_x.unsqueeze(-2)
    yc = dst - mean_y.unsqueeze(-2)
    sigma_x = (xc * xc).sum(dim=(-2, -1)) / n
    cov = torch.einsum("...ni,...nj->...ij", yc, xc) / n
    u, d, vh = torch.linalg.svd(cov)

    rank = (d > torch.finfo(d.dtype).eps).sum(dim=-1)
    if bool((rank < 2).any()):
        where = "" if rank.ndim == 0 else f" at batch index {torch.nonzero(rank < 2)[0].tolist()}"
        raise GeometryError(
            f"Degenerate covariance rank{where}: Umeyama alignment is not possible (points coincident or collinear)"
        )

    sign = torch.ones_like(d)
    flip = torch.linalg.det(u) * torch.linalg.det(vh) < 0
    sign[..., 2] = torch.where(flip, -1.0, 1.0).to(d.dtype)
    R = u @ torch.diag_embed(sign) @ vh
    if with_scale:
        s = (d * sign).sum(dim=-1) / sigma_x
    else:
        s = torch.ones_like(sigma_x)
    t = mean_y - s.unsqueeze(-1) * (R @ mean_x.unsqueeze(-1)).squeeze(-1)
    return s, R, t


def apply_sim3_to_points(points: torch.Tensor, s: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``s R x + t`` for ``points (*B, N, 3)``, ``s (*B,)``, ``R (*B, 3, 3)``, ``t (*B, 3)``."""
    check_tensor("points", points, (None, 3))
    check_tensor("R", R, (3, 3))
    check_tensor("t", t, (3,))
    rotated = (R.unsqueeze(-3) @ points.unsqueeze(-1)).squeeze(-1)
    return s[..., None, None] * rotated + t.unsqueeze(-2)


def _median_nearest_distance(aligned_src: torch.Tensor, dst: torch.Tensor) -> float:
    """Median over ``aligned_src`` of the distance to the *nearest* ``dst`` point (any index).

    numpy on purpose: ``np.median`` averages the two middle values for even N, as DA3 does.
    """
    a = aligned_src.detach().cpu().numpy()
    b = dst.detach().cpu().numpy()
    nearest = np.linalg.norm(b[None, :, :] - a[:, None, :], axis=-1).min(axis=1)
    return float(np.median(nearest))


def ransac_umeyama_da3(
    src: torch.Tensor,
    dst: torch.Tensor,
    *,
    random_state: int | None = 42,
    max_iters: int = 10,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """DA3's RANSAC around :func:`umeyama_sim3` (``pose_align._ransac_align_sim3``), with scale.

    1. Pre-fit on all points; ``tau`` = median over the pre-aligned ``src`` points of the
       distance to the nearest ``dst`` point (any index).
    2. ``rng = np.random.default_rng(random_state)``; ``max_iters`` times: fit on
       ``rng.choice(N, max(3, (N + 1) // 2), replace=False)`` (a degenerate subset skips the
       iteration), inliers are ``||s R src_i + t - dst_i|| <= tau`` (same index).
    3. Keep the most inliers, ties to the lower mean inlier error; refit on the best inliers if
       there are at least 3, otherwise keep the best model (the pre-fit if every subset failed).

    Args:
        src: ``(N, 3)`` points to align (predicted camera centres).
        dst: ``(N, 3)`` reference points (GT camera centres).

    Returns:
        ``s ()``, ``R (3, 3)``, ``t (3,)`` in float64, and ``inliers (N,)`` bool of the best
        hypothesis (all False when no subset could be fitted).

    Raises:
        ShapeError: not ``(N, 3)`` pairs of equal shape.
        GeometryError: fewer than 3 points, or the pre-fit or the final refit is degenerate
            (DA3 raises in these cases too).
    """
    check_tensor("src", src, (None, 3))
    check_tensor("dst", dst, (None, 3))
    if src.ndim != 2 or src.shape != dst.shape:
        raise ShapeError(f"src and dst must both be (N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    x = src.to(torch.float64)
    y = dst.to(torch.float64)
    n = x.shape[0]
    if n < 3:
        raise GeometryError(f"RANSAC-Umeyama needs at least 3 point pairs, got {n} (DA3 fails here too)")

    s0, R0, t0 = umeyama_sim3(x, y)
    tau = _median_nearest_distance(apply_sim3_to_points(x, s0, R0, t0), y)

    rng = np.random.default_rng(random_state)
    subset_size = max(3, (n + 1) // 2)
    best_model = (s0, R0, t0)
    best_count, best_err = -1, float("inf")
    best_inliers: torch.Tensor | None = None
    for _ in range(max_iters):
        sample = torch.from_numpy(rng.choice(n, size=subset_size, replace=False)).to(x.device)
        try:
            s, R, t = umeyama_sim3(x[sample], y[sample])
        except GeometryError:
            continue
        errs = torch.linalg.vector_norm(apply_sim3_to_points(x, s, R, t) - y, dim=-1)
        inliers = errs <= tau
        count = int(inliers.sum())
        mean_err = float(errs[inliers].mean()) if count > 0 else float("inf")
        if count > best_count or (count == best_count and mean_err < best_err):
            best_count, best_err = count, mean_err
            best_model = (s, R, t)
            best_inliers = inliers

    if best_inliers is not None and int(best_inliers.sum()) >= 3:
        s, R, t = umeyama_sim3(x[best_inliers], y[best_inliers])
    else:
        s, R, t = best_model
    if best_inliers is None:
        logger.warning("RANSAC-Umeyama: every subset was degenerate; keeping the pre-fit on all %d points", n)
        best_inliers = torch.zeros(n, dtype=torch.bool, device=x.device)
    return s, R, t, best_inliers


def apply_sim3_to_cam_from_world(
    cam_from_world: torch.Tensor, s: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> torch.Tensor:
    """Move cameras by the similarity: ``world_from_cam' = [R R_wc | s R C + t]``.

    Args:
        cam_from_world: ``(*B, N, 4, 4)`` or ``(*B, N, 3, 4)``.
        s: ``(*B,)``; R: ``(*B, 3, 3)``; t: ``(*B, 3)``.

    Returns:
        ``cam_from_world'`` ``(*B, N, 4, 4)``; rotation ``R_cw R^T`` and camera centre ``s R C + t``.
    """
    check_pose("cam_from_world", cam_from_world)
    R_wc = cam_from_world[..., :3, :3].transpose(-1, -2)
    centres = camera_centers(cam_from_world)  # (*B, N, 3)
    R_wc_new = R.unsqueeze(-3) @ R_wc
    centres_new = apply_sim3_to_points(centres, s, R, t)
    R_cw_new = R_wc_new.transpose(-1, -2)
    t_cw_new = -(R_cw_new @ centres_new.unsqueeze(-1)).squeeze(-1)
    out = torch.zeros((*cam_from_world.shape[:-2], 4, 4), dtype=cam_from_world.dtype, device=cam_from_world.device)
    out[..., :3, :3] = R_cw_new
    out[..., :3, 3] = t_cw_new
    out[..., 3, 3] = 1.0
    return out


def align_poses_umeyama(
    gt_cam_from_world: torch.Tensor,
    pred_cam_from_world: torch.Tensor,
    ransac: bool = True,
    random_state: int | None = 42,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sim(3) that maps predicted camera centres onto GT centres; the DA3 benchmark's alignment.

    Equivalent to DA3's ``align_poses_umeyama(gt_ext, pred_ext, ransac=..., random_state=...,
    return_aligned=True)``, with its ``(r, t, s, ext)`` reordered. With ``ransac`` the fit is
    :func:`ransac_umeyama_da3`; each batch element gets a fresh generator seeded with
    ``random_state`` (as one DA3 call per scene).

    Args:
        gt_cam_from_world: ``(*B, N, 4, 4)`` or ``(*B, N, 3, 4)``.
        pred_cam_from_world: same shape.

    Returns:
        ``aligned_pred_cam_from_world (*B, N, 4, 4)``, ``s (*B,)``, ``R (*B, 3, 3)``,
        ``t (*B, 3)``, in ``pred_cam_from_world``'s dtype (computed in float64), such that
        ``C_gt ≈ s R C_pred + t``.

    Raises:
        GeometryError: degenerate centres (e.g. collinear), as evo.
    """
    check_pose("gt_cam_from_world", gt_cam_from_world)
    check_pose("pred_cam_from_world", pred_cam_from_world)
    if gt_cam_from_world.shape[:-2] != pred_cam_from_world.shape[:-2] or gt_cam_from_world.ndim < 3:
        raise ShapeError(
            "gt_cam_from_world and pred_cam_from_world must be (*B, N, 4|3, 4) with equal (*B, N), got "
            f"{tuple(gt_cam_from_world.shape)} and {tuple(pred_cam_from_world.shape)}"
        )
    dtype = pred_cam_from_world.dtype
    c_gt = camera_centers(gt_cam_from_world.to(torch.float64))
    c_pred = camera_centers(pred_cam_from_world.to(torch.float64))
    batch = c_gt.shape[:-2]
    if ransac:
        flat_gt = c_gt.reshape(-1, *c_gt.shape[-2:])
        flat_pred = c_pred.reshape(-1, *c_pred.shape[-2:])
        fits = [ransac_umeyama_da3(p, g, random_state=random_state)[:3] for p, g in zip(flat_pred, flat_gt)]
        s = torch.stack([f[0] for f in fits]).reshape(batch)
        R = torch.stack([f[1] for f in fits]).reshape(*batch, 3, 3)
        t = torch.stack([f[2] for f in fits]).reshape(*batch, 3)
    else:
        s, R, t = umeyama_sim3(c_pred, c_gt)
    aligned = apply_sim3_to_cam_from_world(pred_cam_from_world.to(torch.float64), s, R, t)
    return aligned.to(dtype), s.to(dtype), R.to(dtype), t.to(dtype)
