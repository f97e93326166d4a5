"""Pseudo-Correspondence Filtering: EC then MVC, robust thresholds, batched and per-match cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.geometry.epipolar import epipolar_lines, fundamental_from_poses, reproject_pixels
from selfgeom.matching.filtering import (
    FilterConfig,
    ThresholdRule,
    ec_residuals,
    filter_matches,
    mvc_residuals,
    robust_threshold,
    sample_depth,
    threshold_filter,
)
from selfgeom.matching.quality import filter_quality

from .scenes import BoxRoom, intrinsics, orbit_cameras, t64

HW = (120, 160)


def _matches(n: int, outlier_frac: float, seed: int, *, epipolar_outliers: bool = False, noise_px: float = 0.3):
    """Matches from view j (source, GT depth) to view i (target) with exact cameras.

    Returns a dict of double tensors and the GT ``inlier`` mask. Outliers are random pixels of
    view i, or (``epipolar_outliers``) true pixels slid 8-30 px along their epipolar line, which
    the EC filter cannot see.
    """
    rng = np.random.default_rng(seed)
    K = intrinsics(HW, 130.0)
    T = orbit_cameras(16, seed=4)
    i, j = 1, 0
    room = BoxRoom(seed=4)
    depth_j = t64(room.depth(K, T[j], HW))
    Kt, Ti, Tj = t64(K), t64(T[i]), t64(T[j])
    uv_j = torch.from_numpy(np.stack([rng.uniform(0, HW[1] - 1, 20 * n), rng.uniform(0, HW[0] - 1, 20 * n)], 1))
    d = sample_depth(depth_j, uv_j, mode="bilinear")
    uv_i, z = reproject_pixels(uv_j, d, Kt, Tj, Kt, Ti)
    ok = (z > 0) & (uv_i[:, 0] >= 0) & (uv_i[:, 0] <= HW[1] - 1) & (uv_i[:, 1] >= 0) & (uv_i[:, 1] <= HW[0] - 1)
    sel = torch.nonzero(ok).squeeze(1)[:n]
    assert sel.numel() == n
    uv_j, uv_i, d = uv_j[sel], uv_i[sel], d[sel]
    uv_i = uv_i + torch.from_numpy(rng.normal(0, noise_px, uv_i.shape))
    inlier = torch.from_numpy(rng.uniform(size=n) >= outlier_frac)
    out = ~inlier
    F = fundamental_from_poses(Kt, Ti, Kt, Tj)
    if epipolar_outliers:
        line = epipolar_lines(F, uv_j[out])  # (a, b, c) in image i
        direction = torch.stack([line[:, 1], -line[:, 0]], 1)
        direction = direction / direction.norm(dim=1, keepdim=True)
        shift = torch.from_numpy(rng.uniform(8, 30, int(out.sum())) * rng.choice([-1, 1], int(out.sum())))
        uv_i[out] = uv_i[out] + shift[:, None] * direction
    else:
        rand = torch.from_numpy(np.stack([rng.uniform(0, HW[1] - 1, n), rng.uniform(0, HW[0] - 1, n)], 1))
        far = (rand - uv_i).norm(dim=1) > 8
        inlier = inlier | ~far  # a random pixel within 8 px of the truth is not an outlier
        uv_i = torch.where((~inlier)[:, None], rand, uv_i)
    return {"uv_i": uv_i, "uv_j": uv_j, "depth_j": d, "K": Kt, "T_i": Ti, "T_j": Tj, "F": F}, inlier


def _run(data, cfg, valid=None):
    return filter_matches(
        data["uv_i"],
        data["uv_j"],
        F_ij=data["F"],
        depth_j_at_uv=data["depth_j"],
        K_i=data["K"],
        cam_from_world_i=data["T_i"],
        K_j=data["K"],
        cam_from_world_j=data["T_j"],
        config=cfg,
        valid=valid,
    )


def test_exact_cameras_with_20pct_outliers_keep_inliers_drop_outliers():
    data, inlier = _matches(600, 0.2, seed=0)
    assert 0.15 < (~inlier).float().mean() < 0.25
    res = _run(data, FilterConfig())
    q = filter_quality(inlier, res.keep)
    assert q["precision"] >= 0.99
    assert q["recall"] >= 0.95
    assert res.ec is not None and res.mvc is not None
    assert res.ec.threshold_px.shape == () and res.ec.threshold_px >= 1.0
    assert torch.all(res.keep <= res.ec.keep)  # MVC only removes EC survivors


def test_mvc_removes_what_ec_cannot():
    data, inlier = _matches(600, 0.2, seed=1, epipolar_outliers=True)
    ec_only = filter_quality(inlier, _run(data, FilterConfig.preset("ec")).keep)
    both = filter_quality(inlier, _run(data, FilterConfig()).keep)
    raw = filter_quality(inlier, _run(data, FilterConfig.preset("raw")).keep)
    assert raw["recall"] == 1.0 and raw["precision"] == pytest.approx(inlier.double().mean().item())
    assert ec_only["precision"] < 0.9  # outliers on their epipolar line pass the EC filter
    assert both["precision"] >= 0.99 and both["recall"] >= 0.95


def test_residuals_are_zero_at_gt_and_invalid_depth_is_inf():
    data, _ = _matches(50, 0.0, seed=2, noise_px=0.0)
    ec = ec_residuals(data["uv_i"], data["uv_j"], data["F"])
    assert ec.max() < 1e-6
    depth = data["depth_j"].clone()
    depth[:3] = torch.tensor([0.0, -1.0, float("nan")], dtype=torch.float64)
    r = mvc_residuals(data["uv_j"], data["uv_i"], depth, data["K"], data["T_j"], data["K"], data["T_i"])
    assert torch.isinf(r[:3]).all() and r[3:].max() < 1e-6
    res = threshold_filter(r, ThresholdRule())
    assert not res.keep[:3].any() and res.keep[3:].all()


def test_batched_rows_and_per_match_cameras_agree():
    a, _ = _matches(200, 0.2, seed=3)
    b, _ = _matches(200, 0.3, seed=4)
    cfg = FilterConfig()
    stacked = {k: torch.stack([a[k], b[k]]) for k in a}
    res = _run(stacked, cfg)
    assert res.keep.shape == (2, 200) and res.ec.threshold_px.shape == (2,)
    for row, data in enumerate((a, b)):
        single = _run(data, cfg)
        assert torch.equal(res.keep[row], single.keep)
    # one flat list of both pairs with one camera set per match: a single scene-wide threshold
    flat = {k: torch.cat([a[k], b[k]]) for k in ("uv_i", "uv_j", "depth_j")}
    for k in ("K", "T_i", "T_j", "F"):
        flat[k] = torch.cat([a[k].expand(200, *a[k].shape), b[k].expand(200, *b[k].shape)])
    res_flat = _run(flat, cfg)
    assert res_flat.keep.shape == (400,) and res_flat.ec.threshold_px.shape == ()
    ec_ref = torch.cat([ec_residuals(a["uv_i"], a["uv_j"], a["F"]), ec_residuals(b["uv_i"], b["uv_j"], b["F"])])
    torch.testing.assert_close(res_flat.ec.residual_px, ec_ref)


def test_float32_and_valid_mask():
    data, inlier = _matches(300, 0.2, seed=5)
    d32 = {k: v.float() for k, v in data.items()}
    res = _run(d32, FilterConfig())
    assert res.keep.dtype == torch.bool and filter_quality(inlier, res.keep)["precision"] >= 0.99
    valid = torch.ones(300, dtype=torch.bool)
    valid[:100] = False
    res_v = _run(d32, FilterConfig(), valid=valid)
    assert not res_v.keep[:100].any()


def test_threshold_rules():
    r = torch.tensor([[1.0, 2.0, 3.0, 4.0, 100.0], [5.0, 5.0, 5.0, 5.0, 5.0]])
    valid = torch.ones_like(r, dtype=torch.bool)
    t = robust_threshold(r, valid, ThresholdRule(rule="mad", k=2.0, min_px=0.0))
    torch.testing.assert_close(t, torch.tensor([3.0 + 2.0 * 1.4826 * 1.0, 5.0]))
    t = robust_threshold(r, valid, ThresholdRule(rule="mad", k=2.0, min_px=6.0, max_px=7.0))
    torch.testing.assert_close(t, torch.tensor([6.0, 6.0]))
    t = robust_threshold(r, valid, ThresholdRule(rule="percentile", percentile=50.0, min_px=0.0))
    torch.testing.assert_close(t, torch.tensor([3.0, 5.0]))
    t = robust_threshold(r, valid, ThresholdRule(rule="fixed_px", fixed_px=2.5))
    torch.testing.assert_close(t, torch.tensor([2.5, 2.5]))
    # invalid or non-finite entries do not enter the statistics; an empty row falls back to min_px
    valid[0, 4] = False
    r[1] = float("inf")
    t = robust_threshold(r, valid, ThresholdRule(rule="mad", k=1.0, min_px=0.5))
    torch.testing.assert_close(t, torch.tensor([2.0 + 1.4826, 0.5]))  # lower median of 1..4 is 2
    with pytest.raises(ConfigError):
        ThresholdRule(rule="mad", k=-1.0)
    with pytest.raises(ConfigError):
        ThresholdRule(min_px=3.0, max_px=1.0)
    assert FilterConfig.from_json(FilterConfig(ec=ThresholdRule(rule="fixed_px")).to_json()).ec.rule == "fixed_px"


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 50.0), min_size=3, max_size=40), st.floats(0.5, 5.0))
def test_mad_threshold_keeps_at_least_half(values, k):
    r = torch.tensor(values, dtype=torch.float64)
    t = robust_threshold(r, torch.ones_like(r, dtype=torch.bool), ThresholdRule(rule="mad", k=k, min_px=0.0))
    assert (r <= t).double().mean() >= 0.5 and t >= r.median()


def test_sample_depth_centres_bilinear_and_outside():
    depth = torch.arange(12.0).reshape(3, 4)
    uv = torch.tensor([[0.0, 0.0], [3.0, 2.0], [0.5, 0.0], [1.0, 0.5], [-0.4, 0.0], [-0.6, 0.0], [3.0, 2.6]])
    out = sample_depth(depth, uv)
    torch.testing.assert_close(out[:5], torch.tensor([0.0, 11.0, 0.5, 3.0, 0.0]))
    assert torch.isnan(out[5:]).all()
    assert sample_depth(depth, torch.tensor([[1.4, 0.6]]), mode="nearest").item() == 5.0
    batched = sample_depth(torch.stack([depth, 2 * depth]), uv[None, :2].expand(2, 2, 2))
    torch.testing.assert_close(batched, torch.tensor([[0.0, 11.0], [0.0, 22.0]]))


def test_shape_errors():
    data, _ = _matches(20, 0.0, seed=6)
    with pytest.raises(ShapeError):
        ec_residuals(data["uv_i"][:, :1], data["uv_j"], data["F"])
    with pytest.raises(ShapeError):
        mvc_residuals(data["uv_j"], data["uv_i"][:10], data["depth_j"], data["K"], data["T_j"], data["K"], data["T_i"])


def test_group_thresholds_equal_per_row_thresholds():
    a, _ = _matches(200, 0.2, seed=7)
    b, _ = _matches(150, 0.1, seed=8)
    b = {**b, "uv_i": b["uv_i"] + 0.7}  # another residual level, so one pooled threshold would differ
    cfg = FilterConfig()
    flat = {k: torch.cat([a[k], b[k]]) for k in ("uv_i", "uv_j", "depth_j")}
    for k in ("K", "T_i", "T_j", "F"):
        flat[k] = torch.cat([a[k].expand(200, *a[k].shape), b[k].expand(150, *b[k].shape)])
    group = torch.cat([torch.full((200,), 1), torch.full((150,), 0)])  # ids need not follow the order
    res = filter_matches(
        flat["uv_i"], flat["uv_j"], F_ij=flat["F"], depth_j_at_uv=flat["depth_j"], K_i=flat["K"],
        cam_from_world_i=flat["T_i"], K_j=flat["K"], cam_from_world_j=flat["T_j"], config=cfg, group=group,
    )  # fmt: skip
    ra, rb = _run(a, cfg), _run(b, cfg)
    assert torch.equal(res.keep, torch.cat([ra.keep, rb.keep]))
    torch.testing.assert_close(res.ec.threshold_px, torch.stack([rb.ec.threshold_px, ra.ec.threshold_px]))
    torch.testing.assert_close(res.mvc.threshold_px, torch.stack([rb.mvc.threshold_px, ra.mvc.threshold_px]))
    pooled = _run(flat, cfg)
    assert not torch.allclose(pooled.ec.threshold_px, res.ec.threshold_px[0])
    with pytest.raises(ShapeError):
        robust_threshold(torch.zeros(2, 3), torch.ones(2, 3, dtype=torch.bool), ThresholdRule(), torch.zeros(3).long())


def test_sample_depth_with_no_pixels_returns_an_empty_result() -> None:
    import torch

    from selfgeom.matching.filtering import sample_depth

    depth = torch.ones(2, 4, 5)
    out = sample_depth(depth, torch.zeros(2, 0, 2))
    assert out.shape == (2, 0)
