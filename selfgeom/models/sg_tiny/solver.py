"""sg-tiny's camera solver: differentiable Procrustes on learned correspondences, chained over views.

The network predicts depth and dense soft correspondences; the poses follow from geometry rather
than from a regression head (as pointmap models recover cameras by alignment):

1. For every ordered view pair ``(a, b)``, the cells of view ``a`` lifted with their own depth
   (``dst``) and their matches in view ``b`` lifted with ``b``'s depth (``src``) give a weighted
   Sim(3) ``dst ≈ c R src + t`` (:func:`weighted_sim3`), refined by iteratively reweighted least
   squares with a Cauchy kernel on depth-relative residuals (:func:`robust_pair_sim3`). ``c``
   absorbs the per-view depth scale error.
2. The fits of ``(a, b)`` and ``(b, a)`` come from different correspondences (``a``'s cells
   matched into ``b`` and ``b``'s into ``a``) and are two estimates of one relative pose; each is
   replaced by their support-weighted mean (:func:`symmetrize_pair_fits`).
3. A maximum spanning tree of the pair weights grown from view 0 (Prim) picks, for each view,
   the already placed view it overlaps most, and the poses are composed along it
   (:func:`chain_poses`); views far from the reference are reached through their neighbours.
   The tree is a discrete choice (no gradient); the composition is differentiable.

All functions are pure torch and batched over a leading clip dimension ``B``.
"""

from __future__ import annotations

import torch

from selfgeom.geometry.sim3 import apply_sim3_to_points
from selfgeom.geometry.so3 import axis_angle_to_rotmat, rotmat_to_axis_angle, skew

__all__ = ["chain_poses", "refine_pair_reprojection", "robust_pair_sim3", "symmetrize_pair_fits", "weighted_sim3"]


