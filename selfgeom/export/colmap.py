"""A COLMAP model (pycolmap 4.x) of a prediction set: its cameras, refined on the filtered matches.

Inputs: the per-view intrinsics and ``cam_from_world`` of a prediction set (the "output cameras"),
the match stage's keypoints and the filter stage's kept matches. :func:`build_model`:

1. **Cameras** at the ORIGINAL image size: ``K`` (centre-origin, original pixels) with COLMAP's
   principal point ``c + 0.5`` (its first pixel centre is (0.5, 0.5)); skew is dropped.
   ``camera_sharing="auto"`` makes one camera for all views when they share one image size (one
   capture device; its parameters are the median of the views'), else one per view.
   ``SIMPLE_PINHOLE`` when ``fx`` and ``fy`` agree within :data:`SQUARE_PIXEL_TOL`, else ``PINHOLE``.
2. **Tracks**: the kept matches form a ``pycolmap.CorrespondenceGraph``; pycolmap's
   ``IncrementalTriangulator`` triangulates them with the cameras (RANSAC over each track's
   observations, angular errors, track completion and merging), as COLMAP's point triangulator.
3. **Refinement in rounds**, coarse to fine (COLMAP's iterative global refinement with shrinking
   limits): triangulate, bundle-adjust poses, points and focal lengths (principal points fixed)
   under a robust loss of scale a third of the round's limit, then remove observations over the
   round's reprojection limit or behind their camera and points under the triangulation angle.
   Limits go geometrically from the start values to the final ones, so that cameras far from the
   truth (a feed-forward model's, tens of degrees and pixels off) still get tracks in round one.
   The last round's limit follows the keypoint noise the model shows (:data:`_NOISE_MULTIPLE`
   robust sigmas), between the final limit as given and as scaled to the image: a matcher that
   works on full-size images is held to COLMAP's 4 px, one that resizes to 1000 px gets more.
   Images with fewer than :data:`MIN_BA_OBSERVATIONS` observations keep their pose.
4. **A GT-free check** of the refined cameras: ``epipolar support``, the share of kept matches
   whose Sampson distance under the cameras is within the final limit, before and after.
   Refinement is rejected when it diverged (a camera with bogus focal length by COLMAP's rule,
   non-finite poses, an unusable Ceres solution) or lowered the support (by more than 1 % of the
   matches); the model is then the
   output cameras with points triangulated at the final limits (``ExportedModel.predicted``).

Pixel limits are given at a long side of :data:`REFERENCE_LONG_SIDE_PX` and grow with larger
images (``limit * long_side / 1000``; model errors scale with the image); smaller images use them
as given (keypoint noise does not shrink below a pixel). Angular limits need no scaling.

Kept matches that do not move (identical images) raise :class:`ExportDegenerateError` before any
triangulation; so does a model with fewer than ``min_points`` points, naming a zero baseline when
the cameras see the matches under a median angle below the minimum triangulation angle. Non-fatal problems (rejected
refinement, images left without points) are returned as ``warnings``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pycolmap
import torch

from selfgeom.datasets.colmap import COLMAP_PIXEL_OFFSET, camera_K
from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.export.tracks import PairKeypointMatches
from selfgeom.geometry.camera import scale_intrinsics
from selfgeom.geometry.epipolar import fundamental_from_poses, sampson_distance
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = [
    "MIN_BA_OBSERVATIONS",
    "REFERENCE_LONG_SIDE_PX",
    "SQUARE_PIXEL_TOL",
    "ColmapExportOptions",
    "ExportDegenerateError",
    "ExportedModel",
    "RoundStats",
    "build_model",
    "epipolar_support",
    "intrinsics_at_original_size",
    "mean_reprojection_error",
    "model_cameras",
    "quiet_colmap",
    "write_model",
]

REFERENCE_LONG_SIDE_PX = 1000
"""Long side (px) at which the pixel limits of :class:`ColmapExportOptions` are given."""
SQUARE_PIXEL_TOL = 0.01
"""Relative ``|fx - fy|`` up to which a camera is ``SIMPLE_PINHOLE`` (one focal length)."""
MIN_BA_OBSERVATIONS = 10
"""Images with fewer observations keep their pose in BA (6 DOF from a few points is ill-posed)."""
_BOGUS_FOCAL_RATIO = (0.1, 10.0)
"""COLMAP's mapper defaults: focal length / long side outside this range is a diverged camera."""
_LOSS_FRACTION = 1.0 / 3.0
_NOISE_MULTIPLE = 8.0
"""The last round's limit in robust keypoint-noise sigmas (COLMAP's 4 px filter over SIFT's ~0.5 px)."""
_SUPPORT_MARGIN = 0.01
"""Refined cameras are rejected when their epipolar support is lower by more than this share of the matches."""
_LOSSES = {"cauchy": "CAUCHY", "soft_l1": "SOFT_L1", "huber": "HUBER"}


