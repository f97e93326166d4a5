"""Report figures, and the few computations only the figures need.

Each ``plot_*`` function takes plain numpy arrays, writes one PNG atomically and returns its path.
Drawing uses a ``matplotlib.figure.Figure`` on its own Agg canvas (``FigureCanvasAgg``): no pyplot,
no global backend switch, nothing at import. Files are byte-identical for identical inputs:
matplotlib's ``default`` style (a user's matplotlibrc is ignored), a fixed DPI and no
``Software`` entry in the PNG metadata.

Helpers (numpy in, numpy out):

- :func:`align_centres`: camera centres of a prediction after the evaluation's Sim(3) onto a
  reference (RANSAC-Umeyama seeded as DA3 with 3+ views, plain Umeyama otherwise).
- :func:`top_down_frame`: the plane of the two largest principal axes of the reference centres.
- :func:`relative_depth_error`: ``|s D - D_gt| / D_gt`` with one median scale per view, the rule of
  :func:`selfgeom.eval.depth.median_scaled_depth_metrics` (prediction resized to the GT size as
  for evaluation).
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from selfgeom.errors import GeometryError, ShapeError
from selfgeom.schemas.artifacts import atomic_write_bytes

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

logger = logging.getLogger(__name__)

__all__ = [
    "LOSS_TERMS",
    "DepthPanel",
    "Track",
    "align_centres",
    "conflict_share",
    "plot_depth_errors",
    "plot_grad_conflict",
    "plot_history",
    "plot_so3_bins",
    "plot_trajectories",
    "relative_depth_error",
    "top_down_frame",
]

LOSS_TERMS: tuple[str, ...] = ("mvc", "ec", "pc", "eds", "bdc")
"""Loss names of the adapt history (columns ``loss_<k>``, ``w_<k>``)."""

_COLOURS = {"mvc": "tab:blue", "ec": "tab:orange", "pc": "tab:green", "eds": "tab:purple", "bdc": "tab:brown"}
_RC = {"font.size": 8.0, "axes.titlesize": 9.0, "legend.fontsize": 7.0, "figure.facecolor": "white"}
_THUMB_SIDE = 480


# --------------------------------------------------------------------------------------------
# Figure plumbing
# --------------------------------------------------------------------------------------------


@contextmanager
def _style() -> Iterator[None]:
    """matplotlib's default style plus our font sizes, for drawing and saving alike."""
    import matplotlib
    import matplotlib.style

    with matplotlib.style.context("default"), matplotlib.rc_context(_RC):
        yield


def _figure(width_in: float, height_in: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path, dpi: int) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _no_data(ax: Axes, text: str = "no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def _positive(values: np.ndarray) -> np.ndarray:
    """float64 copy with non-finite and non-positive entries NaN (for log axes)."""
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(v) & (v > 0), v, np.nan)


def _mark_best(ax: Axes, best_iteration: int | None) -> None:
    if best_iteration is not None:
        ax.axvline(best_iteration, color="crimson", ls="--", lw=1.0, label=f"best (iteration {best_iteration})")


# --------------------------------------------------------------------------------------------
# Adaptation history
# --------------------------------------------------------------------------------------------


