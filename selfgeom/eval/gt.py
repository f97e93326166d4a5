"""Ground truth of a scene manifest as the arrays :func:`selfgeom.eval.scene.evaluate_scene` takes.

This is the one place that reads GT files for evaluation: poses and intrinsics from the manifest,
depth and validity masks through :func:`selfgeom.datasets.gt_depth.read_gt_depth` (the per-dataset
rules of the DA3 protocol §3.2), and the GT geometry (a mesh to sample, or points used as they are).
"""

from __future__ import annotations

import logging

import numpy as np

from selfgeom.datasets.gt_depth import read_gt_depth, read_gt_valid_mask
from selfgeom.datasets.images import read_image_rgb
from selfgeom.errors import BadInputError
from selfgeom.eval.recon import TriangleMesh, require_open3d
from selfgeom.eval.scene import GroundTruthScene
from selfgeom.schemas.manifest import SceneManifest

logger = logging.getLogger(__name__)

__all__ = ["ground_truth_from_manifest", "read_gt_geometry"]


def read_gt_geometry(manifest: SceneManifest) -> tuple[np.ndarray | None, TriangleMesh | None]:
    """``(points (P,3), None)``, ``(None, mesh)`` or ``(None, None)`` when the scene has no GT geometry."""
    gt = manifest.gt
    if gt is None or gt.geometry_path is None:
        return None, None
    path = manifest.resolve(gt.geometry_path)
    if not path.is_file():
        raise BadInputError(
            "GT geometry file is missing", scene=manifest.scene_id, path=path, fix="restore the dataset's GT files"
        )
    o3d = require_open3d()
    if gt.geometry_kind == "points":
        cloud = o3d.io.read_point_cloud(str(path))
        points = np.asarray(cloud.points, dtype=np.float64)
        if len(points) == 0:
            raise BadInputError("GT point cloud is empty or unreadable", scene=manifest.scene_id, path=path)
        return points, None
    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    if len(triangles) == 0:
        raise BadInputError("GT mesh has no triangles or is unreadable", scene=manifest.scene_id, path=path)
    return None, TriangleMesh(vertices=vertices, triangles=triangles)


def ground_truth_from_manifest(
    manifest: SceneManifest,
    *,
    with_depth: bool = True,
    with_geometry: bool = True,
    with_images: bool = False,
) -> GroundTruthScene:
    """GT of every view of ``manifest``, in order, at the original image resolution.

    Raises:
        BadInputError: a view lacks GT pose or intrinsics, or views differ in size.
    """
    sid = manifest.scene_id
    if not manifest.has_gt_poses or any(v.gt is None or v.gt.K is None for v in manifest.views):
        raise BadInputError(
            "evaluation needs GT poses and intrinsics for every view", scene=sid,
            fix="evaluate against a COLMAP reference (colmap_reference stage) or load a dataset with GT",
        )
    sizes = {(v.height, v.width) for v in manifest.views}
    if len(sizes) != 1:
        raise BadInputError(f"views differ in size {sorted(sizes)}; evaluation needs one size", scene=sid)
    (image_hw,) = sizes
    cam_from_world = np.stack([np.asarray(v.gt.cam_from_world, dtype=np.float64) for v in manifest.views])
    K = np.stack([np.asarray(v.gt.K, dtype=np.float64) for v in manifest.views])

    depth = valid = None
    if with_depth and all(v.gt.depth_path is not None for v in manifest.views):
        pairs = [read_gt_depth(manifest, v) for v in manifest.views]
        depth = np.stack([d for d, _ in pairs])
        valid = np.stack([m for _, m in pairs])
    elif with_depth:
        masks = [read_gt_valid_mask(manifest, v) for v in manifest.views]
        if all(m is not None for m in masks):
            valid = np.stack(masks)
        logger.info("scene %s: no GT depth for some views; depth metrics unavailable", sid)

    points = mesh = None
    if with_geometry:
        points, mesh = read_gt_geometry(manifest)
    images = None
    if with_images:
        images = np.stack([read_image_rgb(manifest.resolve(v.image_path), scene=sid) for v in manifest.views])
    return GroundTruthScene(
        cam_from_world=cam_from_world, K=K, image_hw=image_hw, depth=depth, valid=valid,
        points=points, mesh=mesh, images=images,
    )  # fmt: skip