class ExportDegenerateError(BadInputError):
    """The export has no usable model: too few points (no overlap, zero baseline, wrong cameras)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ColmapExportOptions(StageConfig):
    """How the COLMAP model is built; pixel limits are px at a 1000 px long side (larger images scale them)."""

    camera_sharing: Literal["auto", "single", "per_view"] = dataclasses.field(
        default="auto", metadata={"help": "one camera for all views (auto: when all share one image size) or one each"}
    )
    refine: bool = dataclasses.field(
        default=True, metadata={"help": "bundle-adjust cameras and points (False: the output cameras as they are)"}
    )
    refine_focal: bool = dataclasses.field(default=True, metadata={"help": "let BA refine the focal lengths"})
    rounds: int = dataclasses.field(default=5, metadata={"help": "triangulate / BA / filter rounds, coarse to fine"})
    max_iterations: int = dataclasses.field(default=50, metadata={"help": "Ceres iterations per BA round"})
    loss: Literal["cauchy", "soft_l1", "huber"] = dataclasses.field(
        default="cauchy", metadata={"help": "robust loss of the BA residuals"}
    )
    max_reproj_px: float = dataclasses.field(
        default=4.0, metadata={"help": "final reprojection limit (px at a 1000 px long side; COLMAP's 4 px)"}
    )
    start_reproj_px: float = dataclasses.field(
        default=100.0, metadata={"help": "reprojection limit of the first round (px at a 1000 px long side)"}
    )
    max_angle_error_deg: float = dataclasses.field(
        default=2.0, metadata={"help": "final angular error to create or extend a track (COLMAP's 2 deg)"}
    )
    start_angle_error_deg: float = dataclasses.field(
        default=20.0, metadata={"help": "angular error to create or extend a track in the first round"}
    )
    min_tri_angle_deg: float = dataclasses.field(
        default=1.5, metadata={"help": "smallest triangulation angle of a kept point (COLMAP's 1.5 deg)"}
    )
    min_track_length: int = dataclasses.field(default=2, metadata={"help": "fewest views a kept point spans"})
    min_points: int = dataclasses.field(
        default=50, metadata={"help": "fewer points fail the export (a degenerate model)"}
    )
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of the triangulator's RANSAC"})

    def validate(self) -> None:
        if self.rounds < 1 or self.max_iterations < 1:
            raise ConfigError("ColmapExportOptions: rounds and max_iterations must be >= 1")
        if not 0.0 < self.max_reproj_px <= self.start_reproj_px:
            raise ConfigError("ColmapExportOptions: need 0 < max_reproj_px <= start_reproj_px")
        if not 0.0 < self.max_angle_error_deg <= self.start_angle_error_deg < 90.0:
            raise ConfigError("ColmapExportOptions: need 0 < max_angle_error_deg <= start_angle_error_deg < 90")
        if not 0.0 < self.min_tri_angle_deg < 90.0:  # COLMAP's triangulator refuses 0
            raise ConfigError("ColmapExportOptions.min_tri_angle_deg must be in (0, 90)")
        if self.min_track_length < 2 or self.min_points < 1:
            raise ConfigError("ColmapExportOptions: min_track_length must be >= 2 and min_points >= 1")


@dataclasses.dataclass(frozen=True)
class RoundStats:
    """One refinement round: its limits (original px, deg), the model after it and the BA's end."""

    reproj_limit_px: float
    angle_limit_deg: float
    num_points: int
    num_observations: int
    mean_reproj_px: float
    focal_px: tuple[float, ...]
    termination: str
    usable: bool


