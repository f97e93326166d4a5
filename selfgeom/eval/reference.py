"""A COLMAP reconstruction as evaluation input: as a method's prediction, or as pose-only ground truth.

Images are matched to views by name (COLMAP ids are database ids and say nothing). Only
registered images (``image.has_pose``) have poses. The DA3 protocol has no rule for views a
method leaves unposed (every DA3 model poses every view), so a COLMAP prediction is scored on
its registered views only, and the registration ratio is reported beside the metrics
(:attr:`ReconstructionPoses.registration_ratio`). A COLMAP reference likewise covers only its
registered views: predictions are scored on those.

``K`` follows :func:`selfgeom.datasets.colmap.camera_K`: the pinhole part of the camera at its
image size, centre-origin (COLMAP's principal point minus 0.5); distortion is dropped.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np
import pycolmap

from selfgeom.datasets.colmap import camera_K
from selfgeom.errors import BadInputError
from selfgeom.eval.scene import GroundTruthScene

logger = logging.getLogger(__name__)

__all__ = ["ReconstructionPoses", "ground_truth_from_reconstruction", "predictions_from_reconstruction"]


@dataclasses.dataclass(frozen=True)
class ReconstructionPoses:
    """Poses of the registered views among ``view_names`` (in ``view_names`` order).

    ``registered (N,)`` bool per view, ``indices (R,)`` the registered views' indices,
    ``cam_from_world (R, 4, 4)``, ``K (R, 3, 3)`` at ``image_hw[r]`` (``(H, W)`` per registered view).
    """

    view_names: tuple[str, ...]
    registered: np.ndarray
    indices: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray
    image_hw: tuple[tuple[int, int], ...]

    @property
    def num_registered(self) -> int:
        return int(self.registered.sum())

    @property
    def registration_ratio(self) -> float:
        return self.num_registered / len(self.view_names) if self.view_names else 0.0


def predictions_from_reconstruction(rec: pycolmap.Reconstruction, view_names: Sequence[str]) -> ReconstructionPoses:
    """Poses and ``K`` of the views of ``view_names`` that ``rec`` registered (matched by name).

    Images of ``rec`` not in ``view_names`` are ignored (logged).
    """
    names = tuple(view_names)
    by_name = {im.name: im for im in rec.images.values()}
    extra = sorted(set(by_name) - set(names))
    if extra:
        logger.info("reconstruction images not among the views are ignored: %s", extra[:5])
    registered = np.array([n in by_name and by_name[n].has_pose for n in names], dtype=bool)
    indices = np.flatnonzero(registered)
    poses, Ks, hws = [], [], []
    camera_Ks: dict[int, np.ndarray] = {}  # one distortion warning per camera, not per image
    for i in indices:
        im = by_name[names[i]]
        T = np.eye(4)
        T[:3] = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        cam = rec.cameras[im.camera_id]
        poses.append(T)
        if im.camera_id not in camera_Ks:
            camera_Ks[im.camera_id] = np.asarray(camera_K(cam), dtype=np.float64)
        Ks.append(camera_Ks[im.camera_id])
        hws.append((int(cam.height), int(cam.width)))
    return ReconstructionPoses(
        view_names=names,
        registered=registered,
        indices=indices,
        cam_from_world=np.stack(poses) if poses else np.zeros((0, 4, 4)),
        K=np.stack(Ks) if Ks else np.zeros((0, 3, 3)),
        image_hw=tuple(hws),
    )


def ground_truth_from_reconstruction(
    rec: pycolmap.Reconstruction, view_names: Sequence[str], *, min_views: int = 2
) -> tuple[GroundTruthScene, np.ndarray]:
    """Pose-only GT of the views ``rec`` registered, and their indices into ``view_names``.

    The GT has no depth, mask or geometry, so only pose metrics (and the Sim(3) of the camera
    centres) can be computed against it.

    Raises:
        BadInputError: fewer than ``min_views`` views are registered, or they differ in size.
    """
    poses = predictions_from_reconstruction(rec, view_names)
    if poses.num_registered < min_views:
        raise BadInputError(
            f"the reference registered {poses.num_registered} of {len(poses.view_names)} views, need {min_views}",
            fix="check the colmap_reference stage's reference.json (images, matches) or evaluate against GT",
        )
    sizes = set(poses.image_hw)
    if len(sizes) != 1:
        raise BadInputError(f"reference cameras differ in size {sorted(sizes)}; evaluation needs one size")
    gt = GroundTruthScene(cam_from_world=poses.cam_from_world, K=poses.K, image_hw=poses.image_hw[0])
    return gt, poses.indices
