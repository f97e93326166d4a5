"""sg-tiny's correspondences and camera solver: soft and refined matches, weighted Sim(3), robust PnP
refinement, symmetric pair fits and the spanning-tree chain."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.geometry.camera import invert_pose
from selfgeom.geometry.so3 import axis_angle_to_rotmat, geodesic_angle_rad
from selfgeom.models.sg_tiny.model import SGTiny, SGTinyConfig, cell_grid, refine_matches, soft_correspondences
from selfgeom.models.sg_tiny.solver import (
    chain_poses,
    refine_pair_reprojection,
    robust_pair_sim3,
    symmetrize_pair_fits,
    weighted_sim3,
)

F64 = torch.float64


def _random_sim3(g: torch.Generator) -> tuple[float, torch.Tensor, torch.Tensor]:
    s = float(torch.empty(()).uniform_(0.5, 2.0, generator=g))
    R = axis_angle_to_rotmat(torch.randn(3, generator=g, dtype=F64) * 0.8)
    t = torch.randn(3, generator=g, dtype=F64)
    return s, R, t


def _points(g: torch.Generator, m: int) -> torch.Tensor:
    """``(m, 3)`` points in front of a camera (depth 1..4)."""
    xy = torch.empty(m, 2, dtype=F64).uniform_(-1.0, 1.0, generator=g)
    z = torch.empty(m, 1, dtype=F64).uniform_(1.0, 4.0, generator=g)
    return torch.cat([xy * z, z], dim=-1)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_weighted_sim3_recovers_an_exact_similarity(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    s, R, t = _random_sim3(g)
    src = _points(g, 40)
    dst = s * src @ R.T + t
    weight = torch.rand(40, generator=g, dtype=F64) + 0.1
    s_hat, R_hat, t_hat = weighted_sim3(src, dst, weight, eps=0.0)
    assert math.isclose(float(s_hat), s, rel_tol=1e-6)
    assert float(geodesic_angle_rad(R_hat, R)) < 1e-6 and torch.allclose(t_hat, t, atol=1e-6)


def test_robust_fit_ignores_outliers_that_a_plain_fit_does_not() -> None:
    g = torch.Generator().manual_seed(0)
    s, R, t = _random_sim3(g)
    src = _points(g, 100)
    dst = s * src @ R.T + t
    dst[:20] += torch.randn(20, 3, generator=g, dtype=F64) * 2.0  # 20 % gross outliers
    weight = torch.ones(100, dtype=F64)
    _, R_plain, _ = weighted_sim3(src, dst, weight)
    _, R_robust, _, w = robust_pair_sim3(src, dst, weight, iterations=5)
    assert float(geodesic_angle_rad(R_robust, R)) < 0.1 * float(geodesic_angle_rad(R_plain, R))
    assert float(w[:20].mean()) < 0.2 * float(w[20:].mean())


def test_zero_weights_give_finite_values_and_gradients() -> None:
    g = torch.Generator().manual_seed(1)
    src = _points(g, 30).requires_grad_(True)
    dst = _points(g, 30)
    s, R, t = weighted_sim3(src, dst, torch.zeros(30, dtype=F64))
    (s + R.sum() + t.sum()).backward()
    assert torch.isfinite(torch.stack([s, R.sum(), t.sum()])).all() and torch.isfinite(src.grad).all()


def test_reprojection_refinement_converges_to_the_true_pose() -> None:
    g = torch.Generator().manual_seed(2)
    _, R, t = _random_sim3(g)
    R = axis_angle_to_rotmat(torch.tensor([0.05, -0.2, 0.03], dtype=F64))
    t = torch.tensor([0.3, -0.1, 0.2], dtype=F64)
    src = _points(g, 80)
    K = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]], dtype=F64)
    P = src @ R.T + t
    uv = (P @ K.T)[:, :2] / P[:, 2:]
    R0 = axis_angle_to_rotmat(torch.tensor([0.02, 0.03, -0.02], dtype=F64)) @ R
    R_hat, t_hat, w = refine_pair_reprojection(src, uv, K, R0, t + 0.05, torch.ones(80, dtype=F64), iterations=8)
    assert float(geodesic_angle_rad(R_hat, R)) < 1e-6 and torch.allclose(t_hat, t, atol=1e-6)
    assert float(w.min()) > 0.99  # no residual left, so nothing is downweighted


def test_chain_composes_pair_fits_along_the_best_overlap() -> None:
    # views 0 - 1 - 2 on a line: 2 overlaps 1 strongly and 0 not at all, so it is placed through 1
    g = torch.Generator().manual_seed(3)
    gt = torch.eye(4, dtype=F64).repeat(3, 1, 1)
    for k in (1, 2):
        gt[k, :3, :3] = axis_angle_to_rotmat(torch.randn(3, generator=g, dtype=F64) * 0.3)
        gt[k, :3, 3] = torch.randn(3, generator=g, dtype=F64)
    depth_scale = torch.tensor([1.0, 1.7, 0.6], dtype=F64)  # each view's raw depth unit
    n = 3
    scale = torch.ones(1, n, n, dtype=F64)
    R = torch.eye(3, dtype=F64).repeat(1, n, n, 1, 1)
    t = torch.zeros(1, n, n, 3, dtype=F64)
    for a in range(n):
        for b in range(n):
            rel = gt[a] @ invert_pose(gt[b])  # cam_a_from_cam_b in world units
            scale[0, a, b] = depth_scale[a] / depth_scale[b]
            R[0, a, b] = rel[:3, :3]
            t[0, a, b] = rel[:3, 3] * depth_scale[b]  # in b's raw unit
    t[0, 2, 0] += 10.0  # a wrong direct fit that the tree must not use
    weight = torch.tensor([[[0.0, 50.0, 1.0], [50.0, 0.0, 60.0], [1.0, 60.0, 0.0]]], dtype=F64)
    T, view_scale, parent = chain_poses(scale, R, t, weight)
    assert parent.tolist() == [[-1, 0, 1]]
    assert torch.allclose(T[0], gt, atol=1e-9) and torch.allclose(view_scale[0], depth_scale, atol=1e-12)


def test_soft_correspondences_are_sub_cell_and_mutual() -> None:
    rc, uv = cell_grid(3, 4, 8, dtype=torch.float32, device=torch.device("cpu"))
    assert uv[0].tolist() == [4.0, 4.0] and uv[5].tolist() == [12.0, 12.0]
    p = 12
    logits = torch.full((1, 2, 2, p, p), -30.0)
    for q in range(p):  # view 0 cell q matches view 1 cell q, and back; cell 5 splits with cell 6
        logits[0, 0, 1, q, q] = logits[0, 1, 0, q, q] = 10.0
    logits[0, 0, 1, 5, 6] = 10.0
    logits[0, 1, 0, 3, 3] = -30.0
    logits[0, 1, 0, 3, 11] = 10.0  # view 1 cell 3 points far away: not mutual for view 0 cell 3
    m_uv, weight = soft_correspondences(logits, rc, uv)
    assert torch.allclose(m_uv[0, 0, 1, 5], (uv[5] + uv[6]) / 2, atol=1e-4)  # between the two cells
    assert torch.allclose(m_uv[0, 0, 1, 2], uv[2], atol=1e-4)
    assert float(weight[0, 0, 1, 3]) == 0.0 and float(weight[0, 0, 1, 2]) > 0.99


def _fine_grid_positions(h: int, w: int, stride: float) -> torch.Tensor:
    vs = (torch.arange(h) + 0.5) * stride - 0.5
    us = (torch.arange(w) + 0.5) * stride - 0.5
    return torch.stack(torch.meshgrid(us, vs, indexing="xy"), dim=-1).reshape(-1, 2)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sigma=st.floats(2.0, 8.0), log_scale=st.floats(0.0, 3.0))
def test_refined_matches_are_the_soft_argmax_under_a_gaussian_prior(seed: int, sigma: float, log_scale: float) -> None:
    # the one-product implementation equals the direct formula: softmax over every position of
    # view j of (scale * cosine - |pos - coarse|^2 / (2 sigma^2)), then the mean position
    g = torch.Generator().manual_seed(seed)
    b, n, c, h, w = 1, 3, 6, 12, 16
    fine = torch.randn(b, n, c, h, w, generator=g)
    _, cell_uv = cell_grid(6, 8, 8, dtype=torch.float32, device=torch.device("cpu"))
    coarse = torch.rand(b, n, n, cell_uv.shape[0], 2, generator=g) * torch.tensor([63.0, 47.0])
    ls = torch.tensor(log_scale)
    out = refine_matches(fine, cell_uv, coarse, ls, sigma_px=sigma, height=48, width=64)
    maps = F.normalize(fine, dim=2)
    grid = ((cell_uv + 0.5) * torch.tensor([2 / 64, 2 / 48]) - 1).expand(b * n, -1, 2)[:, :, None]
    query = F.grid_sample(maps.reshape(b * n, c, h, w), grid, align_corners=False)[..., 0]
    query = F.normalize(query, dim=1).reshape(b, n, c, -1)
    pos = _fine_grid_positions(h, w, 4.0)
    logits = ls.exp() * torch.einsum("bicp,bjcq->bijpq", query, maps.flatten(3))
    d2 = ((coarse[..., None, :] - pos) ** 2).sum(-1)
    expected = (logits - d2 / (2 * sigma**2)).softmax(-1) @ pos
    assert torch.allclose(out, expected, atol=2e-3)


def test_refined_matches_stay_put_on_uninformative_descriptors() -> None:
    # what a fresh head (nearly constant descriptors) does: the prior's mean, the coarse match
    _, cell_uv = cell_grid(12, 16, 8, dtype=torch.float32, device=torch.device("cpu"))
    coarse = 20.0 + torch.rand(1, 2, 2, cell_uv.shape[0], 2, generator=torch.Generator().manual_seed(0)) * 50.0
    out = refine_matches(
        torch.ones(1, 2, 4, 24, 32), cell_uv, coarse, torch.tensor(3.0), sigma_px=4.0, height=96, width=128
    )
    assert torch.allclose(out, coarse, atol=1e-3)


def test_refined_matches_find_the_true_shift_and_pass_gradients() -> None:
    # view 1 is view 0 moved 8 px to the right: the true match of every cell is 8 px right of
    # it; coarse matches 3.6 px off are pulled to within about a pixel (the candidates lie on the
    # 4 px grid of the maps, the cells' pixels between its nodes)
    g = torch.Generator().manual_seed(3)
    field = F.interpolate(torch.randn(1, 16, 12, 20, generator=g), size=(48, 80), mode="bilinear")
    fine = torch.stack([field[..., 8:32, 8:40], field[..., 8:32, 6:38]], dim=1)  # (1, 2, 16, 24, 32)
    _, cell_uv = cell_grid(12, 16, 8, dtype=torch.float32, device=torch.device("cpu"))
    true = (cell_uv + torch.tensor([8.0, 0.0])).expand(1, 2, 2, -1, 2)
    coarse = (true + torch.tensor([3.0, -2.0])).requires_grad_(True)
    fine.requires_grad_(True)
    out = refine_matches(fine, cell_uv, coarse, torch.tensor(math.log(50.0)), sigma_px=4.0, height=96, width=128)
    inner = (cell_uv[:, 0] >= 8) & (cell_uv[:, 0] <= 108) & (cell_uv[:, 1] >= 8) & (cell_uv[:, 1] <= 84)
    err = (out[0, 0, 1] - true[0, 0, 1]).detach().norm(dim=-1)[inner]
    assert float(err.median()) < 1.5 and float(err.max()) < 3.2  # every cell closer than the coarse 3.6 px
    out[0, 0, 1].sum().backward()
    assert coarse.grad is not None and float(coarse.grad.abs().sum()) > 0
    assert fine.grad is not None and float(fine.grad.abs().sum()) > 0


def test_model_cameras_come_from_the_solver() -> None:
    # the same image twice: the cells of view 1 match view 0 at (nearly) their own place, so the
    # solved pose is close to the identity even with random weights (only view 0's own tokens and
    # the sub-cell soft matches differ), while a regression head would output anything
    torch.manual_seed(0)
    model = SGTiny(SGTinyConfig.preset("micro")).eval()
    image = torch.rand(1, 1, 3, 96, 128)
    with torch.no_grad():
        pred = model(image.expand(1, 2, 3, 96, 128))
    T = pred.cam_from_world[0, 1].double()
    assert math.degrees(float(geodesic_angle_rad(T[:3, :3], torch.eye(3, dtype=F64)))) < 1.0
    assert float(T[:3, 3].norm()) < 0.02
    assert float(pred.match_weight[0, 1, 0].mean()) > 0.2 and float(pred.match_weight[0, 0, 0].max()) == 0.0


def _pair_fits(g: torch.Generator, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random (not mutually consistent) fits ``(1, n, n)`` in :func:`chain_poses`' convention."""
    scale = torch.empty(1, n, n, dtype=F64).uniform_(0.5, 2.0, generator=g)
    R = axis_angle_to_rotmat(torch.randn(1, n, n, 3, generator=g, dtype=F64) * 0.8)
    t = torch.randn(1, n, n, 3, generator=g, dtype=F64)
    return scale, R, t