@dataclasses.dataclass(frozen=True, eq=False)
class ExportedModel:
    """The exported model and how it came about.

    ``reconstruction``: refined when ``refined`` is True, else the same object as ``predicted``
    (the output cameras with points triangulated at the final limits). ``rejected``: why a
    refinement was not kept (None when it was, or when none ran). ``scale``: the factor that
    turned the options' pixel limits into original pixels.
    """

    reconstruction: pycolmap.Reconstruction
    predicted: pycolmap.Reconstruction
    refined: bool
    rejected: str | None
    rounds: tuple[RoundStats, ...]
    support_predicted: float
    support_refined: float | None
    reproj_limit_px: float
    scale: float
    warnings: tuple[str, ...]

    def summary(self) -> dict[str, Any]:
        """Counts, errors and decisions for ``export.json`` (floats may be NaN)."""
        rec, pred = self.reconstruction, self.predicted
        return {
            "num_images": rec.num_images(),
            "num_images_with_points": _num_images_with_points(rec),
            "num_cameras": rec.num_cameras(),
            "num_points": rec.num_points3D(),
            "num_observations": int(rec.compute_num_observations()),
            "mean_track_length": _mean_track_length(rec),
            "mean_reproj_px": mean_reprojection_error(rec),
            "cameras": [_camera_record(c) for c in sorted(rec.cameras.values(), key=lambda c: c.camera_id)],
            "refined": self.refined,
            "refinement_rejected": self.rejected,
            "epipolar_support_predicted": self.support_predicted,
            "epipolar_support_refined": self.support_refined,
            "predicted_cameras": {
                "num_points": pred.num_points3D(),
                "mean_track_length": _mean_track_length(pred),
                "mean_reproj_px": mean_reprojection_error(pred),
                "cameras": [_camera_record(c) for c in sorted(pred.cameras.values(), key=lambda c: c.camera_id)],
            },
            "rounds": [dataclasses.asdict(r) for r in self.rounds],
            "reproj_limit_px": self.reproj_limit_px,
            "limit_scale": self.scale,
            "warnings": list(self.warnings),
        }

    def adjusted_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(cam_from_world (N, 4, 4), adjusted (N,) bool)`` of the model's images in order:
        ``adjusted`` marks the views with at least :data:`MIN_BA_OBSERVATIONS` observations in the
        final model of a kept refinement (none without one); the others were held fixed in bundle
        adjustment, so their pose is still (about) the output's."""
        rec = self.reconstruction
        n = rec.num_images()
        _, T = _poses(rec, n)
        observations = _observations_per_image(rec)
        adjusted = np.array([observations.get(i, 0) >= MIN_BA_OBSERVATIONS for i in range(1, n + 1)]) & self.refined
        return T, adjusted


@contextlib.contextmanager
def quiet_colmap() -> Iterator[None]:
    """COLMAP's glog INFO and WARNING lines (Ceres' per-step notes) off for the block; errors still show."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(old, 2)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def intrinsics_at_original_size(
    K_model: np.ndarray, input_hw: tuple[int, int], image_hw: Sequence[tuple[int, int]]
) -> np.ndarray:
    """``(N, 3, 3)`` centre-origin ``K`` at each view's original ``(H, W)`` from ``K`` at the model input."""
    K = torch.as_tensor(np.asarray(K_model, np.float64))
    if K.ndim != 3 or K.shape[1:] != (3, 3) or len(image_hw) != len(K):
        raise ShapeError(f"K_model must be (N, 3, 3) with one image size per view, got {tuple(K.shape)}")
    return np.stack([scale_intrinsics(K[v], tuple(input_hw), tuple(image_hw[v])).numpy() for v in range(len(K))])


def model_cameras(
    K: np.ndarray, image_hw: Sequence[tuple[int, int]], sharing: Literal["auto", "single", "per_view"]
) -> tuple[list[pycolmap.Camera], list[int]]:
    """COLMAP cameras for views with centre-origin ``K (N, 3, 3)`` at ``image_hw``, and each view's camera id."""
    hws = [(int(h), int(w)) for h, w in image_hw]
    single = sharing == "single" or (sharing == "auto" and len(set(hws)) == 1)
    if single and len(set(hws)) != 1:
        raise BadInputError(
            f"camera_sharing 'single' needs one image size, the views have {sorted(set(hws))}",
            fix="use camera_sharing 'auto' or 'per_view'",
        )
    groups = [list(range(len(hws)))] if single else [[v] for v in range(len(hws))]
    cameras, camera_of = [], [0] * len(hws)
    for cid, views in enumerate(groups, start=1):
        k = np.median(np.asarray(K, np.float64)[views], axis=0)
        fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
        if abs(float(k[0, 1])) > 1e-9 * abs(fx):
            logger.warning("camera %d: skew %.3g dropped (COLMAP pinhole cameras have none)", cid, float(k[0, 1]))
        if not (math.isfinite(fx) and math.isfinite(fy) and fx > 0 and fy > 0):
            raise BadInputError(f"camera {cid}: focal lengths ({fx}, {fy}) are not finite and positive")
        H, W = hws[views[0]]
        pp = [cx + COLMAP_PIXEL_OFFSET, cy + COLMAP_PIXEL_OFFSET]
        if abs(fx - fy) <= SQUARE_PIXEL_TOL * 0.5 * (fx + fy):
            camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=W, height=H, params=[0.5 * (fx + fy), *pp])
        else:
            camera = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[fx, fy, *pp])
        camera.camera_id = cid
        cameras.append(camera)
        for v in views:
            camera_of[v] = cid
    return cameras, camera_of