def plot_history(
    history: Mapping[str, Any], path: str | Path, *, best_iteration: int | None = None, dpi: int = 100
) -> Path:
    """Four panels over iterations: loss terms (log), raw residuals + selection metric (log),
    DWA weights, learning rate (log); the best iteration is a dashed line in each.

    Args:
        history: columns of the adapt history table by name (``iteration`` required; any of
            ``loss_<k>``, ``w_<k>``, ``raw_mvc_px``, ``raw_ec_px``, ``metric``, ``lr``, ``skipped``).
            A column that is absent or all NaN is left out of its panel.
    """
    if "iteration" not in history:
        raise ShapeError("plot_history needs an 'iteration' column")
    from matplotlib.ticker import MaxNLocator

    it = np.asarray(history["iteration"], dtype=np.int64)
    skipped = np.array([s is not None for s in history.get("skipped", [None] * len(it))], dtype=bool)
    with _style():
        fig = _figure(8.0, 6.0)
        axes = fig.subplots(2, 2, sharex=True)
        panels: list[tuple[Axes, str, list[tuple[str, str, str]], bool]] = [
            (axes[0, 0], "Loss terms fed to the optimiser", [(f"loss_{k}", k.upper(), _COLOURS[k]) for k in LOSS_TERMS], True),
            (
                axes[0, 1],
                "Raw residuals (px) and metric sqrt(L_ec L_mvc)",
                [("raw_mvc_px", "MVC px", _COLOURS["mvc"]), ("raw_ec_px", "EC px", _COLOURS["ec"]), ("metric", "metric", "black")],
                True,
            ),
            (axes[1, 0], "DWA weights", [(f"w_{k}", k.upper(), _COLOURS[k]) for k in LOSS_TERMS], False),
            (axes[1, 1], "Learning rate", [("lr", "lr", "black")], True),
        ]  # fmt: skip
        for ax, title, series, log in panels:
            drawn = 0
            for column, label, colour in series:
                if column not in history:
                    continue
                values = _positive(history[column]) if log else np.asarray(history[column], dtype=np.float64)
                if not np.isfinite(values).any():
                    continue
                ax.plot(it, values, color=colour, lw=1.2, marker="." if len(it) <= 60 else None, label=label)
                drawn += 1
            ax.set_title(title)
            if drawn == 0:
                _no_data(ax)
                continue
            if log:
                ax.set_yscale("log")
            _mark_best(ax, best_iteration)
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best")
        if skipped.any():
            ax0 = axes[0, 0]
            ax0.plot(it[skipped], np.zeros(int(skipped.sum())), "x", color="0.3",
                     transform=ax0.get_xaxis_transform(), clip_on=False, label="skipped step")  # fmt: skip
            ax0.legend(loc="best")
        for ax in axes[1]:
            ax.set_xlabel("iteration")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        return _save(fig, path, dpi)


def conflict_share(grad_cos: np.ndarray) -> tuple[float, int]:
    """Share of finite ``grad_cos`` below 0 (obtuse angle: gradient conflict) and their count."""
    c = np.asarray(grad_cos, dtype=np.float64)
    c = c[np.isfinite(c)]
    if len(c) == 0:
        return math.nan, 0
    return float(np.mean(c < 0)), len(c)


def plot_grad_conflict(grad_cos: np.ndarray, path: str | Path, *, bin_deg: float = 10.0, dpi: int = 100) -> Path:
    """Polar histogram of the angle between grad MVC and grad EC (the paper's GD figure (b)):
    obtuse bins (conflict) red, acute bins grey.

    Raises:
        ShapeError: no finite cosine.
    """
    c = np.asarray(grad_cos, dtype=np.float64)
    c = c[np.isfinite(c)]
    if len(c) == 0:
        raise ShapeError("plot_grad_conflict needs at least one finite grad_cos")
    angles_deg = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    edges = np.arange(0.0, 180.0 + bin_deg / 2, bin_deg)
    counts, _ = np.histogram(angles_deg, bins=edges)
    centres = (edges[:-1] + edges[1:]) / 2
    share, n = conflict_share(c)
    from matplotlib.ticker import MaxNLocator

    with _style():
        fig = _figure(5.0, 3.0)
        ax = fig.add_subplot(projection="polar")
        colours = ["tab:red" if m > 90.0 else "0.6" for m in centres]
        ax.bar(np.radians(centres), counts, width=np.radians(bin_deg), color=colours, edgecolor="white", lw=0.5)
        ax.set_thetamin(0)
        ax.set_thetamax(180)
        ax.yaxis.set_major_locator(MaxNLocator(nbins=4, integer=True))
        ax.set_title(f"angle(grad L_ec, grad L_mvc): obtuse in {share:.1%} of {n} iterations")
        return _save(fig, path, dpi)


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