def weighted_sim3(
    src: torch.Tensor, dst: torch.Tensor, weight: torch.Tensor, *, eps: float = 1e-6, floor: float = 1e-4
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted least-squares similarity ``dst ≈ s R src + t`` (Umeyama with weights).

    Never raises and keeps gradients finite: every point gets at least the weight ``floor`` (a
    zero-weight set becomes the unweighted fit), and ``eps * diag(3, 2, 1)`` added to the
    cross-covariance keeps its singular values distinct (the SVD's gradient divides by their
    differences) while biasing the rotation slightly toward the identity. Run it in float64 when
    the result is differentiated.

    Args:
        src, dst: ``(*B, M, 3)``; weight: ``(*B, M)`` (>= 0).

    Returns:
        ``s (*B,)``, ``R (*B, 3, 3)`` (det +1), ``t (*B, 3)``.
    """
    w = weight + floor
    w = w / w.sum(dim=-1, keepdim=True)
    mean_x = (w[..., None] * src).sum(dim=-2)
    mean_y = (w[..., None] * dst).sum(dim=-2)
    xc = src - mean_x[..., None, :]
    yc = dst - mean_y[..., None, :]
    sigma_x = (w * (xc * xc).sum(dim=-1)).sum(dim=-1)
    spread = torch.tensor([3.0, 2.0, 1.0], dtype=src.dtype, device=src.device)
    cov = torch.einsum("...m,...mi,...mj->...ij", w, yc, xc) + eps * torch.diag(spread)
    u, d, vh = torch.linalg.svd(cov)
    det = torch.linalg.det(u @ vh)
    sign = torch.stack([torch.ones_like(det), torch.ones_like(det), torch.where(det < 0, -1.0, 1.0)], dim=-1)
    R = u @ torch.diag_embed(sign) @ vh
    s = (d * sign).sum(dim=-1) / sigma_x.clamp_min(1e-12)
    t = mean_y - s[..., None] * (R @ mean_x[..., None])[..., 0]
    return s, R, t


def robust_pair_sim3(
    src: torch.Tensor,
    dst: torch.Tensor,
    weight: torch.Tensor,
    *,
    iterations: int = 3,
    sigma: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`weighted_sim3` refined by IRLS with a Cauchy kernel on ``|dst - fit(src)| / |dst_z|``.

    Args:
        src, dst: ``(*B, M, 3)``; weight: ``(*B, M)`` prior weights (>= 0).
        iterations: reweighted refits after the first fit; sigma: the kernel's relative scale.

    Returns:
        ``s, R, t`` as :func:`weighted_sim3` and the final per-point weights ``(*B, M)``.
    """
    s, R, t = weighted_sim3(src, dst, weight)
    w = weight
    for _ in range(iterations):
        r = (dst - apply_sim3_to_points(src, s, R, t)).norm(dim=-1) / dst[..., 2].abs().clamp_min(1e-6)
        w = weight / (1.0 + (r / sigma) ** 2)
        s, R, t = weighted_sim3(src, dst, w)
    return s, R, t, w


def refine_pair_reprojection(
    src: torch.Tensor,
    uv_dst: torch.Tensor,
    K_dst: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    weight: torch.Tensor,
    *,
    iterations: int = 4,
    sigma_px: float = 2.0,
    damping: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton on the reprojection error of ``src`` points into the ``dst`` view (robust PnP).

    Minimises ``sum w rho(|pi(K (R src + t)) - uv_dst|)`` with a Cauchy ``rho`` of scale
    ``sigma_px``, starting from ``(R, t)``. Unlike the 3D fit it does not use the ``dst`` view's
    depth, so depth noise along that view's rays does not bias the pose. Unrolled: differentiable.

    Args:
        src: ``(*B, M, 3)`` points in the source camera; uv_dst: ``(*B, M, 2)`` their observed
            centre-origin pixels in the destination view; K_dst: ``(*B, 3, 3)``.
        R, t: ``(*B, 3, 3)``, ``(*B, 3)`` initial ``dst_from_src``; weight: ``(*B, M)`` (>= 0).

    Returns:
        refined ``R``, ``t`` and the final per-point weights ``(*B, M)``.
    """
    fx, fy = K_dst[..., 0, 0, None], K_dst[..., 1, 1, None]
    cx, cy = K_dst[..., 0, 2, None], K_dst[..., 1, 2, None]
    eye = torch.eye(6, dtype=src.dtype, device=src.device)
    w = weight
    for _ in range(iterations):
        P = src @ R.transpose(-1, -2) + t[..., None, :]
        z = P[..., 2].clamp_min(1e-3)
        u = fx * P[..., 0] / z + cx
        v = fy * P[..., 1] / z + cy
        r = torch.stack([u - uv_dst[..., 0], v - uv_dst[..., 1]], dim=-1)  # (*B, M, 2)
        front = (P[..., 2] > 1e-3).to(src.dtype)
        w = weight * front / (1.0 + (r.norm(dim=-1) / sigma_px) ** 2)
        zero = torch.zeros_like(z)
        J_pi = torch.stack(
            [
                torch.stack([fx / z, zero, -fx * P[..., 0] / z**2], dim=-1),
                torch.stack([zero, fy / z, -fy * P[..., 1] / z**2], dim=-1),
            ],
            dim=-2,
        )  # (*B, M, 2, 3)
        J_P = torch.cat([-skew(P), torch.eye(3, dtype=src.dtype, device=src.device).expand_as(skew(P))], dim=-1)
        J = J_pi @ J_P  # (*B, M, 2, 6)
        H = torch.einsum("...m,...mki,...mkj->...ij", w, J, J)
        g = torch.einsum("...m,...mki,...mk->...i", w, J, r)
        scale = H.diagonal(dim1=-2, dim2=-1).mean(dim=-1, keepdim=True)[..., None].clamp_min(1e-12)
        delta = -torch.linalg.solve(H + (damping * scale + 1e-9) * eye, g[..., None])[..., 0]
        dR = axis_angle_to_rotmat(delta[..., :3])
        R = dR @ R
        t = (dR @ t[..., None])[..., 0] + delta[..., 3:]
    return R, t, w


def _inverse_fits(
    scale: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """At ``[a, b]``: the ``(a, b)`` fit implied by inverting the ``(b, a)`` fit (``(*B, N, N)`` fits).

    ``X_b / s_ba = R_ba X_a + t_ba`` inverts to ``s = 1 / s_ba``, ``R = R_ba^T``, ``t = -s_ba R_ba^T t_ba``.
    """
    R_inv = R.transpose(-4, -3).transpose(-1, -2)
    s_rev = scale.transpose(-2, -1)
    return 1.0 / s_rev, R_inv, -s_rev[..., None] * (R_inv @ t.transpose(-3, -2)[..., None])[..., 0]


def symmetrize_pair_fits(
    scale: torch.Tensor, R: torch.Tensor, t: torch.Tensor, support: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Average each pair fit with the inverse of the reverse pair's fit, weighted by their support.

    Fits use :func:`chain_poses`' convention ``X_a / s_ab ≈ R_ab X_b + t_ab``. For ``a < b`` the
    mean moves ``u = w_ba / (w_ab + w_ba)`` of the way from the ``(a, b)`` fit to the inverted
    ``(b, a)`` fit: along the geodesic for the rotation (log / exp maps, smooth at the identity,
    so it stays differentiable where the two agree), linearly for the translation, geometrically
    for the scale. The ``(b, a)`` entry becomes its exact inverse, so the result does not depend
    on which direction a later step reads; the diagonal (self-fits) is left as it is.

    Args:
        scale: ``(*B, N, N)``; R: ``(*B, N, N, 3, 3)``; t: ``(*B, N, N, 3)``;
            support: ``(*B, N, N)`` (>= 0; a pair and its reverse both at 0 weigh equally).

    Returns:
        ``scale, R, t`` of the same shapes.
    """
    s_inv, R_inv, t_inv = _inverse_fits(scale, R, t)
    w_rev = support.transpose(-2, -1)
    u = (w_rev + 1e-12) / (support + w_rev + 2e-12)
    R_mean = R @ axis_angle_to_rotmat(rotmat_to_axis_angle(R.transpose(-1, -2) @ R_inv) * u[..., None])
    t_mean = t + u[..., None] * (t_inv - t)
    s_mean = scale * torch.exp(u * torch.log(s_inv / scale))
    s_back, R_back, t_back = _inverse_fits(s_mean, R_mean, t_mean)
    n = scale.shape[-1]
    upper = torch.ones(n, n, dtype=torch.bool, device=scale.device).triu(1)
    lower = upper.T
    s_out = torch.where(upper, s_mean, torch.where(lower, s_back, scale))
    R_out = torch.where(upper[..., None, None], R_mean, torch.where(lower[..., None, None], R_back, R))
    t_out = torch.where(upper[..., None], t_mean, torch.where(lower[..., None], t_back, t))
    return s_out, R_out, t_out


def _maximum_spanning_tree(pair_weight: torch.Tensor) -> list[tuple[int, int]]:
    """``(child, parent)`` edges in the order Prim grows them from view 0 over ``(N, N)`` weights."""
    n = pair_weight.shape[0]
    placed = [0]
    free = list(range(1, n))
    edges = []
    sym = (pair_weight + pair_weight.T).tolist()
    while free:
        child, parent = max(((c, p) for c in free for p in placed), key=lambda cp: (sym[cp[0]][cp[1]], -cp[0], -cp[1]))
        edges.append((child, parent))
        placed.append(child)
        free.remove(child)
    return edges


def chain_poses(
    scale: torch.Tensor, R: torch.Tensor, t: torch.Tensor, pair_weight: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Compose pairwise fits into ``cam_from_world`` along a maximum spanning tree from view 0.

    Args:
        scale, R, t: pair fits of raw (unscaled) camera-frame points, ``(B, N, N)``,
            ``(B, N, N, 3, 3)``, ``(B, N, N, 3)``: ``X_a / scale[a, b] ≈ R[a, b] X_b + t[a, b]``,
            so ``t`` is in view ``b``'s raw depth unit and ``scale[a, b]`` is ``a``'s depth unit
            relative to ``b``'s.
        pair_weight: ``(B, N, N)`` support of each fit (the tree maximises ``w[a, b] + w[b, a]``).

    Returns:
        ``cam_from_world (B, N, 4, 4)`` with view 0 the identity, translations in view 0's depth
        unit; ``view_scale (B, N)``: each view's raw depth divided by it is in that unit (1 for
        view 0); ``parent (B, N)`` int64, the tree (-1 for view 0).
    """
    b, n = scale.shape[:2]
    eye = torch.eye(4, dtype=R.dtype, device=R.device)
    out_T, out_s, out_parent = [], [], []
    for k in range(b):
        T = [eye] + [None] * (n - 1)
        c = [torch.ones((), dtype=R.dtype, device=R.device)] + [None] * (n - 1)
        parent = [-1] * n
        for child, par in _maximum_spanning_tree(pair_weight[k].detach()):
            c_child = scale[k, child, par] * c[par]
            rel = torch.cat(
                [torch.cat([R[k, child, par], (t[k, child, par] / c[par])[:, None]], dim=1), eye[3:]], dim=0
            )
            T[child] = rel @ T[par]
            c[child] = c_child
            parent[child] = par
        out_T.append(torch.stack(T))
        out_s.append(torch.stack(c))
        out_parent.append(torch.tensor(parent, device=R.device))
    return torch.stack(out_T), torch.stack(out_s), torch.stack(out_parent)
