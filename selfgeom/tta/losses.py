"""Self-Geometry's losses as per-element residuals (paper Sec. GDO and Supp. "Total Loss
Formulation"), pure torch and differentiable w.r.t. depth, K and poses.

Each ``*_residuals*`` function returns ``(r, valid)``: the residual of every element and a bool
mask of the elements that are defined. Invalid entries hold ``r = 0`` and are computed from safe
stand-in values, so no ``nan``/``inf`` reaches the backward pass (a ``0 * nan`` gradient would
otherwise poison the parameters). Reduce with :func:`robust_mean` (optionally Huber, see
:mod:`selfgeom.tta.robust`). :func:`edge_aware_smoothness` is a plain scalar (the paper does not
robustify it).

View roles follow the paper: ``tgt`` is the target view ``i``, ``src`` a source view ``j``.
Pixels are centre-origin (:mod:`selfgeom.geometry.camera`); ``K`` is in pixels of the arrays
passed with it (model-input resolution in the TTA loop); poses are ``cam_from_world`` (OpenCV).
All functions are batched over leading dims ``*B`` (one row per view pair in the loop); camera
arguments are ``(*B, 3, 3)`` / ``(*B, 4, 4)`` or ``(*B, 3, 4)``.

- MVC: ``||reproject(x_src, D_src(x_src)) - x_tgt||_2`` in px (Eq. mvc).
- EC: ``sqrt(d_Sampson(x_tgt, x_src; F_{tgt<-src}))`` in px (Eq. ec), smoothed at 0.
- PC: Monodepth2's ``alpha (1 - SSIM) / 2 + (1 - alpha) |I_tgt - I_src->tgt|`` per pixel (Eq. pc).
- EDS: Monodepth2's edge-aware smoothness on mean-normalised depth (Eq. eds).
- BDC: ``|D - D_base|`` on the most confident baseline pixels (Eq. bdc), scale-aligned.
"""

from __future__ import annotations

import logging

import kornia
import torch
import torch.nn.functional as F

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.geometry.camera import project_points, relative_pose, transform_points, unproject_depth_map
from selfgeom.geometry.checks import broadcast_batch, check_pose, check_same_dtype, check_tensor
from selfgeom.geometry.epipolar import fundamental_from_poses, sampson_distance
from selfgeom.matching.filtering import mvc_residuals, sample_depth
from selfgeom.tta.robust import huber

logger = logging.getLogger(__name__)

__all__ = [
    "EC_SQRT_EPS_PX2",
    "baseline_depth_residuals",
    "ec_residuals_px",
    "edge_aware_smoothness",
    "mvc_residuals_px",
    "photometric_residuals",
    "robust_mean",
]

EC_SQRT_EPS_PX2 = 1e-12
"""Smoothing of the EC square root, px^2: ``r = sqrt(d + eps) - sqrt(eps)``."""


def _check_matches(uv_tgt_px: torch.Tensor, uv_src_px: torch.Tensor) -> None:
    check_tensor("uv_tgt_px", uv_tgt_px, (None, 2))
    check_tensor("uv_src_px", uv_src_px, (None, 2))
    check_same_dtype(uv_tgt_px=uv_tgt_px, uv_src_px=uv_src_px)
    if uv_tgt_px.shape[-2] != uv_src_px.shape[-2]:
        raise ShapeError(
            f"uv_tgt_px and uv_src_px must hold the same number of matches M, got "
            f"{tuple(uv_tgt_px.shape)} and {tuple(uv_src_px.shape)}"
        )


def _check_cameras(**cams: torch.Tensor) -> None:
    for name, x in cams.items():
        if name.startswith("K"):
            check_tensor(name, x, (3, 3))
        else:
            check_pose(name, x)
    check_same_dtype(**cams)