def _centres(cam_from_world: np.ndarray) -> np.ndarray:
    T = np.asarray(cam_from_world, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] not in ((4, 4), (3, 4)):
        raise ShapeError(f"cam_from_world must be (N, 4, 4) or (N, 3, 4), got {T.shape}")
    R, t = T[:, :3, :3], T[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def align_centres(reference_cam_from_world: np.ndarray, cam_from_world: np.ndarray) -> tuple[np.ndarray, float]:
    """Camera centres ``(N, 3)`` of ``cam_from_world`` Sim(3)-aligned onto the reference's, and the
    RMSE of the aligned centres to the reference centres (reference units).

    Both are ``(N, 4, 4)`` over the same views. With 3+ views the fit is the evaluation's
    (:func:`selfgeom.geometry.sim3.align_poses_umeyama`, RANSAC, seed 42), else plain Umeyama.

    Raises:
        GeometryError: degenerate centres (e.g. two views, or all collinear).
    """
    import torch

    from selfgeom.geometry.sim3 import align_poses_umeyama

    ref = torch.as_tensor(np.asarray(reference_cam_from_world, dtype=np.float64))
    pred = torch.as_tensor(np.asarray(cam_from_world, dtype=np.float64))
    if ref.shape != pred.shape:
        raise ShapeError(f"reference {tuple(ref.shape)} and prediction {tuple(pred.shape)} must match")
    aligned, _, _, _ = align_poses_umeyama(ref, pred, ransac=ref.shape[0] >= 3, random_state=42)
    centres = _centres(aligned.numpy())
    rmse = float(np.sqrt(np.mean(np.sum((centres - _centres(ref.numpy())) ** 2, axis=-1))))
    return centres, rmse


def top_down_frame(reference_centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``origin (3,)`` and ``axes (2, 3)`` of the plane spanned by the two principal axes of the
    reference centres ``(N, 3)``; project with ``(p - origin) @ axes.T``.

    Each axis is signed so that its largest-magnitude component is positive (deterministic).
    Fewer than 2 finite centres give the world x/y plane through their mean.
    """
    c = np.asarray(reference_centres, dtype=np.float64)
    c = c[np.isfinite(c).all(axis=-1)]
    if len(c) == 0:
        return np.zeros(3), np.eye(3)[:2]
    origin = c.mean(axis=0)
    if len(c) < 2:
        return origin, np.eye(3)[:2]
    _, _, vh = np.linalg.svd(c - origin, full_matrices=True)
    axes = vh[:2].copy()
    for a in axes:
        if a[np.argmax(np.abs(a))] < 0:
            a *= -1.0
    return origin, axes


@dataclasses.dataclass(frozen=True)
class Track:
    """One camera trajectory in the top-down plane: ``xy (N, 2)``, NaN rows for views it lacks."""

    label: str
    xy: np.ndarray
    colour: str
    marker: str = "o"
    linestyle: str = "-"


def plot_trajectories(
    tracks: Sequence[Track],
    path: str | Path,
    *,
    target: int | None = None,
    title: str = "Camera centres, top-down",
    dpi: int = 100,
) -> Path:
    """Overlay of trajectories in the top-down plane (equal axes). The first track is the
    reference; ``target`` marks that view of it with a yellow star."""
    with _style():
        fig = _figure(5.5, 4.5)
        ax = fig.add_subplot()
        for k, tr in enumerate(tracks):
            xy = np.asarray(tr.xy, dtype=np.float64)
            ok = np.isfinite(xy).all(axis=-1)
            ax.plot(xy[ok, 0], xy[ok, 1], color=tr.colour, lw=2.4 if k == 0 else 1.0, marker=tr.marker,
                    ls=tr.linestyle, ms=5.0 if k == 0 else 3.5, alpha=0.55 if k == 0 else 1.0,
                    label=f"{tr.label} ({int(ok.sum())} views)", zorder=1 + k)  # fmt: skip
        if target is not None and tracks:
            xy = np.asarray(tracks[0].xy, dtype=np.float64)
            if 0 <= target < len(xy) and np.isfinite(xy[target]).all():
                ax.plot(*xy[target], marker="*", ms=14, color="gold", mec="black", mew=0.6, ls="none",
                        label=f"target view {target}", zorder=len(tracks) + 1)  # fmt: skip
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("principal axis 1")
        ax.set_ylabel("principal axis 2")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
        return _save(fig, path, dpi)


def plot_so3_bins(
    xy: np.ndarray,
    bins: np.ndarray,
    n_bins: int,
    bin_width_deg: float,
    path: str | Path,
    *,
    dpi: int = 100,
) -> Path:
    """The paper's FAN figure: left, the top-down trajectory coloured by each view's SO(3) bin
    w.r.t. the target (``bins == -1``, a yellow star); right, the source-view count per bin.

    Args:
        xy: ``(N, 2)`` top-down camera centres.
        bins: ``(N,)`` int bin per view in ``[0, n_bins)``, ``-1`` for the target.
    """
    from matplotlib import colormaps
    from matplotlib.colors import BoundaryNorm
    from matplotlib.ticker import MaxNLocator

    xy = np.asarray(xy, dtype=np.float64)
    bins = np.asarray(bins, dtype=np.int64)
    if xy.shape != (len(bins), 2):
        raise ShapeError(f"xy must be (N, 2) with N = len(bins) = {len(bins)}, got {xy.shape}")
    counts = np.bincount(bins[bins >= 0], minlength=n_bins)[:n_bins]
    cmap = colormaps["viridis"].resampled(max(n_bins, 1))
    norm = BoundaryNorm(np.arange(-0.5, n_bins + 0.5), cmap.N)
    with _style():
        fig = _figure(9.0, 3.6)
        ax_traj, ax_hist = fig.subplots(1, 2, width_ratios=[1.0, 1.3])
        src = bins >= 0
        ax_traj.plot(xy[:, 0], xy[:, 1], color="0.75", lw=0.8, zorder=1)
        sc = ax_traj.scatter(xy[src, 0], xy[src, 1], c=bins[src], cmap=cmap, norm=norm, s=22, zorder=2)
        ax_traj.plot(xy[~src, 0], xy[~src, 1], marker="*", ms=14, color="gold", mec="black", mew=0.6, ls="none",
                     label="target", zorder=3)  # fmt: skip
        fig.colorbar(sc, ax=ax_traj, label="SO(3) bin", ticks=range(n_bins))
        ax_traj.set_aspect("equal", adjustable="datalim")
        ax_traj.set_title("Views coloured by SO(3) bin to the target")
        ax_traj.legend(loc="best")
        ax_hist.bar(np.arange(n_bins), counts, color=[cmap(norm(b)) for b in range(n_bins)], edgecolor="0.3", lw=0.5)
        labels = [f"{b * bin_width_deg:g}-{min((b + 1) * bin_width_deg, 180.0):g}" for b in range(n_bins)]
        ax_hist.set_xticks(np.arange(n_bins), labels, rotation=45, ha="right")
        ax_hist.set_xlabel("angle to the target (deg)")
        ax_hist.set_ylabel("source views")
        ax_hist.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax_hist.set_title(f"Source views per {bin_width_deg:g} deg bin ({int((counts > 0).sum())} active)")
        return _save(fig, path, dpi)


# --------------------------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------------------------


def relative_depth_error(
    pred_depth: np.ndarray, gt_depth: np.ndarray, gt_valid: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """Per-pixel ``|s D - D_gt| / D_gt`` at the GT resolution (NaN where GT is invalid) and its
    mean (the view's median-scaled AbsRel).

    Args:
        pred_depth: ``(h, w)`` model-resolution depth (resized by NEAREST, as for evaluation;
            non-finite values count as 0, i.e. a miss).
        gt_depth: ``(H, W)`` metres; ``gt_valid``: ``(H, W)`` bool or None.

    ``s = median(D_gt) / median(D)`` over the valid pixels (0 if the median prediction is <= 0).

    Raises:
        GeometryError: no valid GT pixel.
    """
    from selfgeom.eval.depth import valid_depth_mask
    from selfgeom.eval.recon import resize_depth

    pred = np.asarray(pred_depth, dtype=np.float32)
    gt = np.asarray(gt_depth, dtype=np.float64)
    if pred.ndim != 2 or gt.ndim != 2:
        raise ShapeError(f"pred_depth and gt_depth must be 2-D, got {pred.shape} and {gt.shape}")
    resized = resize_depth(pred[None], gt.shape)[0].astype(np.float64)
    resized = np.where(np.isfinite(resized), resized, 0.0)
    valid = valid_depth_mask(gt[None], None if gt_valid is None else np.asarray(gt_valid, dtype=bool)[None])[0]
    if not valid.any():
        raise GeometryError("relative depth error needs at least one valid GT pixel, found none")
    med = float(np.median(resized[valid]))
    s = float(np.median(gt[valid])) / med if med > 0 else 0.0
    err = np.full(gt.shape, np.nan)
    err[valid] = np.abs(s * resized[valid] - gt[valid]) / gt[valid]
    return err, float(np.mean(err[valid]))


@dataclasses.dataclass(frozen=True)
class DepthPanel:
    """One row of the depth figure: the view's image and, per method, ``(error map, AbsRel)``."""

    view: str
    image: np.ndarray
    errors: Mapping[str, tuple[np.ndarray, float]]


def _thumb(a: np.ndarray) -> np.ndarray:
    """Stride-subsampled copy whose longer side is at most ``_THUMB_SIDE`` (for display only)."""
    step = max(1, math.ceil(max(a.shape[:2]) / _THUMB_SIDE))
    return a[::step, ::step]


def plot_depth_errors(
    panels: Sequence[DepthPanel], methods: Sequence[str], path: str | Path, *, vmax: float = 0.3, dpi: int = 100
) -> Path:
    """Rows of views: image, then one relative-error map per method on a shared colour scale
    ``[0, vmax]`` (larger errors saturate; invalid GT pixels grey)."""
    from matplotlib import colormaps

    if not panels:
        raise ShapeError("plot_depth_errors needs at least one view")
    cmap = colormaps["magma"].with_extremes(bad="0.85")
    ncols = 1 + len(methods)
    with _style():
        fig = _figure(2.6 * ncols + 0.8, 2.1 * len(panels) + 0.3)
        axes = np.atleast_2d(fig.subplots(len(panels), ncols, squeeze=False))
        im: Any = None
        for row, panel in zip(axes, panels, strict=True):
            row[0].imshow(_thumb(np.asarray(panel.image)), interpolation="nearest")
            row[0].set_title(panel.view)
            for ax, method in zip(row[1:], methods, strict=True):
                if method not in panel.errors:
                    _no_data(ax, f"no {method} depth")
                    ax.set_title(method)
                else:
                    err, abs_rel = panel.errors[method]
                    im = ax.imshow(_thumb(np.asarray(err)), cmap=cmap, vmin=0.0, vmax=vmax, interpolation="nearest")
                    ax.set_title(f"{method}: AbsRel {abs_rel:.3f}")
            for ax in row:
                ax.set_xticks([])
                ax.set_yticks([])
        if im is not None:
            fig.colorbar(im, ax=axes, label="|s D - D_gt| / D_gt (median-scaled)", extend="max", shrink=0.8)
        return _save(fig, path, dpi)