def _inverse_fit(scale: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The fit of ``(b, a)`` implied by each ``(a, b)``, at index ``[a, b]``."""
    R_inv = R.transpose(-1, -2)
    return 1.0 / scale, R_inv, -scale[..., None] * (R_inv @ t[..., None])[..., 0]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_symmetrized_fits_are_mutually_inverse_and_keep_consistent_fits(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    n = 4
    scale, R, t = _pair_fits(g, n)
    support = torch.rand(1, n, n, generator=g, dtype=F64) * 10
    s2, R2, t2 = symmetrize_pair_fits(scale, R, t, support)
    s_inv, R_inv, t_inv = _inverse_fit(s2, R2, t2)
    off = ~torch.eye(n, dtype=torch.bool)
    # the new (b, a) fit is the exact inverse of the new (a, b) fit; self-fits stay as they were
    assert torch.allclose(s2.transpose(1, 2)[:, off], s_inv[:, off], atol=1e-9)
    assert float(geodesic_angle_rad(R2.transpose(1, 2), R_inv)[:, off].max()) < 1e-7
    assert torch.allclose(t2.transpose(1, 2)[:, off], t_inv[:, off], atol=1e-9)
    assert torch.equal(s2[:, ~off], scale[:, ~off]) and torch.equal(R2[:, ~off], R[:, ~off])
    # already consistent fits are left as they are
    s3, R3, t3 = symmetrize_pair_fits(s2, R2, t2, support)
    assert torch.allclose(s3, s2, atol=1e-9) and torch.allclose(R3, R2, atol=1e-7) and torch.allclose(t3, t2, atol=1e-9)


def test_symmetrized_fit_follows_the_better_supported_direction() -> None:
    g = torch.Generator().manual_seed(4)
    scale, R, t = _pair_fits(g, 2)
    s_inv, R_inv, t_inv = _inverse_fit(scale, R, t)
    one_sided = torch.tensor([[[0.0, 5.0], [0.0, 0.0]]], dtype=F64)  # only (0, 1) has support
    s2, R2, t2 = symmetrize_pair_fits(scale, R, t, one_sided)
    assert torch.allclose(R2[0, 0, 1], R[0, 0, 1], atol=1e-9) and torch.allclose(t2[0, 0, 1], t[0, 0, 1], atol=1e-9)
    assert torch.allclose(R2[0, 1, 0], R_inv[0, 0, 1], atol=1e-7) and math.isclose(float(s2[0, 1, 0]), float(s_inv[0, 0, 1]))
    equal = torch.tensor([[[0.0, 5.0], [5.0, 0.0]]], dtype=F64)  # equal support: the geodesic midpoint
    _, R3, t3 = symmetrize_pair_fits(scale, R, t, equal)
    reverse_as_ab = R_inv[0, 1, 0]  # (1, 0)'s fit inverted into the (0, 1) direction
    to_ab = float(geodesic_angle_rad(R3[0, 0, 1], R[0, 0, 1]))
    to_ba = float(geodesic_angle_rad(R3[0, 0, 1], reverse_as_ab))
    assert math.isclose(to_ab, to_ba, rel_tol=1e-6) and to_ab > 1e-3
    assert torch.allclose(t3[0, 0, 1], (t[0, 0, 1] + t_inv[0, 1, 0]) / 2, atol=1e-9)


def test_symmetrized_fits_have_finite_gradients_at_identities() -> None:
    # exactly agreeing fits (zero geodesic step) and identity self-fits on the diagonal
    n = 3
    scale = torch.ones(1, n, n, dtype=F64, requires_grad=True)
    aa = torch.zeros(1, n, n, 3, dtype=F64, requires_grad=True)
    t = torch.zeros(1, n, n, 3, dtype=F64, requires_grad=True)
    s2, R2, t2 = symmetrize_pair_fits(scale, axis_angle_to_rotmat(aa), t, torch.ones(1, n, n, dtype=F64))
    (s2.sum() + R2.sum() + t2.sum()).backward()
    assert all(torch.isfinite(x.grad).all() for x in (scale, aa, t))


def test_weighted_sim3_with_equal_weights_is_umeyama_and_differs_where_it_must() -> None:
    """Equal weights and eps = 0: the evaluation's Umeyama fit (``geometry.sim3.umeyama_sim3``) to
    1e-12 on noisy points. On collinear points Umeyama raises (evo's degeneracy test), while the
    solver's fit returns finite values and gradients (a training step must not stop): the reason
    both exist."""
    import pytest

    from selfgeom.errors import GeometryError
    from selfgeom.geometry.sim3 import umeyama_sim3

    g = torch.Generator().manual_seed(3)
    s, R, t = _random_sim3(g)
    src = _points(g, 50)
    dst = s * src @ R.T + t + 0.05 * torch.randn(50, 3, generator=g, dtype=F64)
    ours = weighted_sim3(src, dst, torch.ones(50, dtype=F64), eps=0.0, floor=0.0)
    for a, b in zip(ours, umeyama_sim3(src, dst), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    line = torch.linspace(0.0, 1.0, 20, dtype=F64)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    with pytest.raises(GeometryError):
        umeyama_sim3(line, line + 1.0)
    src_line = line.clone().requires_grad_(True)
    s_l, R_l, t_l = weighted_sim3(src_line, line + 1.0, torch.ones(20, dtype=F64))
    (s_l + R_l.sum() + t_l.sum()).backward()
    assert torch.isfinite(torch.stack([s_l, R_l.sum(), t_l.sum()])).all() and torch.isfinite(src_line.grad).all()
