"""A COLMAP model (pycolmap 4.x) from per-view predictions and multi-view feature tracks.

Cameras: one ``PINHOLE`` camera per view (camera id = image id = view index + 1) at the ORIGINAL
image size; the predicted ``K`` (model-input pixels) is rescaled with the centre-origin rule of
:func:`selfgeom.geometry.camera.scale_intrinsics` and COLMAP's principal point is ``c + 0.5``
(skew, which COLMAP cannot hold, is dropped). Images: ``cam_from_world`` as a trivial frame;
``points2D`` are all keypoints of the view, ``+ 0.5`` (COLMAP's first pixel centre is (0.5, 0.5)).

3D points, one per track (:mod:`selfgeom.export.tracks`), from the predicted depth:

1. every observation with a finite, positive depth (bilinear at the keypoint, model resolution)
   is back-projected to a world point;
2. the point is the coordinate-wise median of those world points;
3. observations that reproject farther than ``max_reproj_px`` (original pixels) from their
   keypoint are dropped, and the median is taken again over the remaining observations;
4. observations are checked once more against the final point (error and positive depth); the
   track is kept if at least ``min_track_length`` observations pass.

Colour: the mean RGB of the kept observations' nearest original-image pixels.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap
import torch

from selfgeom.datasets.colmap import COLMAP_PIXEL_OFFSET
from selfgeom.errors import BadInputError, GeometryError, ShapeError
from selfgeom.export.tracks import Tracks
from selfgeom.geometry.camera import (
    invert_pose,
    project_points,
    scale_intrinsics,
    to_homogeneous_pose,
    transform_points,
    unproject_pixels,
)
from selfgeom.matching.filtering import sample_depth

logger = logging.getLogger(__name__)

__all__ = [
    "BundleAdjustmentStats",
    "ExportedModel",
    "build_reconstruction",
    "mean_reprojection_error",
    "run_bundle_adjustment",
    "write_model",
]

@dataclasses.dataclass(frozen=True)
class ExportedModel:
    """The model and what was dropped while building it (counts of tracks and observations)."""

    reconstruction: pycolmap.Reconstruction
    num_tracks_in: int
    num_tracks_dropped: int
    num_observations_dropped: int


@dataclasses.dataclass(frozen=True)
class BundleAdjustmentStats:
    """Mean reprojection error (original px) before/after, Ceres costs and termination."""

    mean_reproj_px_before: float
    mean_reproj_px_after: float
    initial_cost: float
    final_cost: float
    num_iterations: int
    termination: str
    usable: bool
    num_observations_filtered: int
    """Observations removed after BA (reprojection over the threshold, or behind the camera)."""
    num_points_after: int
    """3D points left after that filtering."""


def _as_hw_list(image_hw: tuple[int, int] | Sequence[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    if len(image_hw) == 2 and all(isinstance(x, (int, np.integer)) for x in image_hw):
        return [(int(image_hw[0]), int(image_hw[1]))] * n  # type: ignore[index]
    hws = [(int(h), int(w)) for h, w in image_hw]  # type: ignore[misc]
    if len(hws) != n:
        raise ShapeError(f"image_hw lists {len(hws)} sizes for {n} views")
    return hws


def _observation_points(
    tracks: Tracks,
    keypoints_px: Sequence[np.ndarray],
    K_model: torch.Tensor,
    cam_from_world: torch.Tensor,
    depth: torch.Tensor,
    scale_xy: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoint pixels ``(M, 2)`` (original) and back-projected world points ``(M, 3)`` of every
    observation (NaN where the depth at the keypoint is not finite and positive)."""
    sizes = np.array([len(k) for k in keypoints_px], dtype=np.int64)
    base = np.concatenate([[0], np.cumsum(sizes)])
    all_kp = np.concatenate([np.asarray(k, np.float64).reshape(-1, 2) for k in keypoints_px])
    uv = torch.as_tensor(all_kp[base[tracks.view] + tracks.keypoint])
    view = torch.as_tensor(tracks.view.astype(np.int64))
    uv_model = (uv + 0.5) / scale_xy[view] - 0.5
    world = torch.full((len(view), 3), float("nan"), dtype=torch.float64)
    world_from_cam = invert_pose(cam_from_world)
    for v in torch.unique(view).tolist():
        sel = view == v
        d = sample_depth(depth[v], uv_model[sel].to(depth.dtype)).to(torch.float64)
        ok = torch.isfinite(d) & (d > 0)
        p_cam = unproject_pixels(uv_model[sel][ok], d[ok], K_model[v])
        rows = torch.nonzero(sel).flatten()[ok]
        world[rows] = transform_points(world_from_cam[v], p_cam)
    return uv, world