def _initial_reconstruction(
    names: Sequence[str],
    cameras: Sequence[pycolmap.Camera],
    camera_of: Sequence[int],
    cam_from_world: np.ndarray,
    keypoints_px: Sequence[np.ndarray],
) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    for camera in cameras:
        rec.add_camera_with_trivial_rig(camera)
    for v, name in enumerate(names):
        kp = np.asarray(keypoints_px[v], np.float64).reshape(-1, 2) + COLMAP_PIXEL_OFFSET
        image = pycolmap.Image(
            name=str(name), camera_id=camera_of[v], image_id=v + 1,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in kp]),
        )  # fmt: skip
        E = np.asarray(cam_from_world[v], np.float64)[:3]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(E[:, :3]), E[:, 3]))
    return rec


def _correspondence_graph(
    pairs: Sequence[PairKeypointMatches], num_keypoints: Sequence[int]
) -> pycolmap.CorrespondenceGraph:
    graph = pycolmap.CorrespondenceGraph()
    for v, k in enumerate(num_keypoints):
        graph.add_image(v + 1, int(k))
    for p in pairs:
        if len(p.idx_i) == 0:
            continue
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        geometry.inlier_matches = np.stack([p.idx_i, p.idx_j], 1).astype(np.uint32)
        graph.add_two_view_geometry(p.i + 1, p.j + 1, geometry)
    graph.finalize()
    return graph


def triangulator_options(
    angle_deg: float, reproj_px: float, min_tri_angle_deg: float, *, seed: int = 0
) -> pycolmap.IncrementalTriangulatorOptions:
    """COLMAP's triangulator options for one round: angular error to create / extend a track,
    reprojection limit to merge / complete tracks, smallest triangulation angle."""
    o = pycolmap.IncrementalTriangulatorOptions()
    o.create_max_angle_error = o.continue_max_angle_error = o.re_max_angle_error = angle_deg
    o.merge_max_reproj_error = o.complete_max_reproj_error = reproj_px
    o.min_angle = min_tri_angle_deg
    o.ignore_two_view_tracks = False
    o.min_focal_length_ratio, o.max_focal_length_ratio = _BOGUS_FOCAL_RATIO
    o.random_seed = seed
    return o


class _Triangulation:
    """A reconstruction with its correspondence graph, observation manager and triangulator."""

    def __init__(self, rec: pycolmap.Reconstruction, graph: pycolmap.CorrespondenceGraph, seed: int) -> None:
        self.rec = rec
        self.graph = graph
        self.manager = pycolmap.ObservationManager(rec, graph)
        self.triangulator = pycolmap.IncrementalTriangulator(graph, rec, self.manager)
        self.seed = seed

    def triangulate(self, angle_deg: float, reproj_px: float, min_tri_angle_deg: float) -> None:
        o = triangulator_options(angle_deg, reproj_px, min_tri_angle_deg, seed=self.seed)
        for image_id in sorted(self.rec.reg_image_ids()):
            self.triangulator.triangulate_image(o, image_id)
        self.triangulator.complete_all_tracks(o)
        self.triangulator.merge_all_tracks(o)

    def filter(self, reproj_px: float, min_tri_angle_deg: float, min_track_length: int) -> None:
        self.manager.filter_all_points3D(reproj_px, min_tri_angle_deg)
        if min_track_length > 2:
            self.manager.filter_points3D_with_short_tracks(min_track_length)


