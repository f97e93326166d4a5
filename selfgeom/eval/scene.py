"""All metrics of one scene from plain arrays: pose AUC, Sim(3), unposed/posed reconstruction, depth.

:func:`evaluate_scene` does not read files, so any loader (or a test) can feed it. Modes and
metric names (the ``mode`` / ``metric`` columns of the metrics table):

- ``pose``: ``auc01`` (extension), ``auc03``, ``auc05``, ``auc15``, ``auc30`` (protocol §2).
- ``sim3``: ``scale`` and ``centre_rmse_m`` of the RANSAC-Umeyama fit of the predicted camera
  centres onto GT (§3.1), the alignment used by ``recon_unposed`` and ``depth``.
- ``recon_unposed``: fused from aligned predicted poses, predicted intrinsics (rescaled to the
  fusion resolution by rows, as DA3) and depth × s.
- ``recon_posed``: fused from GT poses and GT intrinsics with depth × s. With a separate
  pose-conditioned prediction (``posed_prediction``, DA3's posed run) its depth and its own
  alignment scale are used, as in DA3; otherwise the unposed prediction's depth and ``s``.
  Both recon modes report ``acc comp overall precision recall fscore`` (§3.4), the point counts
  after down-sampling and ``empty_mesh`` (1 when the fused mesh had no surface).
- ``depth``: ``abs_rel``, ``delta_1_25`` after the Sim(3) scale, ``num_valid_px``, and the per-view
  median-scaled ``abs_rel_median_scaled``, ``delta_1_25_median_scaled``.

Poses are ``cam_from_world`` (w2c, OpenCV); ``K`` are centre-origin pixels (the centre of the
top-left pixel is (0, 0)); depth is z-depth in metres (the prediction in its own units).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np
import torch

from selfgeom.errors import BadInputError, GeometryError, ShapeError
from selfgeom.eval.depth import depth_metrics, median_scaled_depth_metrics
from selfgeom.eval.pose import PosePairErrors, evaluate_poses
from selfgeom.eval.presets import EvalPreset, get_preset
from selfgeom.eval.recon import (
    FusionTooLargeError,
    TriangleMesh,
    prepare_depth,
    reconstruction_metrics,
    resize_depth,
    sample_mesh_points,
    scale_intrinsics_rows,
    tsdf_fuse,
)
from selfgeom.geometry.camera import camera_centers
from selfgeom.geometry.sim3 import align_poses_umeyama

logger = logging.getLogger(__name__)

__all__ = ["MODES", "GroundTruthScene", "PredictedScene", "SceneEvaluation", "evaluate_scene"]

MODES: tuple[str, ...] = ("pose", "sim3", "recon_unposed", "recon_posed", "depth")

SEEDED_SAMPLING_NOTE = (
    "mesh points are sampled with a seeded area-weighted sampler (numpy default_rng, seed {seed}); "
    "the official DA3 code uses Open3D's unseeded sample_points_uniformly (about ±5e-4 F-score noise)"
)


@dataclasses.dataclass(frozen=True)
class PredictedScene:
    """A model's output at model resolution ``(h, w)``.

    ``cam_from_world (N, 4, 4)`` or ``(N, 3, 4)`` in the model's own frame and scale,
    ``K (N, 3, 3)`` pixels at ``(h, w)``, ``depth (N, h, w)`` z-depth in the model's units.
    """

    cam_from_world: np.ndarray
    K: np.ndarray
    depth: np.ndarray


@dataclasses.dataclass(frozen=True)
class GroundTruthScene:
    """GT of the same N views, in order, at the fusion resolution ``image_hw = (H, W)``.

    ``K (N, 3, 3)`` at ``image_hw``; ``depth (N, H, W)`` metres and ``valid (N, H, W)`` bool are
    optional (``valid`` is the dataset's GT validity rule, §3.2; without it only non-finite or
    non-positive predictions are dropped). Geometry: ``points (P, 3)`` used as is (HiRoom) or a
    ``mesh`` sampled with the preset's point count. ``raw_hw``: ScanNet++'s raw camera size,
    enabling the NEAREST-to-raw then LINEAR-to-``image_hw`` resize. ``images (N, H, W, 3)``
    uint8 colour the TSDF (geometry does not depend on it).
    """

    cam_from_world: np.ndarray
    K: np.ndarray
    image_hw: tuple[int, int]
    depth: np.ndarray | None = None
    valid: np.ndarray | None = None
    points: np.ndarray | None = None
    mesh: TriangleMesh | None = None
    raw_hw: tuple[int, int] | None = None
    images: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class SceneEvaluation:
    """``metrics[mode][metric]``; ``notes`` say how numbers were made or why a mode is missing.

    ``fused_points[mode]`` (only with ``keep_points``) holds the sampled fused cloud before
    down-sampling, DA3's ``pcd.ply``; ``gt_points`` the GT cloud used.
    """

    metrics: dict[str, dict[str, float]]
    pose_errors: PosePairErrors
    notes: tuple[str, ...]
    fused_points: dict[str, np.ndarray]
    gt_points: np.ndarray | None


def _check_inputs(pred: PredictedScene, gt: GroundTruthScene) -> tuple[int, tuple[int, int]]:
    n = len(np.asarray(gt.cam_from_world))
    depth = np.asarray(pred.depth)
    if (
        depth.ndim != 3
        or len(depth) != n
        or np.asarray(pred.K).shape != (n, 3, 3)
        or len(np.asarray(pred.cam_from_world)) != n
    ):
        raise ShapeError(
            f"prediction must hold N={n} views: depth (N, h, w), K (N, 3, 3), cam_from_world (N, 4, 4); got "
            f"{depth.shape}, {np.asarray(pred.K).shape}, {np.asarray(pred.cam_from_world).shape}"
        )
    H, W = gt.image_hw
    if np.asarray(gt.K).shape != (n, 3, 3):
        raise ShapeError(f"GT K must be (N, 3, 3) with N={n}, got {np.asarray(gt.K).shape}")
    for name in ("depth", "valid"):
        arr = getattr(gt, name)
        if arr is not None and np.asarray(arr).shape != (n, H, W):
            raise ShapeError(f"GT {name} must be (N, H, W) = {(n, H, W)}, got {np.asarray(arr).shape}")
    return n, depth.shape[1:]


def _gt_cloud(gt: GroundTruthScene, preset: EvalPreset) -> np.ndarray:
    if gt.points is not None:
        points = np.asarray(gt.points, dtype=np.float64).reshape(-1, 3)
    elif gt.mesh is not None:
        if gt.mesh.is_empty:
            raise BadInputError("the GT mesh has no surface (no triangle with positive area)")
        points = sample_mesh_points(gt.mesh, preset.num_sample_points, np.random.SeedSequence([preset.sample_seed, 1]))
    else:
        raise BadInputError("reconstruction metrics need GT geometry: give GroundTruthScene.points or .mesh")
    if len(points) == 0:
        raise BadInputError("the GT point cloud is empty")
    return points


def _fuse_and_score(
    mode: str,
    depth_m: np.ndarray,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    gt_points: np.ndarray,
    preset: EvalPreset,
    images: np.ndarray | None,
    notes: list[str],
) -> tuple[dict[str, float], np.ndarray]:
    try:
        mesh = tsdf_fuse(
            depth_m,
            K,
            cam_from_world,
            voxel_length_m=preset.tsdf_voxel_length_m,
            sdf_trunc_m=preset.tsdf_sdf_trunc_m,
            depth_trunc_m=preset.tsdf_depth_trunc_m,
            images=images,
            max_blocks=preset.max_tsdf_blocks,
        )
    except FusionTooLargeError as exc:
        logger.warning("%s: %s; scoring it as an empty cloud", mode, exc)
        notes.append(f"{mode}: fusion refused, scored as empty: {exc}")
        mesh = TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    empty = mesh.is_empty
    if empty:
        logger.warning("%s: the fused TSDF mesh is empty; scoring it as an empty cloud", mode)
        notes.append(f"{mode}: the fused mesh is empty (DA3 would silently substitute random points)")
    stream = {"recon_unposed": 0, "recon_posed": 2}[mode]
    points = sample_mesh_points(mesh, preset.num_sample_points, np.random.SeedSequence([preset.sample_seed, stream]))
    metrics = reconstruction_metrics(
        points,
        gt_points,
        threshold_m=preset.fscore_threshold_m,
        voxel_m=preset.eval_voxel_m,
        crop_margin_m=preset.crop_margin_m,
    )
    metrics["empty_mesh"] = 1.0 if empty else 0.0
    return metrics, points


def evaluate_scene(
    prediction: PredictedScene,
    gt: GroundTruthScene,
    preset: str | EvalPreset = "synthetic",
    *,
    posed_prediction: PredictedScene | None = None,
    modes: Sequence[str] = MODES,
    keep_points: bool = False,
) -> SceneEvaluation:
    """Every metric of one scene; see the module docstring for modes and names.

    Args:
        prediction: the unposed run (model estimates its own cameras).
        gt: ground truth at the fusion resolution.
        preset: an :class:`EvalPreset` or a preset name (``7scenes``, ``eth3d``, ``scannetpp``,
            ``hiroom``, ``synthetic``).
        posed_prediction: optional pose-conditioned run for ``recon_posed``.
        modes: subset of :data:`MODES` to compute (``pose`` always is).
        keep_points: return the sampled fused clouds.

    Raises:
        ShapeError / BadInputError: inconsistent arrays, missing GT geometry for recon modes,
            or a preset/GT resolution mismatch.

    A degenerate Sim(3) (e.g. collinear GT centres; DA3 raises too) does not raise: the
    modes that need it are left out and a note says why.
    """
    preset = get_preset(preset) if isinstance(preset, str) else preset
    unknown = set(modes) - set(MODES)
    if unknown:
        raise BadInputError(f"unknown evaluation modes {sorted(unknown)}; choose from {list(MODES)}")
    _, model_hw = _check_inputs(prediction, gt)
    image_hw = tuple(int(x) for x in gt.image_hw)
    if preset.fusion_hw is not None:
        if tuple(preset.fusion_hw) != image_hw:
            raise BadInputError(
                f"preset {preset.dataset!r} fuses at {tuple(preset.fusion_hw)} but GT is at {image_hw}",
                fix="give GT K/depth/valid at the preset's fusion resolution",
            )
        if gt.raw_hw is None:
            raise BadInputError(
                f"preset {preset.dataset!r} resizes through the raw camera size; set GroundTruthScene.raw_hw"
            )
    notes: list[str] = []
    pose = evaluate_poses(prediction.cam_from_world, gt.cam_from_world)
    metrics: dict[str, dict[str, float]] = {"pose": dict(pose.auc)}
    notes.append("auc01 (AUC@1) is an extension: DA3 reports auc03/05/15/30; same formula, = P(e <= 1 deg)")
    fused: dict[str, np.ndarray] = {}
    gt_points: np.ndarray | None = None

    wanted = [m for m in modes if m in ("sim3", "recon_unposed", "recon_posed", "depth")]
    if not wanted:
        return SceneEvaluation(metrics, pose.errors, tuple(notes), fused, gt_points)

    gt_w2c = torch.as_tensor(np.asarray(gt.cam_from_world, dtype=np.float64))
    pred_w2c = torch.as_tensor(np.asarray(prediction.cam_from_world, dtype=np.float64))
    try:
        aligned, s_t, _, _ = align_poses_umeyama(gt_w2c, pred_w2c, ransac=True, random_state=42)
    except GeometryError as exc:
        logger.warning("Sim(3) alignment failed (%s); skipping %s", exc, wanted)
        notes.append(f"Sim(3) alignment failed ({exc}); modes {wanted} not computed")
        return SceneEvaluation(metrics, pose.errors, tuple(notes), fused, gt_points)
    scale = float(s_t)
    residual = camera_centers(aligned) - camera_centers(gt_w2c)
    metrics["sim3"] = {
        "scale": scale,
        "centre_rmse_m": float(torch.sqrt((residual**2).sum(-1).mean())),
    }

    raw_hw = None if gt.raw_hw is None else tuple(int(x) for x in gt.raw_hw)
    resized = resize_depth(prediction.depth, image_hw, raw_hw=raw_hw)

    if "recon_unposed" in modes or "recon_posed" in modes:
        gt_points = _gt_cloud(gt, preset)
        source = "GT points used as given" if gt.points is not None else "the GT mesh is sampled the same way"
        notes.append(f"{SEEDED_SAMPLING_NOTE.format(seed=preset.sample_seed)}; {source}")

    if "recon_unposed" in modes:
        K_fused = scale_intrinsics_rows(prediction.K, model_hw, image_hw)
        depth_m = prepare_depth(resized, gt.valid, scale)
        metrics["recon_unposed"], points = _fuse_and_score(
            "recon_unposed", depth_m, K_fused, aligned.numpy(), gt_points, preset, gt.images, notes
        )
        if keep_points:
            fused["recon_unposed"] = points

    if "recon_posed" in modes:
        if posed_prediction is None:
            posed_scale, posed_resized = scale, resized
        else:
            _check_inputs(posed_prediction, gt)
            _, s_p, _, _ = align_poses_umeyama(
                gt_w2c, torch.as_tensor(np.asarray(posed_prediction.cam_from_world, dtype=np.float64))
            )
            posed_scale = float(s_p)
            posed_resized = resize_depth(posed_prediction.depth, image_hw, raw_hw=raw_hw)
            metrics["sim3"]["posed_scale"] = posed_scale
        depth_m = prepare_depth(posed_resized, gt.valid, posed_scale)
        metrics["recon_posed"], points = _fuse_and_score(
            "recon_posed", depth_m, np.asarray(gt.K), np.asarray(gt.cam_from_world), gt_points, preset, gt.images, notes
        )
        if keep_points:
            fused["recon_posed"] = points

    if "depth" in modes:
        if gt.depth is None:
            notes.append("depth: no GT depth given; depth metrics not computed")
        else:
            metrics["depth"] = {
                **depth_metrics(resized, gt.depth, gt.valid, scale),
                **median_scaled_depth_metrics(resized, gt.depth, gt.valid),
            }
    return SceneEvaluation(metrics, pose.errors, tuple(notes), fused, gt_points)