def _reprojection_px(
    X: torch.Tensor, view: torch.Tensor, uv: torch.Tensor, K_orig: torch.Tensor, cam_from_world: torch.Tensor
) -> torch.Tensor:
    """Error (original px) of points ``X (M, 3)`` seen at ``uv (M, 2)`` in ``view (M,)``; inf
    behind the camera or for a NaN point."""
    p_cam = transform_points(cam_from_world[view], X[:, None, :])
    proj, z = project_points(p_cam, K_orig[view])
    err = torch.linalg.norm(proj[:, 0] - uv, dim=-1)
    return torch.where((z[:, 0] > 0) & torch.isfinite(err), err, torch.full_like(err, float("inf")))


def _segment_median(world: torch.Tensor, track_of: torch.Tensor, mask: torch.Tensor, n_tracks: int) -> torch.Tensor:
    """Coordinate-wise median (lower median, torch's rule) of the masked world points of each track."""
    out = torch.full((n_tracks, 3), float("nan"), dtype=world.dtype)
    valid = mask & torch.isfinite(world).all(-1)
    idx = torch.nonzero(valid).flatten()
    if len(idx) == 0:
        return out
    tr = track_of[idx]
    for k in range(3):
        vals = world[idx, k]
        order = torch.argsort(vals, stable=True)
        order = order[torch.argsort(tr[order], stable=True)]  # by track, then by value
        tr_sorted, vals_sorted = tr[order], vals[order]
        counts = torch.bincount(tr_sorted, minlength=n_tracks)
        starts = torch.cumsum(counts, 0) - counts
        has = counts > 0
        mid = starts[has] + (counts[has] - 1) // 2
        out[has, k] = vals_sorted[mid]
    return out


