"""Self-Geometry losses: zero at exact geometry, positive under perturbation, masks, gradients."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator

import pytest
import torch
import torch.nn.functional as F

from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene
from selfgeom.datasets.synthetic.correspondences import GTCorrespondences, gt_correspondences
from selfgeom.datasets.synthetic.scene import SyntheticScene
from selfgeom.errors import ShapeError
from selfgeom.geometry.camera import intrinsics_from_params, unproject_depth_map
from selfgeom.geometry.so3 import axis_angle_to_rotmat as so3_exp
from selfgeom.tta.gd import per_loss_gradients
from selfgeom.tta.losses import (
    baseline_depth_residuals,
    ec_residuals_px,
    edge_aware_smoothness,
    mvc_residuals_px,
    photometric_residuals,
    robust_mean,
)

PAIRS = [(1, 0), (0, 2), (2, 1)]  # (source, target)


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    scene = generate_scene(SyntheticSceneConfig(n_views=3, width=64, height=48, gt_points=0, seed=3))
    _MATCHES[id(scene)] = [gt_correspondences(scene, s, t) for s, t in PAIRS]
    return scene


_MATCHES: dict[int, list[GTCorrespondences]] = {}


def _batch(scene: SyntheticScene, dtype: torch.dtype, n: int = 200) -> dict[str, torch.Tensor]:
    """GT matches of the three pairs stacked as ``*B = (3,)``; source pixels are pixel centres
    (so the bilinear depth read is exact), target pixels sub-pixel."""
    uv_src, uv_tgt = [], []
    for (s, _), c in zip(PAIRS, _MATCHES[id(scene)], strict=True):
        assert c.uv_i_px.shape[0] >= n
        pick = torch.randperm(c.uv_i_px.shape[0], generator=torch.Generator().manual_seed(s))[:n]
        uv_src.append(c.uv_i_px[pick])
        uv_tgt.append(c.uv_j_px[pick])
    depth = torch.stack([v.depth_m for v in scene.views]).to(dtype)
    image = torch.stack([v.rgb for v in scene.views]).permute(0, 3, 1, 2).to(dtype) / 255.0
    src, tgt = [p[0] for p in PAIRS], [p[1] for p in PAIRS]
    T, K = scene.cam_from_world.to(dtype), scene.K.to(dtype).expand(3, 3, 3)
    return {
        "uv_src": torch.stack(uv_src).to(dtype), "uv_tgt": torch.stack(uv_tgt).to(dtype),
        "depth_src": depth[src], "depth_tgt": depth[tgt], "image_src": image[src], "image_tgt": image[tgt],
        "K": K, "T_src": T[src], "T_tgt": T[tgt],
    }  # fmt: skip


def _rotate(T: torch.Tensor, deg: float, axis: tuple[float, float, float] = (0.0, 1.0, 0.0)) -> torch.Tensor:
    w = torch.tensor(axis, dtype=T.dtype) * math.radians(deg)
    out = T.clone()
    out[..., :3, :3] = so3_exp(w) @ T[..., :3, :3]
    return out


def _mvc(b: dict[str, torch.Tensor], **over: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    a = {**b, **over}
    return mvc_residuals_px(a["uv_tgt"], a["uv_src"], a["depth_src"], a["K"], a["T_src"], a["K"], a["T_tgt"])


def _ec(b: dict[str, torch.Tensor], **over: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    a = {**b, **over}
    return ec_residuals_px(a["uv_tgt"], a["uv_src"], a["K"], a["T_tgt"], a["K"], a["T_src"])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mvc_zero_at_gt_and_positive_under_perturbation(scene: SyntheticScene, dtype: torch.dtype) -> None:
    b = _batch(scene, dtype)
    r, valid = _mvc(b)
    assert r.shape == valid.shape == (3, 200) and r.dtype == dtype
    assert bool(valid.all())
    assert float(r.max()) < 1e-4  # float32 GT correspondences
    r_pose, _ = _mvc(b, T_tgt=_rotate(b["T_tgt"], 3.0))
    assert float(r_pose.mean(dim=-1).min()) > 0.3  # every pair, 1e4 x the GT level
    r_depth, _ = _mvc(b, depth_src=b["depth_src"] * 1.2)
    assert float(r_depth.mean(dim=-1).min()) > 1.0
    # one pair alone gives the same residuals as its batch row
    r0, _ = mvc_residuals_px(
        b["uv_tgt"][0], b["uv_src"][0], b["depth_src"][0], b["K"][0], b["T_src"][0], b["K"][0], b["T_tgt"][0]
    )
    torch.testing.assert_close(r0, r[0])


def test_mvc_invalid_entries() -> None:
    K = intrinsics_from_params(*(torch.tensor(x, dtype=torch.float64) for x in (50.0, 50.0, 15.5, 11.5)))
    T_src = torch.eye(4, dtype=torch.float64)
    T_tgt = torch.eye(4, dtype=torch.float64)
    T_tgt[2, 3] = -1.5  # target camera 1.5 in front of the source: points at depth 1 are behind it
    depth = torch.full((24, 32), 2.0, dtype=torch.float64)
    depth[0, 0] = 0.0
    depth[5, 5] = float("nan")
    uv_src = torch.tensor([[0.0, 0.0], [5.0, 5.0], [40.0, 3.0], [10.0, 10.0], [20.0, 12.0]], dtype=torch.float64)
    uv_tgt = uv_src.clone()
    depth_near = depth.clone()
    depth_near[10, 10] = 1.0
    r, valid = mvc_residuals_px(uv_tgt, uv_src, depth_near, K, T_src, K, T_tgt)
    assert valid.tolist() == [False, False, False, False, True]  # depth 0, nan, outside, behind, ok
    assert bool((r[~valid] == 0).all())
    assert float(r[4]) > 0  # valid: a moved camera, a real residual
    # no nan/inf leaks into the gradient from invalid entries
    d = depth_near.clone().requires_grad_(True)
    r, valid = mvc_residuals_px(uv_tgt, uv_src, d, K, T_src, K, T_tgt)
    robust_mean(r, valid, 0.5).backward()
    assert bool(torch.isfinite(d.grad).all())


def test_mvc_shape_errors(scene: SyntheticScene) -> None:
    b = _batch(scene, torch.float64, n=20)
    with pytest.raises(ShapeError):
        _mvc(b, uv_src=b["uv_src"][:, :10])
    with pytest.raises(ShapeError):
        _mvc(b, depth_src=b["depth_src"][0, 0])
    with pytest.raises(ShapeError):
        _mvc(b, T_src=b["T_src"][:2])
    with pytest.raises(ShapeError):
        _mvc(b, depth_src=b["depth_src"].float())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ec_zero_at_gt_and_positive_under_rotation(scene: SyntheticScene, dtype: torch.dtype) -> None:
    b = _batch(scene, dtype)
    r, valid = _ec(b)
    assert r.shape == (3, 200) and r.dtype == dtype and bool(valid.all())
    assert float(r.max()) < 1e-4
    r_pose, _ = _ec(b, T_src=_rotate(b["T_src"], 3.0, axis=(1.0, 0.0, 0.0)))
    assert float(r_pose.mean(dim=-1).min()) > 0.1
    with pytest.raises(ShapeError):
        _ec(b, uv_tgt=b["uv_tgt"][..., :1])


def _stereo_exact() -> tuple[torch.Tensor, ...]:
    """Rectified pair with dyadic numbers: ``x_i^T F x_j`` is exactly 0 for equal rows."""
    K = torch.tensor([[64.0, 0.0, 32.0], [0.0, 64.0, 16.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T_tgt = torch.eye(4, dtype=torch.float64)
    T_src = torch.eye(4, dtype=torch.float64)
    T_src[0, 3] = -0.5
    uv_tgt = torch.tensor([[10.0, 4.0], [40.0, 20.0], [3.0, 30.0]], dtype=torch.float64)
    uv_src = uv_tgt - torch.tensor([[8.0, 0.0]], dtype=torch.float64)
    return uv_tgt, uv_src, K, T_tgt, T_src


def test_ec_gradient_finite_at_exact_zero() -> None:
    uv_tgt, uv_src, K, T_tgt, T_src = _stereo_exact()
    K_t, T_s = K.clone().requires_grad_(True), T_src.clone().requires_grad_(True)
    r, valid = ec_residuals_px(uv_tgt, uv_src, K_t, T_tgt, K, T_s)
    assert bool(valid.all()) and bool((r == 0).all())
    r.sum().backward()
    assert bool(torch.isfinite(K_t.grad).all()) and bool(torch.isfinite(T_s.grad).all())
    # plain sqrt would give nan here; the smoothed residual tracks sqrt(d) away from 0
    r1, _ = ec_residuals_px(uv_tgt + torch.tensor([0.0, 1.0], dtype=torch.float64), uv_src, K, T_tgt, K, T_src)
    torch.testing.assert_close(r1, torch.ones(3, dtype=torch.float64) / math.sqrt(2.0), atol=1e-5, rtol=0)


def test_gradcheck_mvc_ec_bdc() -> None:
    gen = torch.Generator().manual_seed(0)
    K = intrinsics_from_params(*(torch.tensor(x, dtype=torch.float64) for x in (40.0, 42.0, 7.5, 5.5)))
    T_src = torch.eye(4, dtype=torch.float64)
    T_tgt = torch.eye(4, dtype=torch.float64)
    T_tgt[:3, :3] = so3_exp(torch.tensor([0.02, -0.05, 0.01], dtype=torch.float64))
    T_tgt[:3, 3] = torch.tensor([0.3, 0.05, -0.02], dtype=torch.float64)
    depth = 2.0 + torch.rand(12, 16, generator=gen, dtype=torch.float64)
    uv_src = (
        torch.rand(6, 2, generator=gen, dtype=torch.float64) * torch.tensor([14.0, 10.0], dtype=torch.float64) + 0.3
    )
    uv_tgt = uv_src + torch.randn(6, 2, generator=gen, dtype=torch.float64)

    def mvc(d: torch.Tensor, k: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return mvc_residuals_px(uv_tgt, uv_src, d, K, T_src, k, t)[0]

    assert torch.autograd.gradcheck(
        mvc, (depth.requires_grad_(True), K.clone().requires_grad_(True), T_tgt.clone().requires_grad_(True))
    )

    def ec(k: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return ec_residuals_px(uv_tgt, uv_src, k, t, K, T_src)[0]

    assert torch.autograd.gradcheck(ec, (K.clone().requires_grad_(True), T_tgt.clone().requires_grad_(True)))

    base = depth.detach() + 0.3 * torch.randn(12, 16, generator=gen, dtype=torch.float64)
    conf = torch.rand(12, 16, generator=gen, dtype=torch.float64)

    def bdc(d: torch.Tensor) -> torch.Tensor:
        return baseline_depth_residuals(d, base, conf, scale_align=False)[0]

    assert torch.autograd.gradcheck(bdc, (depth.detach().clone().requires_grad_(True),))


def _plane_views(dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """Two analytic views of the plane z = 3 (world = target camera) with a smooth texture."""
    H, W = 24, 32
    K = intrinsics_from_params(*(torch.tensor(x, dtype=dtype) for x in (30.0, 30.0, (W - 1) / 2, (H - 1) / 2)))
    T_tgt = torch.eye(4, dtype=dtype)
    T_src = torch.eye(4, dtype=dtype)
    T_src[:3, :3] = so3_exp(torch.tensor([0.0, 0.04, 0.0], dtype=dtype))
    T_src[:3, 3] = torch.tensor([-0.2, 0.05, 0.0], dtype=dtype)

    def render(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # ray-plane intersection per pixel: world point p(lambda) = C + lambda R^T K^-1 x
        R, t = T[:3, :3], T[:3, 3]
        rays_cam = unproject_depth_map(torch.ones(H, W, dtype=dtype), K)  # z = 1
        rays_world = rays_cam @ R  # R^T r
        C = -(R.T @ t)
        lam = (3.0 - C[2]) / rays_world[..., 2]
        p = C + lam[..., None] * rays_world
        x, y = p[..., 0], p[..., 1]
        rgb = torch.stack(
            [0.5 + 0.3 * torch.sin(3 * x + 1), 0.5 + 0.3 * torch.cos(2 * y), 0.5 + 0.2 * torch.sin(2 * x + 3 * y)]
        )
        return rgb, lam  # lam is the z-depth since the rays have z = 1 in the camera

    image_tgt, depth_tgt = render(T_tgt)
    image_src, _ = render(T_src)
    return {
        "image_tgt": image_tgt,
        "image_src": image_src,
        "depth_tgt": depth_tgt,
        "K": K,
        "T_tgt": T_tgt,
        "T_src": T_src,
    }


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_photometric_near_zero_at_gt_on_analytic_plane(dtype: torch.dtype) -> None:
    v = _plane_views(dtype)
    r, valid = photometric_residuals(
        v["image_tgt"], v["image_src"], v["depth_tgt"], v["K"], v["T_tgt"], v["K"], v["T_src"]
    )
    assert r.shape == valid.shape == (24, 32) and r.dtype == dtype
    assert 0.6 < float(valid.float().mean()) < 1.0  # part of the target leaves the source image
    assert bool((r[~valid] == 0).all())
    # away from invalid pixels (which SSIM's 3x3 window sees) only bilinear interpolation error is left
    inner = -F.max_pool2d(-F.pad(valid[None, None].to(dtype), (1, 1, 1, 1)), 3, 1)[0, 0] > 0
    assert float(inner.float().mean()) > 0.5
    assert float(r[inner].mean()) < 5e-4 and float(r[inner].max()) < 1e-3
    assert float(r[valid].mean()) < 2e-3
    r2, _ = photometric_residuals(
        v["image_tgt"], v["image_src"], v["depth_tgt"] * 0.8, v["K"], v["T_tgt"], v["K"], v["T_src"]
    )
    assert float(r2[inner].mean()) > 10 * float(r[inner].mean())
    depth = v["depth_tgt"].clone()
    depth[3, 4] = 0.0
    _, valid3 = photometric_residuals(v["image_tgt"], v["image_src"], depth, v["K"], v["T_tgt"], v["K"], v["T_src"])
    assert not bool(valid3[3, 4])


def test_photometric_minimum_at_gt_on_rendered_scene(scene: SyntheticScene) -> None:
    b = _batch(scene, torch.float64, n=20)
    args = (b["image_tgt"], b["image_src"], b["depth_tgt"], b["K"], b["T_tgt"], b["K"])
    r, valid = photometric_residuals(*args, b["T_src"])
    assert r.shape == (3, 48, 64)
    gt = float(robust_mean(r, valid, None))
    # the renderer's textures alias at 64 x 48, so GT is not near 0 here, but it is the minimum
    for deg in (-3.0, 3.0):
        r_p, valid_p = photometric_residuals(*args, _rotate(b["T_src"], deg))
        assert float(robust_mean(r_p, valid_p, None)) > gt * 1.08


def test_edge_aware_smoothness() -> None:
    H, W = 16, 20
    image = torch.full((3, H, W), 0.5, dtype=torch.float64)
    flat = torch.full((H, W), 2.0, dtype=torch.float64)
    assert float(edge_aware_smoothness(flat, image)) == 0.0
    step = flat.clone()
    step[:, W // 2 :] = 4.0
    plain = edge_aware_smoothness(step, image)
    assert float(plain) > 0
    torch.testing.assert_close(edge_aware_smoothness(7.0 * step, image), plain)  # scale-free
    edge_image = image.clone()
    edge_image[:, :, W // 2 :] = 1.0  # an image edge where the depth steps: smaller penalty
    assert float(edge_aware_smoothness(step, edge_image)) < float(plain) * 0.7
    # hand value of the x term: one column of |diff| = 2 / mean(3) over H x (W-1) differences
    torch.testing.assert_close(plain, torch.tensor((2.0 / 3.0) * H / (H * (W - 1)), dtype=torch.float64))
    # gradient is orthogonal to the global scale direction (0-homogeneous loss)
    d = (step + torch.rand(H, W, dtype=torch.float64)).requires_grad_(True)
    edge_aware_smoothness(d, image).backward()
    assert abs(float((d.grad * d.detach()).sum())) < 1e-10
    with pytest.raises(ShapeError):
        edge_aware_smoothness(flat, image[:, :8])


def test_baseline_depth_residuals() -> None:
    gen = torch.Generator().manual_seed(0)
    base = 1.0 + torch.rand(2, 10, 12, generator=gen, dtype=torch.float64)
    conf = torch.rand(2, 10, 12, generator=gen, dtype=torch.float64)
    r, valid = baseline_depth_residuals(base.clone(), base, conf)
    assert bool((r == 0).all())
    assert valid.sum(dim=(-2, -1)).tolist() == [60, 60]  # top half of each map
    # the confident set is the top-q confidence of each map
    for k in range(2):
        assert float(conf[k][valid[k]].min()) >= float(conf[k][~valid[k]].max())
    noisy = base * (1.0 + 0.1 * torch.randn(2, 10, 12, generator=gen, dtype=torch.float64))
    r1, v1 = baseline_depth_residuals(noisy, base, conf)
    r2, v2 = baseline_depth_residuals(3.7 * noisy, base, conf)
    assert bool((v1 == v2).all()) and float(r1[v1].mean()) > 0.01
    torch.testing.assert_close(r1, r2)  # scale_align: invariant to a global scale
    r3, _ = baseline_depth_residuals(3.7 * noisy, base, conf, scale_align=False)
    assert float(r3[v1].mean()) > 1.0
    # low-confidence pixels do not matter
    changed = noisy.clone()
    changed[~v1] = 100.0
    torch.testing.assert_close(baseline_depth_residuals(changed, base, conf)[0], r1)
    _r4, v4 = baseline_depth_residuals(noisy, base, conf, q=0.25)
    assert v4.sum(dim=(-2, -1)).tolist() == [30, 30]
    with pytest.raises(ShapeError):
        baseline_depth_residuals(noisy, base[0], conf)


def test_robust_mean() -> None:
    r = torch.tensor([1.0, 3.0, float("inf"), 0.5], dtype=torch.float64, requires_grad=True)
    valid = torch.tensor([True, True, False, True])
    assert float(robust_mean(r.detach(), valid, None)) == pytest.approx(1.5)
    h = robust_mean(r, valid, 2.0)  # 0.5, 2 * (3 - 1) = 4, 0.125
    assert float(h.detach()) == pytest.approx((0.5 + 4.0 + 0.125) / 3)
    h.backward()
    assert r.grad.tolist() == pytest.approx([1 / 3, 2 / 3, 0.0, 0.5 / 3])
    assert math.isnan(float(robust_mean(r, torch.zeros(4, dtype=torch.bool), 1.0)))
    with pytest.raises(ShapeError):
        robust_mean(r, valid[:2], None)


def test_losses_support_batched_per_loss_gradients(scene: SyntheticScene, caplog: pytest.LogCaptureFixture) -> None:
    """Every loss's graph has vmap batching rules, so the batched backward works (GPU default)."""
    torch.manual_seed(0)
    b = _batch(scene, torch.float64, n=50)
    log_scale = torch.zeros(3, 1, 1, dtype=torch.float64, requires_grad=True)
    shift = torch.zeros(3, 3, dtype=torch.float64, requires_grad=True)
    T_tgt = b["T_tgt"].clone()
    T_tgt = torch.cat([T_tgt[:, :3, :3], T_tgt[:, :3, 3:] + shift[..., None] + 0.01], dim=-1)
    depth_src = b["depth_src"] * log_scale.exp() * 1.05
    depth_tgt = b["depth_tgt"] * log_scale.exp() * 1.05
    r_mvc, v_mvc = _mvc(b, depth_src=depth_src, T_tgt=T_tgt)
    r_ec, v_ec = _ec(b, T_tgt=T_tgt)
    r_pc, v_pc = photometric_residuals(b["image_tgt"], b["image_src"], depth_tgt, b["K"], T_tgt, b["K"], b["T_src"])
    r_bdc, v_bdc = baseline_depth_residuals(depth_tgt, b["depth_tgt"], torch.rand_like(depth_tgt))
    losses = {
        "mvc": robust_mean(r_mvc, v_mvc, 1.0),
        "ec": robust_mean(r_ec, v_ec, 1.0),
        "aux": robust_mean(r_pc, v_pc, 0.1)
        + edge_aware_smoothness(depth_tgt, b["image_tgt"])
        + robust_mean(r_bdc, v_bdc, 0.1),
    }
    params = [log_scale, shift]
    with caplog.at_level(logging.WARNING, logger="selfgeom.tta.gd"):
        batched = per_loss_gradients(losses, params, retain_graph=True, batched=True)
    assert not caplog.records
    sequential = per_loss_gradients(losses, params, batched=False)
    for n in losses:
        torch.testing.assert_close(batched[n], sequential[n])
        assert bool(torch.isfinite(batched[n]).all()) and float(batched[n].abs().sum()) > 0