def _bundle_adjust(
    rec: pycolmap.Reconstruction, options: ColmapExportOptions, loss_scale_px: float
) -> tuple[str, bool]:
    """One BA of ``rec`` in place (one thread: deterministic); ``(termination, usable)``."""
    observations = _observations_per_image(rec)
    config = pycolmap.BundleAdjustmentConfig()
    adjusted = [i for i in sorted(observations) if observations[i] >= MIN_BA_OBSERVATIONS]
    if len(adjusted) < 2:
        return "SKIPPED", False
    for image_id in adjusted:
        config.add_image(image_id)
    if not options.refine_focal:
        for camera_id in sorted(rec.cameras):
            config.set_constant_cam_intrinsics(camera_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_focal_length = options.refine_focal
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.ceres.solver_options.num_threads = 1
    ba.ceres.solver_options.max_num_iterations = options.max_iterations
    ba.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, _LOSSES[options.loss])
    ba.ceres.loss_function_scale = loss_scale_px
    summary = pycolmap.create_default_bundle_adjuster(ba, config, rec).solve()
    return str(summary.termination_type.name), bool(summary.is_solution_usable())


def _noise_sigma_px(rec: pycolmap.Reconstruction) -> float:
    """Robust keypoint-noise sigma (px) of a model: the median per-point mean reprojection error over
    1.2533 (the mean of a Rayleigh distribution, the error norm of 2D Gaussian noise, in sigmas)."""
    rec.update_point_3d_errors()
    return float(np.median([p.error for p in rec.points3D.values()])) / 1.2533


def mean_reprojection_error(rec: pycolmap.Reconstruction) -> float:
    """Mean reprojection error over all observations (px), NaN for a model without points."""
    if rec.num_points3D() == 0:
        return float("nan")
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def _mean_track_length(rec: pycolmap.Reconstruction) -> float:
    return float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0


def _observations_per_image(rec: pycolmap.Reconstruction) -> dict[int, int]:
    """Observations (track elements) per registered image id, 0 for an image without points."""
    observations = {image_id: 0 for image_id in rec.reg_image_ids()}
    for point in rec.points3D.values():
        for el in point.track.elements:
            observations[el.image_id] += 1
    return observations


def _num_images_with_points(rec: pycolmap.Reconstruction) -> int:
    return sum(count > 0 for count in _observations_per_image(rec).values())


def _camera_record(camera: pycolmap.Camera) -> dict[str, Any]:
    return {
        "camera_id": int(camera.camera_id),
        "model": camera.model.name,
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(x) for x in camera.params],
    }