def build_reconstruction(
    view_names: Sequence[str],
    image_hw: tuple[int, int] | Sequence[tuple[int, int]],
    K_model: np.ndarray,
    input_hw: tuple[int, int],
    cam_from_world: np.ndarray,
    depth: np.ndarray,
    tracks: Tracks,
    keypoints_px: Sequence[np.ndarray],
    *,
    images: Sequence[np.ndarray] | None = None,
    max_reproj_px: float = 8.0,
    min_track_length: int = 2,
) -> ExportedModel:
    """COLMAP model of N views; see the module docstring for the point rule.

    Args:
        view_names: N image names (COLMAP ``image.name``).
        image_hw: original ``(H, W)``, one for all views or one per view.
        K_model: ``(N, 3, 3)`` at ``input_hw`` (model-input pixels, centre-origin).
        cam_from_world: ``(N, 4, 4)`` or ``(N, 3, 4)``, OpenCV, the model's world frame.
        depth: ``(N, h, w)`` z-depth at ``input_hw``.
        tracks: tracks over the views' keypoints.
        keypoints_px: per view ``(K_v, 2)`` keypoints, original-image centre-origin pixels.
        images: optional per-view ``(H, W, 3)`` uint8 originals for point colours (grey 128 without).
    """
    n = len(view_names)
    K_model_t = torch.as_tensor(np.asarray(K_model, np.float64))
    T = to_homogeneous_pose(torch.as_tensor(np.asarray(cam_from_world, np.float64)))
    D = torch.as_tensor(np.asarray(depth, np.float32))
    if K_model_t.shape != (n, 3, 3) or T.shape[0] != n or T.shape[1:] not in ((4, 4), (3, 4)) or D.ndim != 3:
        raise ShapeError(
            f"need K (N,3,3), cam_from_world (N,4,4) and depth (N,h,w) for N={n}; got "
            f"{tuple(K_model_t.shape)}, {tuple(T.shape)}, {tuple(D.shape)}"
        )
    if tuple(D.shape) != (n, *input_hw):
        raise ShapeError(f"depth {tuple(D.shape)} does not match N={n} views at input_hw={tuple(input_hw)}")
    if len(keypoints_px) != n:
        raise ShapeError(f"keypoints_px has {len(keypoints_px)} views, expected {n}")
    if len(tracks) and int(tracks.view.max()) >= n:
        raise BadInputError(f"tracks reference view {int(tracks.view.max())} of only {n} views")
    hws = _as_hw_list(image_hw, n)
    h, w = input_hw
    K_orig = torch.stack([scale_intrinsics(K_model_t[v], (h, w), hws[v]) for v in range(n)])
    scale_xy = torch.tensor([[W / w, H / h] for H, W in hws], dtype=torch.float64)

    rec = pycolmap.Reconstruction()
    for v, name in enumerate(view_names):
        H, W = hws[v]
        K = K_orig[v]
        if abs(float(K[0, 1])) > 1e-9 * abs(float(K[0, 0])):
            logger.warning("view %s: skew %.3g dropped (COLMAP PINHOLE has none)", name, float(K[0, 1]))
        params = [
            float(K[0, 0]),
            float(K[1, 1]),
            float(K[0, 2]) + COLMAP_PIXEL_OFFSET,
            float(K[1, 2]) + COLMAP_PIXEL_OFFSET,
        ]
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(model="PINHOLE", width=W, height=H, params=params, camera_id=v + 1)
        )
        kp = np.asarray(keypoints_px[v], np.float64).reshape(-1, 2) + COLMAP_PIXEL_OFFSET
        image = pycolmap.Image(
            name=str(name), camera_id=v + 1, image_id=v + 1,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in kp]),
        )  # fmt: skip
        E = T[v, :3, :].numpy()
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(E[:, :3]), E[:, 3]))

    n_tracks = len(tracks)
    if n_tracks == 0:
        return ExportedModel(rec, 0, 0, 0)
    track_of = torch.repeat_interleave(torch.arange(n_tracks), torch.as_tensor(tracks.lengths))
    view = torch.as_tensor(tracks.view.astype(np.int64))
    uv, world = _observation_points(tracks, keypoints_px, K_model_t, T, D, scale_xy)
    everything = torch.ones(len(view), dtype=torch.bool)
    X = _segment_median(world, track_of, everything, n_tracks)
    ok = _reprojection_px(X[track_of], view, uv, K_orig, T) <= max_reproj_px
    X = _segment_median(world, track_of, ok, n_tracks)
    ok = _reprojection_px(X[track_of], view, uv, K_orig, T) <= max_reproj_px
    kept_per_track = torch.bincount(track_of[ok], minlength=n_tracks)
    good_track = (kept_per_track >= min_track_length) & torch.isfinite(X).all(-1)
    ok &= good_track[track_of]

    colours = np.full((len(view), 3), 128.0)
    if images is not None:
        for v in range(n):
            sel = (view == v).numpy()
            if sel.any():
                H, W = hws[v]
                img = np.asarray(images[v])
                if img.shape[:2] != (H, W):
                    raise ShapeError(f"image {v} is {img.shape[:2]}, expected {(H, W)}")
                c = np.clip(np.rint(uv[sel, 0].numpy()), 0, W - 1).astype(int)
                r = np.clip(np.rint(uv[sel, 1].numpy()), 0, H - 1).astype(int)
                colours[sel] = img[r, c, :3]
    ok_np, track_np = ok.numpy(), track_of.numpy()
    sums = np.stack([np.bincount(track_np[ok_np], weights=colours[ok_np, k], minlength=n_tracks) for k in range(3)], 1)
    colour = np.rint(sums / np.maximum(kept_per_track.numpy(), 1)[:, None]).clip(0, 255).astype(np.uint8)

    Xn = X.numpy()
    for t in np.flatnonzero(good_track.numpy()):
        a, b = int(tracks.offsets[t]), int(tracks.offsets[t + 1])
        track = pycolmap.Track()
        for o in range(a, b):
            if ok_np[o]:
                track.add_element(int(tracks.view[o]) + 1, int(tracks.keypoint[o]))
        rec.add_point3D(Xn[t], track, colour[t])
    rec.update_point_3d_errors()
    dropped = int(n_tracks - good_track.sum())
    obs_dropped = int((~ok[good_track[track_of]]).sum())
    logger.info(
        "COLMAP model: %d images, %d points (%d of %d tracks dropped, %d observations dropped)",
        n,
        rec.num_points3D(),
        dropped,
        n_tracks,
        obs_dropped,
    )
    return ExportedModel(rec, n_tracks, dropped, obs_dropped)


