"""The report's figure helpers: geometry they compute, and PNGs that are valid and reproducible."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from selfgeom.errors import GeometryError, ShapeError
from selfgeom.report.plots import (
    DepthPanel,
    Track,
    align_centres,
    conflict_share,
    plot_depth_errors,
    plot_grad_conflict,
    plot_history,
    plot_so3_bins,
    plot_trajectories,
    relative_depth_error,
    top_down_frame,
)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _poses(centres: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = np.tile(np.eye(4), (len(centres), 1, 1))
    for T, c in zip(out, centres, strict=True):
        R = _rotation(rng)
        T[:3, :3], T[:3, 3] = R, -R @ c
    return out


def test_top_down_frame_is_the_plane_of_the_centres() -> None:
    rng = np.random.default_rng(0)
    flat = np.c_[rng.normal(scale=3.0, size=(20, 2)), np.zeros(20)]
    R = _rotation(rng)
    centres = flat @ R.T + np.array([1.0, -2.0, 0.5])
    origin, axes = top_down_frame(centres)
    assert np.allclose(axes @ axes.T, np.eye(2), atol=1e-12)
    xy = (centres - origin) @ axes.T
    d2 = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    d3 = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    assert np.allclose(d2, d3, atol=1e-9)  # in-plane points keep their distances
    for a in axes:
        assert a[np.argmax(np.abs(a))] > 0
    o1, a1 = top_down_frame(centres[::-1])
    assert np.allclose(a1, axes) and np.allclose(o1, origin)
    origin, axes = top_down_frame(np.full((1, 3), 2.0))
    assert np.allclose(axes, np.eye(3)[:2]) and np.allclose(origin, 2.0)


def test_align_centres_undoes_a_similarity() -> None:
    rng = np.random.default_rng(1)
    gt_c = rng.normal(size=(8, 3))
    gt = _poses(gt_c, rng)
    s, Q, t = 0.3, _rotation(rng), np.array([2.0, 0.0, -1.0])
    pred = gt.copy()
    for T, c in zip(pred, gt_c, strict=True):
        R = T[:3, :3] @ Q.T
        T[:3, :3], T[:3, 3] = R, -R @ (s * Q @ c + t)
    aligned, rmse = align_centres(gt, pred)
    assert np.allclose(aligned, gt_c, atol=1e-9) and rmse < 1e-9
    shifted = pred.copy()
    shifted[0, :3, 3] += 5.0
    _, rmse_out = align_centres(gt, shifted)
    assert rmse_out > 0.1
    with pytest.raises(GeometryError):
        align_centres(gt[:2], pred[:2])
    with pytest.raises(ShapeError):
        align_centres(gt, pred[:3])


def test_relative_depth_error_uses_one_median_scale_per_view() -> None:
    gt = np.full((4, 4), 2.0)
    pred = np.array([[1.0, 1.0], [1.0, 2.0]])  # scale 2 from the medians; one block is twice too far
    err, abs_rel = relative_depth_error(pred, gt)
    expected = np.zeros((4, 4))
    expected[2:, 2:] = 1.0
    assert np.allclose(err, expected) and abs_rel == pytest.approx(0.25)
    valid = np.ones((4, 4), dtype=bool)
    valid[2:, 2:] = False
    err, abs_rel = relative_depth_error(pred, gt, valid)
    assert np.isnan(err[2:, 2:]).all() and abs_rel == pytest.approx(0.0)
    nan_pred = pred.copy()
    nan_pred[0, 0] = np.nan  # counts as 0: a miss, relative error 1
    err, _ = relative_depth_error(nan_pred, gt)
    assert np.allclose(err[:2, :2], 1.0)
    with pytest.raises(GeometryError):
        relative_depth_error(pred, np.zeros((4, 4)))
    with pytest.raises(ShapeError):
        relative_depth_error(pred[None], gt)


def test_conflict_share() -> None:
    share, n = conflict_share(np.array([-1.0, 0.5, np.nan, -0.1]))
    assert n == 3 and share == pytest.approx(2 / 3)
    share, n = conflict_share(np.array([np.nan]))
    assert n == 0 and math.isnan(share)


def _png(path) -> tuple[int, int]:
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


def test_figures_are_valid_and_byte_identical_on_repeat(tmp_path) -> None:
    rng = np.random.default_rng(2)
    it = np.arange(6)
    history = {"iteration": it, "loss_mvc": np.exp(-it), "loss_pc": np.full(6, np.nan), "w_mvc": np.ones(6),
               "lr": np.linspace(1e-4, 1e-6, 6), "skipped": [None, "nan loss", None, None, None, None]}  # fmt: skip
    xy = rng.normal(size=(6, 2))
    err = rng.random((24, 32))
    err[0, 0] = np.nan
    panel = DepthPanel("v0", rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), {"baseline": (err, 0.5)})
    draw = {
        "history": lambda p: plot_history(history, p, best_iteration=3, dpi=40),
        "conflict": lambda p: plot_grad_conflict(np.array([-0.5, 0.2, 0.9]), p, dpi=40),
        "bins": lambda p: plot_so3_bins(xy, np.array([-1, 0, 0, 3, 11, 11]), 12, 15.0, p, dpi=40),
        "traj": lambda p: plot_trajectories([Track("GT", xy, "black"), Track("pred", xy + 0.1, "red")], p, target=0,
                                            dpi=40),
        "depth": lambda p: plot_depth_errors([panel], ["baseline", "adapted"], p, dpi=40),
    }  # fmt: skip
    for name, fn in draw.items():
        a, b = fn(tmp_path / f"{name}-a.png"), fn(tmp_path / f"{name}-b.png")
        assert min(_png(a)) > 50
        assert a.read_bytes() == b.read_bytes(), name


def test_figures_refuse_empty_input(tmp_path) -> None:
    with pytest.raises(ShapeError):
        plot_grad_conflict(np.array([np.nan]), tmp_path / "x.png")
    with pytest.raises(ShapeError):
        plot_history({"loss_mvc": np.ones(3)}, tmp_path / "x.png")
    with pytest.raises(ShapeError):
        plot_depth_errors([], ["baseline"], tmp_path / "x.png")
    with pytest.raises(ShapeError):
        plot_so3_bins(np.zeros((3, 2)), np.zeros(2, dtype=int), 12, 15.0, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_importing_the_report_does_not_import_matplotlib() -> None:
    code = "import sys, selfgeom.report; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