def _poses(rec: pycolmap.Reconstruction, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(K (N, 3, 3) centre-origin, cam_from_world (N, 4, 4))`` of images 1..n."""
    Ks, Ts = [], []
    for image_id in range(1, n + 1):
        image = rec.images[image_id]
        T = np.eye(4)
        T[:3] = np.asarray(image.cam_from_world().matrix(), np.float64)
        Ts.append(T)
        Ks.append(np.asarray(camera_K(rec.cameras[image.camera_id]), np.float64))
    return np.stack(Ks), np.stack(Ts)


def epipolar_support(
    K: np.ndarray,
    cam_from_world: np.ndarray,
    keypoints_px: Sequence[np.ndarray],
    pairs: Sequence[PairKeypointMatches],
    limit_px: float,
) -> float:
    """Share of the matches of ``pairs`` whose Sampson distance under the cameras is at most
    ``limit_px`` (``K (N, 3, 3)`` centre-origin, ``cam_from_world (N, 4, 4)``); NaN without matches."""
    inside = total = 0
    for p in pairs:
        if len(p.idx_i) == 0:
            continue
        F = fundamental_from_poses(
            torch.as_tensor(K[p.i]), torch.as_tensor(cam_from_world[p.i]),
            torch.as_tensor(K[p.j]), torch.as_tensor(cam_from_world[p.j]),
        )  # fmt: skip
        uv_i = torch.as_tensor(np.asarray(keypoints_px[p.i], np.float64)[p.idx_i])
        uv_j = torch.as_tensor(np.asarray(keypoints_px[p.j], np.float64)[p.idx_j])
        d = sampson_distance(F, uv_i, uv_j).sqrt()
        inside += int((d <= limit_px).sum())
        total += len(d)
    return inside / total if total else float("nan")


def _median_parallax(
    K: np.ndarray,
    cam_from_world: np.ndarray,
    keypoints_px: Sequence[np.ndarray],
    pairs: Sequence[PairKeypointMatches],
    scale: float,
) -> tuple[float, float]:
    """``(median keypoint displacement in limit px, median angle in deg between the matched rays in world)``."""
    moves, angles = [], []
    for p in pairs:
        if len(p.idx_i) == 0:
            continue
        uv = [np.asarray(keypoints_px[v], np.float64)[idx] for v, idx in ((p.i, p.idx_i), (p.j, p.idx_j))]
        moves.append(np.linalg.norm(uv[0] - uv[1], axis=1) / scale)
        rays = []
        for v, xy in ((p.i, uv[0]), (p.j, uv[1])):
            cam = np.linalg.solve(K[v], np.concatenate([xy, np.ones((len(xy), 1))], 1).T)
            world = cam_from_world[v][:3, :3].T @ cam
            rays.append(world / np.linalg.norm(world, axis=0))
        angles.append(np.degrees(np.arccos(np.clip((rays[0] * rays[1]).sum(0), -1.0, 1.0))))
    if not moves:
        return float("nan"), float("nan")
    return float(np.median(np.concatenate(moves))), float(np.median(np.concatenate(angles)))


def _bogus(rec: pycolmap.Reconstruction) -> str | None:
    """Why the refined cameras are unusable (COLMAP's bogus-camera rule, non-finite values), or None."""
    for camera in rec.cameras.values():
        if camera.has_bogus_params(*_BOGUS_FOCAL_RATIO, 1.0) or not np.all(np.isfinite(camera.params)):
            side = max(camera.width, camera.height)
            return (
                f"camera {camera.camera_id} diverged: focal {camera.mean_focal_length():.0f} px "
                f"({camera.mean_focal_length() / side:.2f}x its long side)"
            )
    for image in rec.images.values():
        if not np.all(np.isfinite(image.cam_from_world().matrix())):
            return f"image {image.name} diverged: non-finite pose"
    return None


def _colour_points(rec: pycolmap.Reconstruction, images: Sequence[np.ndarray]) -> None:
    """Each point's colour: the mean RGB of its observations' nearest original pixels."""
    for point_id in rec.point3D_ids():
        point = rec.points3D[point_id]
        rgb = []
        for el in point.track.elements:
            img = images[el.image_id - 1]
            xy = rec.images[el.image_id].points2D[el.point2D_idx].xy - COLMAP_PIXEL_OFFSET
            c = int(np.clip(np.rint(xy[0]), 0, img.shape[1] - 1))
            r = int(np.clip(np.rint(xy[1]), 0, img.shape[0] - 1))
            rgb.append(img[r, c, :3])
        point.color = np.rint(np.mean(rgb, axis=0)).clip(0, 255).astype(np.uint8)


def _check_inputs(
    names: Sequence[str],
    image_hw: Sequence[tuple[int, int]],
    K: np.ndarray,
    cam_from_world: np.ndarray,
    keypoints_px: Sequence[np.ndarray],
    pairs: Sequence[PairKeypointMatches],
) -> None:
    n = len(names)
    if np.asarray(K).shape != (n, 3, 3) or np.asarray(cam_from_world).shape not in ((n, 4, 4), (n, 3, 4)):
        raise ShapeError(
            f"need K (N, 3, 3) and cam_from_world (N, 4, 4) for N={n}; got "
            f"{np.asarray(K).shape}, {np.asarray(cam_from_world).shape}"
        )
    if len(image_hw) != n or len(keypoints_px) != n:
        raise ShapeError(f"image_hw and keypoints_px must list N={n} views")
    for p in pairs:
        if not (0 <= p.i < n and 0 <= p.j < n) or p.i == p.j or len(p.idx_i) != len(p.idx_j):
            raise BadInputError(f"pair ({p.i}, {p.j}) must name two different views of {n} with equal index arrays")
        for v, idx in ((p.i, p.idx_i), (p.j, p.idx_j)):
            if len(idx) and (int(np.min(idx)) < 0 or int(np.max(idx)) >= len(keypoints_px[v])):
                raise BadInputError(f"pair ({p.i}, {p.j}): keypoint index out of range for view {v}")


_STILL_PX = 0.5
"""Kept matches moving a median of less than this (px at the reference long side) mean a zero baseline."""
_ZERO_BASELINE_FIX = (
    "capture the scene from positions some distance apart (identical images or a camera that only "
    "rotates have no depth to triangulate)"
)


def _zero_baseline(
    num_matches: int, move: float, angle: float, options: ColmapExportOptions, scene: str | None, prefix: str = ""
) -> ExportDegenerateError | None:
    """The zero-baseline error when the matches do not move or the cameras see them from one centre, else None."""
    if num_matches == 0 or not (move < _STILL_PX or angle < options.min_tri_angle_deg):
        return None
    return ExportDegenerateError(
        f"{prefix}zero baseline: the {num_matches} kept matches move a median {move:.2f} px (at a "
        f"{REFERENCE_LONG_SIDE_PX} px long side) and the cameras see them under a median {angle:.2f} deg "
        f"(triangulation needs {options.min_tri_angle_deg} deg)",
        scene=scene,
        fix=_ZERO_BASELINE_FIX,
    )


def _degenerate(
    rec: pycolmap.Reconstruction,
    options: ColmapExportOptions,
    parallax: tuple[float, float],
    pairs: Sequence[PairKeypointMatches],
    rejected: str | None,
    scene: str | None,
) -> ExportDegenerateError:
    num_matches = sum(len(p.idx_i) for p in pairs)
    base = f"the COLMAP model has {rec.num_points3D()} points (fewer than {options.min_points})"
    if num_matches == 0:
        return ExportDegenerateError(
            f"{base}: the filter stage kept no matches",
            scene=scene,
            fix="check the match and filter stages (overlap, texture)",
        )
    zero = _zero_baseline(num_matches, *parallax, options, scene, prefix=f"{base}: ")
    if zero is not None:
        return zero
    why = f"; refinement was rejected ({rejected})" if rejected else ""
    return ExportDegenerateError(
        f"{base} from {num_matches} kept matches in {len(pairs)} pairs{why}: the cameras do not fit the matches",
        scene=scene,
        fix="check the predictions (export.source) and the match/filter stages; loosen export.colmap limits",
    )


def build_model(
    names: Sequence[str],
    image_hw: Sequence[tuple[int, int]],
    K: np.ndarray,
    cam_from_world: np.ndarray,
    keypoints_px: Sequence[np.ndarray],
    pairs: Sequence[PairKeypointMatches],
    options: ColmapExportOptions | None = None,
    *,
    images: Sequence[np.ndarray] | None = None,
    scene: str | None = None,
) -> ExportedModel:
    """COLMAP model of N views from their cameras and matches; see the module docstring.

    Args:
        names: N image names (COLMAP ``image.name``).
        image_hw: original ``(H, W)`` per view.
        K: ``(N, 3, 3)`` centre-origin intrinsics at the original size
            (:func:`intrinsics_at_original_size`).
        cam_from_world: ``(N, 4, 4)`` or ``(N, 3, 4)``, OpenCV.
        keypoints_px: per view ``(K_v, 2)`` keypoints, original-image centre-origin pixels.
        pairs: kept matches of view pairs (keypoint indices).
        images: optional per-view ``(H, W, 3)`` uint8 originals for point colours (COLMAP's 0 without).
        scene: named in errors.

    Raises:
        ExportDegenerateError: fewer than ``options.min_points`` points.
    """
    options = options or ColmapExportOptions()
    _check_inputs(names, image_hw, K, cam_from_world, keypoints_px, pairs)
    n = len(names)
    T = np.asarray(cam_from_world, np.float64)
    if T.shape[1] == 3:
        T = np.concatenate([T, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (n, 1, 1))], axis=1)
    cameras, camera_of = model_cameras(np.asarray(K, np.float64), image_hw, options.camera_sharing)
    scale = max(1.0, max(max(h, w) for h, w in image_hw) / REFERENCE_LONG_SIDE_PX)
    final_px = options.max_reproj_px * scale
    cameras_K = np.stack([np.asarray(camera_K(cameras[camera_of[v] - 1]), np.float64) for v in range(n)])
    parallax = _median_parallax(cameras_K, T, keypoints_px, pairs, scale)
    if parallax[0] < _STILL_PX:  # identical images: no camera can triangulate them
        raise _zero_baseline(sum(len(p.idx_i) for p in pairs), *parallax, options, scene)  # type: ignore[misc]
    graph = _correspondence_graph(pairs, [len(k) for k in keypoints_px])
    pycolmap.set_random_seed(options.seed)

    with quiet_colmap():
        start = functools.partial(_initial_reconstruction, names, cameras, camera_of, T, keypoints_px)
        predicted = _Triangulation(start(), graph, options.seed)
        K0, T0 = _poses(predicted.rec, n)
        predicted.triangulate(options.max_angle_error_deg, final_px, options.min_tri_angle_deg)
        predicted.filter(final_px, options.min_tri_angle_deg, options.min_track_length)
        support_predicted = epipolar_support(K0, T0, keypoints_px, pairs, final_px)
        rounds: list[RoundStats] = []
        refined_rec, rejected, support_refined = None, None, None
        if options.refine:
            work = _Triangulation(start(), graph, options.seed)
            rejected = _refine(work, options, scale, rounds)
            K1, T1 = _poses(work.rec, n)
            if rejected is None:
                support_refined = epipolar_support(K1, T1, keypoints_px, pairs, final_px)
                if not support_refined >= support_predicted - _SUPPORT_MARGIN:
                    rejected = (
                        f"it lowered the epipolar support of the kept matches from {support_predicted:.3f} "
                        f"to {support_refined:.3f}"
                    )
            if rejected is None:
                refined_rec = work.rec
    rec = refined_rec if refined_rec is not None else predicted.rec
    warnings: list[str] = []
    if rejected is not None:
        warnings.append(f"bundle adjustment rejected: {rejected}; the model keeps the output cameras")
        logger.warning("COLMAP export: %s", warnings[-1])
    if rec.num_points3D() < options.min_points:
        raise _degenerate(rec, options, parallax, pairs, rejected, scene)
    seen = {el.image_id for p in rec.points3D.values() for el in p.track.elements}
    unseen = [rec.images[i].name for i in range(1, n + 1) if i not in seen]
    if unseen:
        warnings.append(
            f"{len(unseen)} of {n} images have no 3D point (their poses are not refined): {', '.join(unseen[:5])}"
        )
        logger.warning("COLMAP export: %s", warnings[-1])
    if images is not None:
        if len(images) != n:
            raise ShapeError(f"images lists {len(images)} views, expected {n}")
        _colour_points(rec, images)
        if rec is not predicted.rec:
            _colour_points(predicted.rec, images)
    logger.info(
        "COLMAP model: %d images, %d points (mean track length %.2f, %.3f px); refined %s",
        n, rec.num_points3D(), _mean_track_length(rec), mean_reprojection_error(rec), refined_rec is not None,
    )  # fmt: skip
    return ExportedModel(
        reconstruction=rec,
        predicted=predicted.rec,
        refined=refined_rec is not None,
        rejected=rejected,
        rounds=tuple(rounds),
        support_predicted=support_predicted,
        support_refined=support_refined,
        reproj_limit_px=final_px,
        scale=scale,
        warnings=tuple(warnings),
    )


def _refine(work: _Triangulation, options: ColmapExportOptions, scale: float, rounds: list[RoundStats]) -> str | None:
    """The coarse-to-fine rounds on ``work`` (stats appended to ``rounds``); why it diverged, or None."""
    R = options.rounds
    for k in range(R):
        t = k / (R - 1) if R > 1 else 1.0
        angle = options.start_angle_error_deg * (options.max_angle_error_deg / options.start_angle_error_deg) ** t
        limit = scale * options.start_reproj_px * (options.max_reproj_px / options.start_reproj_px) ** t
        if k == R - 1 and k > 0 and work.rec.num_points3D():
            limit = max(options.max_reproj_px, min(limit, _NOISE_MULTIPLE * _noise_sigma_px(work.rec)))
        work.triangulate(angle, limit, options.min_tri_angle_deg)
        termination, usable = ("SKIPPED", False)
        if work.rec.num_points3D():
            termination, usable = _bundle_adjust(work.rec, options, _LOSS_FRACTION * limit)
        bogus = _bogus(work.rec)
        if bogus is None:
            work.filter(limit, options.min_tri_angle_deg, options.min_track_length)
        rounds.append(
            RoundStats(
                reproj_limit_px=limit,
                angle_limit_deg=angle,
                num_points=work.rec.num_points3D(),
                num_observations=int(work.rec.compute_num_observations()),
                mean_reproj_px=mean_reprojection_error(work.rec),
                focal_px=tuple(float(c.mean_focal_length()) for _, c in sorted(work.rec.cameras.items())),
                termination=termination,
                usable=usable,
            )
        )
        logger.debug("refinement round %d: %s", k, rounds[-1])
        if bogus is not None:
            return bogus
        if termination != "SKIPPED" and not usable:
            return f"round {k + 1}: the Ceres solution is not usable ({termination})"
    if rounds[-1].termination == "SKIPPED":
        return "too few observations to adjust (fewer than two images with points)"
    return None


def write_model(rec: pycolmap.Reconstruction, model_dir: Path) -> None:
    """``rec`` into ``model_dir`` as COLMAP binary and text files (pycolmap reads the binary ones)."""
    Path(model_dir).mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(model_dir))
    rec.write_text(str(model_dir))