def mean_reprojection_error(rec: pycolmap.Reconstruction) -> float:
    """Mean reprojection error over all observations (px), NaN for a model without points."""
    if rec.num_points3D() == 0:
        return float("nan")
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def run_bundle_adjustment(
    rec: pycolmap.Reconstruction,
    *,
    refine_focal_length: bool = False,
    max_num_iterations: int = 100,
    robust_scale_px: float = 2.0,
    max_reproj_px: float = 8.0,
) -> BundleAdjustmentStats:
    """Refine poses and points of ``rec`` in place with pycolmap's Ceres BA (one thread: deterministic).

    Gauge: ``TWO_CAMS_FROM_WORLD`` (the first image's pose is constant and one translation
    coordinate of a second image fixes the scale). Intrinsics are constant unless
    ``refine_focal_length``; the principal point is never refined. Residuals pass a Cauchy loss of
    scale ``robust_scale_px``, and afterwards, as COLMAP's mapper does, observations reprojecting
    worse than ``max_reproj_px`` or behind their camera are removed (a feed-forward model's points
    can be far off; plain least squares let one of them drag a point behind a camera, 1e151 px).
    """
    if rec.num_points3D() == 0 or rec.num_reg_images() < 2:
        raise GeometryError(
            f"bundle adjustment needs >= 2 images and some points, got {rec.num_reg_images()} images, "
            f"{rec.num_points3D()} points"
        )
    before = mean_reprojection_error(rec)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in sorted(rec.reg_image_ids()):
        config.add_image(image_id)
    if not refine_focal_length:
        for camera_id in sorted(rec.cameras):
            config.set_constant_cam_intrinsics(camera_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = refine_focal_length
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.ceres.solver_options.num_threads = 1
    options.ceres.solver_options.max_num_iterations = max_num_iterations
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = robust_scale_px
    summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    ceres = summary.todict()["ceres_summary"]
    filtered = pycolmap.ObservationManager(rec).filter_all_points3D(max_reproj_px, 0.0)
    logger.debug("bundle adjustment: %d observations over %.1f px or behind a camera removed", filtered, max_reproj_px)
    after = mean_reprojection_error(rec)
    stats = BundleAdjustmentStats(
        mean_reproj_px_before=before,
        mean_reproj_px_after=after,
        initial_cost=float(ceres["initial_cost"]),
        final_cost=float(ceres["final_cost"]),
        num_iterations=int(ceres["num_successful_steps"]) + int(ceres["num_unsuccessful_steps"]),
        termination=str(summary.termination_type.name),
        usable=bool(summary.is_solution_usable()),
        num_observations_filtered=int(filtered),
        num_points_after=int(rec.num_points3D()),
    )
    logger.info("bundle adjustment: %.3f -> %.3f px (%s)", before, after, stats.termination)
    return stats


def write_model(rec: pycolmap.Reconstruction, binary_dir: Path, text_dir: Path | None = None) -> None:
    """Write ``rec`` as a binary model into ``binary_dir`` and, if given, as text into ``text_dir``."""
    Path(binary_dir).mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(binary_dir))
    if text_dir is not None:
        Path(text_dir).mkdir(parents=True, exist_ok=True)
        rec.write_text(str(text_dir))