def mvc_residuals_px(
    uv_tgt_px: torch.Tensor,
    uv_src_px: torch.Tensor,
    depth_src: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """MVC reprojection error: the source pixel lifted with the source depth map (bilinear read,
    :func:`~selfgeom.matching.filtering.sample_depth`) and projected into the target.

    Invalid: the source pixel is outside the source map, the depth read there is ``<= 0`` or not
    finite, or the point lands behind the target camera. A reprojection outside the target
    image is a valid (large) residual.

    Args:
        uv_tgt_px, uv_src_px: ``(*B, M, 2)`` matched pixels.
        depth_src: ``(*B, H, W)`` source z-depth at the resolution of ``K_src``.
        K_src, cam_from_world_src, K_tgt, cam_from_world_tgt: cameras per row.

    Returns:
        ``r`` ``(*B, M)`` in target px and ``valid`` ``(*B, M)``.
    """
    _check_matches(uv_tgt_px, uv_src_px)
    check_tensor("depth_src", depth_src, (None, None))
    _check_cameras(
        K_src=K_src, cam_from_world_src=cam_from_world_src, K_tgt=K_tgt, cam_from_world_tgt=cam_from_world_tgt
    )
    check_same_dtype(uv_tgt_px=uv_tgt_px, depth_src=depth_src, K_src=K_src)
    batch = broadcast_batch(
        uv_tgt_px=uv_tgt_px.shape[:-2], uv_src_px=uv_src_px.shape[:-2], depth_src=depth_src.shape[:-2],
        K_src=K_src.shape[:-2], cam_from_world_src=cam_from_world_src.shape[:-2],
        K_tgt=K_tgt.shape[:-2], cam_from_world_tgt=cam_from_world_tgt.shape[:-2],
    )  # fmt: skip
    M = uv_tgt_px.shape[-2]
    uv_tgt, uv_src = uv_tgt_px.expand(*batch, M, 2), uv_src_px.expand(*batch, M, 2)
    d = sample_depth(depth_src, uv_src)
    r = mvc_residuals(uv_src, uv_tgt, d, K_src, cam_from_world_src, K_tgt, cam_from_world_tgt)
    valid = torch.isfinite(r)
    return torch.where(valid, r, torch.zeros_like(r)), valid


def ec_residuals_px(
    uv_tgt_px: torch.Tensor,
    uv_src_px: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    *,
    eps_px2: float = EC_SQRT_EPS_PX2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """EC residual ``sqrt(d_Sampson)`` with ``F_{tgt<-src}`` from the cameras (depth-free).

    ``sqrt`` has an infinite slope at 0, so the residual is ``sqrt(d + eps) - sqrt(eps)``
    (Charbonnier smoothing): exactly 0 at ``d = 0``, within ``sqrt(eps)`` (1e-6 px by default) of
    ``sqrt(d)`` everywhere, and its gradient is finite everywhere (0 at exact geometry, since
    ``d`` is quadratic in the epipolar error). Invalid where ``d`` is not finite.

    Args:
        uv_tgt_px, uv_src_px: ``(*B, M, 2)`` matched pixels.
        K_tgt, cam_from_world_tgt, K_src, cam_from_world_src: cameras per row.
        eps_px2: smoothing, px^2.

    Returns:
        ``r`` ``(*B, M)`` in px and ``valid`` ``(*B, M)``.
    """
    if eps_px2 <= 0:
        raise ConfigError(f"ec_residuals_px: eps_px2 must be > 0, got {eps_px2}")
    _check_matches(uv_tgt_px, uv_src_px)
    _check_cameras(
        K_tgt=K_tgt, cam_from_world_tgt=cam_from_world_tgt, K_src=K_src, cam_from_world_src=cam_from_world_src
    )
    F_ts = fundamental_from_poses(K_tgt, cam_from_world_tgt, K_src, cam_from_world_src)
    d = sampson_distance(F_ts, uv_tgt_px, uv_src_px)
    valid = torch.isfinite(d)
    d = torch.where(valid, d, torch.zeros_like(d)).clamp_min(0.0)
    r = (d + eps_px2).sqrt() - eps_px2**0.5
    return r, valid


def _warp_grid(
    depth_tgt: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Source pixel ``(*B, H, W, 2)`` of every target pixel and its source depth ``(*B, H, W)``."""
    H, W = depth_tgt.shape[-2:]
    points_tgt = unproject_depth_map(depth_tgt, K_tgt)
    batch = points_tgt.shape[:-3]
    src_from_tgt = relative_pose(cam_from_world_src, cam_from_world_tgt)
    points_src = transform_points(src_from_tgt, points_tgt.reshape(*batch, H * W, 3))
    uv, z = project_points(points_src, K_src)
    return uv.reshape(*uv.shape[:-2], H, W, 2), z.reshape(*z.shape[:-1], H, W)


def photometric_residuals(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    *,
    alpha: float = 0.85,
    ssim_window: int = 3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2 photometric error of the source image warped into the target view.

    Every target pixel is lifted with the *target* depth, moved into the source camera and
    projected; the source image is read there (bilinear, ``grid_sample`` with
    ``align_corners=True``, the centre-origin convention of
    :func:`~selfgeom.matching.filtering.sample_depth`). Per pixel, averaged over channels::

        r = alpha * clamp((1 - SSIM) / 2, 0, 1) + (1 - alpha) * |I_tgt - I_src->tgt|

    with kornia's SSIM (Gaussian window of ``ssim_window`` taps, sigma 1.5, reflect padding,
    data range 1). Valid: target depth positive and finite, the point in front of the source
    camera, and the source pixel between the outer pixel centres, ``[0, Ws-1] x [0, Hs-1]``
    (where bilinear reads real data; stricter than ``sample_depth``'s half-pixel border).
    Occlusions are not masked. SSIM mixes a window of pixels, so values next to invalid pixels
    see their (meaningless) warped colours.

    Args:
        image_tgt: ``(*B, 3, H, W)`` in ``[0, 1]``.
        image_src: ``(*B, 3, Hs, Ws)`` in ``[0, 1]`` (``K_src`` in its pixels).
        depth_tgt: ``(*B, H, W)`` target z-depth.
        K_tgt, cam_from_world_tgt, K_src, cam_from_world_src: cameras per row.
        alpha: SSIM share.
        ssim_window: odd number of SSIM taps.

    Returns:
        ``r`` ``(*B, H, W)`` and ``valid`` ``(*B, H, W)``.
    """
    if not 0.0 <= alpha <= 1.0 or ssim_window < 1 or ssim_window % 2 == 0:
        raise ConfigError(
            f"photometric_residuals: need 0 <= alpha <= 1 and odd ssim_window, got {alpha}, {ssim_window}"
        )
    check_tensor("image_tgt", image_tgt, (3, None, None))
    check_tensor("image_src", image_src, (3, None, None))
    check_tensor("depth_tgt", depth_tgt, (None, None))
    _check_cameras(
        K_tgt=K_tgt, cam_from_world_tgt=cam_from_world_tgt, K_src=K_src, cam_from_world_src=cam_from_world_src
    )
    check_same_dtype(image_tgt=image_tgt, image_src=image_src, depth_tgt=depth_tgt, K_tgt=K_tgt)
    H, W = depth_tgt.shape[-2:]
    if tuple(image_tgt.shape[-2:]) != (H, W):
        raise ShapeError(f"image_tgt {tuple(image_tgt.shape)} and depth_tgt {tuple(depth_tgt.shape)} differ in H, W")
    batch = broadcast_batch(
        image_tgt=image_tgt.shape[:-3], image_src=image_src.shape[:-3], depth_tgt=depth_tgt.shape[:-2],
        K_tgt=K_tgt.shape[:-2], cam_from_world_tgt=cam_from_world_tgt.shape[:-2],
        K_src=K_src.shape[:-2], cam_from_world_src=cam_from_world_src.shape[:-2],
    )  # fmt: skip
    ok_depth = torch.isfinite(depth_tgt) & (depth_tgt > 0)
    safe_depth = torch.where(ok_depth, depth_tgt, torch.ones_like(depth_tgt))
    uv, z = _warp_grid(safe_depth, K_tgt, cam_from_world_tgt, K_src, cam_from_world_src)
    Hs, Ws = image_src.shape[-2:]
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    valid = (ok_depth & (z > 1e-8) & inside).expand(*batch, H, W)
    # Out-of-image coordinates are clamped before sampling: they are masked anyway, and a huge
    # coordinate (a point near the source image plane) must not reach grid_sample.
    grid = torch.stack(
        [2.0 * u.clamp(-1.0, Ws) / max(Ws - 1, 1) - 1.0, 2.0 * v.clamp(-1.0, Hs) / max(Hs - 1, 1) - 1.0], dim=-1
    ).expand(*batch, H, W, 2)
    src = image_src.expand(*batch, 3, Hs, Ws).reshape(-1, 3, Hs, Ws)
    tgt = image_tgt.expand(*batch, 3, H, W).reshape(-1, 3, H, W)
    warped = F.grid_sample(src, grid.reshape(-1, H, W, 2), mode="bilinear", padding_mode="border", align_corners=True)
    ssim = kornia.metrics.ssim(tgt, warped, ssim_window)
    dssim = ((1.0 - ssim) / 2.0).clamp(0.0, 1.0)
    r = (alpha * dssim + (1.0 - alpha) * (tgt - warped).abs()).mean(dim=1).reshape(*batch, H, W)
    return torch.where(valid, r, torch.zeros_like(r)), valid


def edge_aware_smoothness(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Monodepth2 edge-aware smoothness ``mean|d_x D'| e^{-|d_x I|} + mean|d_y D'| e^{-|d_y I|}``.

    ``D' = D / mean(D)`` per map (Monodepth2 normalises disparity the same way), with the mean
    *not* detached: the loss is then exactly invariant to a global depth scale, so its gradient
    has no component along the scale and cannot shrink the depth to lower the loss (with a
    detached mean it would). ``|d I|`` is the channel mean of the absolute forward differences.
    Means are over all pixel differences and leading dims.

    Args:
        depth: ``(*B, H, W)`` positive depth.
        image: ``(*B, 3, H, W)`` in ``[0, 1]``.

    Returns:
        0-dim tensor.
    """
    check_tensor("depth", depth, (None, None))
    check_tensor("image", image, (3, None, None))
    check_same_dtype(depth=depth, image=image)
    if tuple(image.shape[-2:]) != tuple(depth.shape[-2:]) or min(depth.shape[-2:]) < 2:
        raise ShapeError(f"depth {tuple(depth.shape)} and image {tuple(image.shape)} need equal H, W >= 2")
    broadcast_batch(depth=depth.shape[:-2], image=image.shape[:-3])
    d = depth / depth.mean(dim=(-2, -1), keepdim=True).clamp_min(torch.finfo(depth.dtype).tiny)
    dx_d = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy_d = (d[..., 1:, :] - d[..., :-1, :]).abs()
    dx_i = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=-3)
    dy_i = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=-3)
    return (dx_d * torch.exp(-dx_i)).mean() + (dy_d * torch.exp(-dy_i)).mean()


def baseline_depth_residuals(
    depth: torch.Tensor,
    depth_base: torch.Tensor,
    conf_base: torch.Tensor,
    *,
    q: float = 0.5,
    scale_align: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """BDC: ``|s D - D_base|`` on the top-``q`` share of confident baseline pixels of each map.

    The confident set of a map holds its pixels with ``conf_base >= quantile(conf_base, 1 - q)``
    (ties included) and a positive finite baseline depth; pixels with a non-positive or
    non-finite ``D`` are invalid too.

    ``scale_align`` (our deviation from the paper's plain L1): ``s`` is the median of
    ``D_base / D`` over all confident pixels of all leading dims (one factor: the maps come from
    one forward, which shares one scale), detached. A forward on a subset of views of a
    scale-normalising model (sg-tiny: units of view 0's median depth; VGGT) predicts in another
    scale than the full-view baseline, and an unaligned L1 would pull towards that arbitrary
    scale instead of anchoring the shape. With ``scale_align=False`` ``s = 1``.

    Args:
        depth: ``(*B, H, W)`` adapted depth.
        depth_base: ``(*B, H, W)`` baseline depth.
        conf_base: ``(*B, H, W)`` baseline confidence (larger = more confident).
        q: share of pixels kept, in ``(0, 1]``.
        scale_align: see above.

    Returns:
        ``r`` ``(*B, H, W)`` in baseline depth units and ``valid`` ``(*B, H, W)``.
    """
    if not 0.0 < q <= 1.0:
        raise ConfigError(f"baseline_depth_residuals: q must be in (0, 1], got {q}")
    for name, x in (("depth", depth), ("depth_base", depth_base), ("conf_base", conf_base)):
        check_tensor(name, x, (None, None))
    check_same_dtype(depth=depth, depth_base=depth_base, conf_base=conf_base)
    if not depth.shape == depth_base.shape == conf_base.shape:
        raise ShapeError(
            f"depth, depth_base and conf_base must share one shape, got {tuple(depth.shape)}, "
            f"{tuple(depth_base.shape)}, {tuple(conf_base.shape)}"
        )
    shape = depth.shape
    base_ok = torch.isfinite(depth_base) & (depth_base > 0) & torch.isfinite(conf_base)
    conf = torch.where(base_ok, conf_base, torch.full_like(conf_base, float("nan"))).reshape(-1, shape[-2] * shape[-1])
    threshold = torch.nanquantile(conf, 1.0 - q, dim=-1, keepdim=True)
    confident = (conf >= threshold).reshape(shape) & base_ok
    valid = confident & torch.isfinite(depth) & (depth > 0)
    safe = torch.where(valid, depth, torch.ones_like(depth))
    base = torch.where(valid, depth_base, torch.ones_like(depth_base))
    s = torch.ones((), dtype=depth.dtype, device=depth.device)
    if scale_align and bool(valid.any()):
        s = (base.detach()[valid] / safe.detach()[valid]).median()
    r = (s * safe - base).abs()
    return torch.where(valid, r, torch.zeros_like(r)), valid


def robust_mean(r: torch.Tensor, valid: torch.Tensor, delta: torch.Tensor | float | None) -> torch.Tensor:
    """Mean of ``huber(r, delta)`` over the valid entries (plain mean of ``r`` if ``delta`` is None).

    Returns:
        0-dim tensor; ``nan`` when no entry is valid (the TTA loop skips that term).
    """
    if not isinstance(r, torch.Tensor) or not isinstance(valid, torch.Tensor) or r.shape != valid.shape:
        raise ShapeError("robust_mean: r and valid must be tensors of one shape")
    valid = valid.to(torch.bool)
    n = valid.sum()
    if int(n) == 0:
        return r.new_full((), float("nan"))
    r = torch.where(valid, r, torch.zeros_like(r))
    values = r if delta is None else huber(r, delta)
    return torch.where(valid, values, torch.zeros_like(values)).sum() / n.to(r.dtype)
