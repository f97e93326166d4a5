"""Reconstruction metrics of the DA3 benchmark (protocol §3.2-3.4): depth preparation, TSDF
fusion, seeded mesh sampling, voxel down-sampling, accuracy / completeness / F-score.

Pipeline per scene and mode: predicted depth is resized to the fusion resolution
(:func:`resize_depth`), zeroed where GT depth is invalid or the prediction is non-finite, *then*
multiplied by the Sim(3) scale (:func:`prepare_depth`); the views are fused with Open3D's
``ScalableTSDFVolume`` (:func:`tsdf_fuse`, the tool the protocol uses); the mesh is sampled
(:func:`sample_mesh_points`); both clouds are voxel down-sampled (:func:`voxel_down_sample`) and
compared with exact nearest neighbours (:func:`reconstruction_metrics`).

Deviations from DA3 0.1.1, all deliberate:

- Mesh sampling is seeded (``numpy.random.default_rng``, area-weighted triangles, uniform
  barycentric coordinates) instead of Open3D's unseeded ``sample_points_uniformly``; DA3's own
  numbers move by about ±5e-4 F-score between re-samplings, ours are reproducible bit for bit.
  Triangles are put in a canonical order first, so the sample depends on the mesh, not on the
  order Open3D happens to emit it in.
- An empty fused mesh is reported (``empty_mesh = 1``, acc/comp inf, F-score 0); DA3 silently
  replaces it by 1M random points in [-1, 1]^3.
- A non-finite prediction is zeroed; DA3 multiplies by the mask, which leaves NaN (``inf * 0`` too).
  Open3D skips NaN depth exactly like 0, so the fused mesh is the same (checked by a test).

Intrinsics follow DA3: resizing scales row 0 of ``K`` by ``W/w`` and row 1 by ``H/h``
(:func:`scale_intrinsics_rows`), which is *not* the pixel-edge-exact rule of
:func:`selfgeom.geometry.camera.scale_intrinsics` (``c' = (c + 0.5) s - 0.5``): the principal
point differs by ``(s - 1) / 2`` output pixels (5.5 px for ETH3D's 12x upsampling), but it is what
the official numbers use.
Pixel convention for ``K``: centre-origin, the centre of the top-left pixel is (0, 0) (OpenCV,
as Open3D's ``PinholeCameraIntrinsic``).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from types import ModuleType

import cv2
import numpy as np
from scipy.spatial import cKDTree

from selfgeom.errors import GeometryError, ShapeError

logger = logging.getLogger(__name__)

__all__ = [
    "RECON_METRICS",
    "FusionTooLargeError",
    "TriangleMesh",
    "crop_to_aabb",
    "estimate_tsdf_blocks",
    "nearest_distances",
    "prepare_depth",
    "reconstruction_metrics",
    "require_open3d",
    "resize_depth",
    "sample_mesh_points",
    "scale_intrinsics_rows",
    "tsdf_fuse",
    "voxel_down_sample",
]

RECON_METRICS: tuple[str, ...] = ("acc", "comp", "overall", "precision", "recall", "fscore")


@dataclasses.dataclass(frozen=True)
class TriangleMesh:
    """``vertices (V, 3)`` float64 metres, ``triangles (F, 3)`` int64 vertex indices."""

    vertices: np.ndarray
    triangles: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(self.triangles, dtype=np.int64).reshape(-1, 3)
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ShapeError(f"triangle indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", f)

    @functools.cached_property
    def is_empty(self) -> bool:
        """No triangle with positive area."""
        return len(self.triangles) == 0 or not float(_triangle_areas(self).sum()) > 0.0


def resize_depth(depth: np.ndarray, out_hw: tuple[int, int], *, raw_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Resize model-resolution depth ``(N, h, w)`` to ``(N, *out_hw)``, float32.

    ``cv2.INTER_NEAREST`` to ``out_hw``; with ``raw_hw`` (ScanNet++), NEAREST to ``raw_hw`` then
    ``cv2.INTER_LINEAR`` to ``out_hw``. Values are not masked here.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 3:
        raise ShapeError(f"depth must be (N, h, w), got {depth.shape}")
    out = np.empty((len(depth), *out_hw), dtype=np.float32)
    for i, d in enumerate(depth):
        if raw_hw is None:
            out[i] = cv2.resize(d, (out_hw[1], out_hw[0]), interpolation=cv2.INTER_NEAREST)
        else:
            raw = cv2.resize(d, (raw_hw[1], raw_hw[0]), interpolation=cv2.INTER_NEAREST)
            out[i] = cv2.resize(raw, (out_hw[1], out_hw[0]), interpolation=cv2.INTER_LINEAR)
    return out


def prepare_depth(depth: np.ndarray, gt_valid: np.ndarray | None, scale: float) -> np.ndarray:
    """Zero invalid pixels, *then* multiply by ``scale`` (protocol §3.2), float32 ``(N, H, W)``.

    Invalid: ``~gt_valid`` or non-finite prediction; without a GT mask, non-finite or ``<= 0``.
    """
    depth = np.asarray(depth, dtype=np.float32)
    keep = np.isfinite(depth)
    if gt_valid is None:
        keep &= depth > 0
    else:
        gt_valid = np.asarray(gt_valid, dtype=bool)
        if gt_valid.shape != depth.shape:
            raise ShapeError(f"gt_valid {gt_valid.shape} must match the resized depth {depth.shape}")
        keep &= gt_valid
    out = np.where(keep, depth, np.float32(0.0))
    return (out * np.float32(scale)).astype(np.float32)


def scale_intrinsics_rows(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """DA3's resize rule: row 0 of ``K (N, 3, 3)`` times ``W/w``, row 1 times ``H/h``."""
    K = np.array(K, dtype=np.float64, copy=True)
    if K.ndim != 3 or K.shape[-2:] != (3, 3):
        raise ShapeError(f"K must be (N, 3, 3), got {K.shape}")
    K[:, 0, :] *= dst_hw[1] / src_hw[1]
    K[:, 1, :] *= dst_hw[0] / src_hw[0]
    return K


_OPEN3D_FIX = "pip install open3d==0.19.0 (on Debian also: apt-get install libusb-1.0-0)"


@functools.lru_cache(maxsize=1)
def require_open3d() -> ModuleType:
    """Import Open3D once and check that its ScalableTSDFVolume works.

    The probe fuses one fronto-parallel plane (a few ms): Open3D 0.20.0's CPU wheel returns an
    empty mesh for any input, which would otherwise be scored as "empty mesh" on every scene.
    """
    try:
        import open3d as o3d
    except ImportError as exc:
        raise ImportError(f"TSDF fusion needs Open3D: {_OPEN3D_FIX}") from exc
    integration = o3d.pipelines.integration
    volume = integration.ScalableTSDFVolume(
        voxel_length=0.02, sdf_trunc=0.06, color_type=integration.TSDFVolumeColorType.RGB8
    )
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.zeros((48, 64, 3), dtype=np.uint8)),
        o3d.geometry.Image(np.ones((48, 64), dtype=np.float32)),
        depth_scale=1.0,
        depth_trunc=10.0,
        convert_rgb_to_intensity=False,
    )
    volume.integrate(rgbd, o3d.camera.PinholeCameraIntrinsic(64, 48, 40.0, 40.0, 31.5, 23.5), np.eye(4))
    if len(volume.extract_triangle_mesh().triangles) == 0:
        raise ImportError(
            f"Open3D {o3d.__version__}: ScalableTSDFVolume fused a plain plane into an empty mesh "
            f"(known with the 0.20.0 wheel); {_OPEN3D_FIX}"
        )
    return o3d


_BLOCK_RES = 16
"""Open3D's ScalableTSDFVolume block edge in voxels (``volume_unit_resolution``)."""
_BLOCK_BYTES = _BLOCK_RES**3 * 20
"""Bytes per block: float TSDF + float weight + 3 float colour per voxel."""
_DEPTH_STRIDE = 4
"""Open3D allocates blocks from every 4th pixel (``depth_sampling_stride``)."""


class FusionTooLargeError(GeometryError):
    """The fused volume would need more memory than the preset allows."""


def estimate_tsdf_blocks(
    depth_m: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, *, voxel_length_m: float, depth_trunc_m: float
) -> int:
    """How many voxel blocks Open3D's ScalableTSDFVolume would touch for these depth maps.

    Counts the distinct ``16 * voxel_length_m`` cells hit by the back-projected points of every
    4th pixel (Open3D's sampling stride), ignoring the truncation band (a lower bound).
    """
    size = _BLOCK_RES * float(voxel_length_m)
    per_view = []
    for i in range(len(depth_m)):
        d = depth_m[i, ::_DEPTH_STRIDE, ::_DEPTH_STRIDE].astype(np.float64)
        v, u = np.nonzero((d > 0) & (d < depth_trunc_m) & np.isfinite(d))
        if len(u) == 0:
            continue
        z = d[v, u]
        x = ((u * _DEPTH_STRIDE) - K[i, 0, 2]) / K[i, 0, 0] * z
        y = ((v * _DEPTH_STRIDE) - K[i, 1, 2]) / K[i, 1, 1] * z
        R, t = cam_from_world[i, :3, :3], cam_from_world[i, :3, 3]
        world = (np.stack([x, y, z], axis=1) - t) @ R  # R^T (p - t)
        per_view.append(np.unique(np.floor(world / size).astype(np.int64), axis=0))
    return len(np.unique(np.concatenate(per_view), axis=0)) if per_view else 0


def tsdf_fuse(
    depth_m: np.ndarray,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    *,
    voxel_length_m: float,
    sdf_trunc_m: float,
    depth_trunc_m: float,
    images: np.ndarray | None = None,
    max_blocks: int | None = None,
) -> TriangleMesh:
    """Fuse z-depth maps into Open3D's ``ScalableTSDFVolume`` (RGB8) and extract the mesh.

    Exactly DA3's ``fuse_depth_to_tsdf``: ``depth_scale=1``, ``depth_trunc=depth_trunc_m``,
    ``PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)`` (skew ignored), ``integrate(rgbd, K, w2c)``.
    Colour does not change the geometry; without ``images`` a black image is used.

    Args:
        depth_m: ``(N, H, W)`` metres, 0 = no measurement.
        K: ``(N, 3, 3)`` pixels at ``(H, W)``.
        cam_from_world: ``(N, 4, 4)`` or ``(N, 3, 4)``.
        images: optional ``(N, H, W, 3)`` uint8 RGB.
        max_blocks: refuse (:class:`FusionTooLargeError`) inputs that would allocate more voxel
            blocks than this (see :func:`estimate_tsdf_blocks`); DA3 has no such guard.
    """
    o3d = require_open3d()
    depth_m = np.asarray(depth_m, dtype=np.float32)
    K = np.asarray(K, dtype=np.float64)
    poses = np.asarray(cam_from_world, dtype=np.float64)
    if (
        depth_m.ndim != 3
        or K.shape != (len(depth_m), 3, 3)
        or poses.shape[0] != len(depth_m)
        or poses.shape[1:] not in ((4, 4), (3, 4))
    ):
        raise ShapeError(
            f"tsdf_fuse needs depth (N, H, W), K (N, 3, 3), cam_from_world (N, 4|3, 4); got "
            f"{depth_m.shape}, {K.shape}, {poses.shape}"
        )
    n, h, w = depth_m.shape
    if images is not None and np.asarray(images).shape != (n, h, w, 3):
        raise ShapeError(f"images must be (N, H, W, 3) = {(n, h, w, 3)}, got {np.asarray(images).shape}")
    if max_blocks is not None:
        blocks = estimate_tsdf_blocks(depth_m, K, poses, voxel_length_m=voxel_length_m, depth_trunc_m=depth_trunc_m)
        if blocks > max_blocks:
            raise FusionTooLargeError(
                f"the depth maps would allocate about {blocks} TSDF blocks of {_BLOCK_RES}^3 voxels "
                f"(limit {max_blocks}, ~{_BLOCK_BYTES * blocks / 2**30:.1f} GiB): the surfaces are scattered "
                "far beyond a coherent scene (e.g. wildly wrong depth or scale)"
            )
    integration = o3d.pipelines.integration
    volume = integration.ScalableTSDFVolume(
        voxel_length=float(voxel_length_m),
        sdf_trunc=float(sdf_trunc_m),
        color_type=integration.TSDFVolumeColorType.RGB8,
    )
    black = np.zeros((h, w, 3), dtype=np.uint8)
    for i in range(n):
        w2c = np.eye(4)
        w2c[:3, :4] = poses[i, :3, :4]
        color = black if images is None else np.ascontiguousarray(images[i], dtype=np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(color),
            o3d.geometry.Image(np.ascontiguousarray(depth_m[i])),
            depth_scale=1.0,
            depth_trunc=float(depth_trunc_m),
            convert_rgb_to_intensity=False,
        )
        intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2])
        volume.integrate(rgbd, intrinsic, w2c)
    mesh = volume.extract_triangle_mesh()
    return TriangleMesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles))


def _triangle_areas(mesh: TriangleMesh) -> np.ndarray:
    v = mesh.vertices[mesh.triangles]  # (F, 3, 3)
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def sample_mesh_points(mesh: TriangleMesh, num_points: int, seed: int | np.random.SeedSequence) -> np.ndarray:
    """``num_points`` points uniform over the mesh surface, seeded; ``(0, 3)`` for an empty mesh.

    Triangles are sorted by centroid (lexicographic x, y, z) so that the result does not depend
    on triangle order; each point picks a triangle with probability proportional to its area and
    barycentric coordinates ``(1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2)``.
    """
    if num_points < 0:
        raise ValueError(f"num_points must be >= 0, got {num_points}")
    if mesh.is_empty:
        return np.zeros((0, 3), dtype=np.float64)
    tri = mesh.vertices[mesh.triangles]  # (F, 3, 3)
    centroid = tri.mean(axis=1)
    tri = tri[np.lexsort((centroid[:, 2], centroid[:, 1], centroid[:, 0]))]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cdf = np.cumsum(areas)
    rng = np.random.default_rng(seed)
    pick = np.searchsorted(cdf, rng.random(num_points) * cdf[-1], side="right")
    pick = np.minimum(pick, len(tri) - 1)
    r = rng.random((num_points, 2))
    sq = np.sqrt(r[:, :1])
    a, b, c = 1.0 - sq, sq * (1.0 - r[:, 1:]), sq * r[:, 1:]
    t = tri[pick]
    return a * t[:, 0] + b * t[:, 1] + c * t[:, 2]


def voxel_down_sample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Open3D's ``PointCloud.voxel_down_sample``: the mean of the points in each voxel.

    The grid origin is ``min_bound - voxel_size / 2`` and a point's voxel is
    ``floor((p - origin) / voxel_size)``. Sums run in input order in float64, as Open3D's
    accumulator. Output rows are sorted by voxel index (Open3D's order is its hash map's).

    Args:
        points: ``(P, 3)``.

    Returns:
        ``(Q, 3)`` float64, ``Q`` = number of occupied voxels.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"points must be (P, 3), got {pts.shape}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if len(pts) == 0:
        return np.zeros((0, 3), dtype=np.float64)
    origin = pts.min(axis=0) - voxel_size * 0.5
    index = np.floor((pts - origin) / voxel_size).astype(np.int64)
    extent = [int(e) + 1 for e in index.max(axis=0)]
    if extent[0] * extent[1] * extent[2] < 2**62:
        key = (index[:, 0] * extent[1] + index[:, 1]) * extent[2] + index[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(index, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack([np.bincount(inverse, weights=pts[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return sums / counts[:, None]


def crop_to_aabb(points: np.ndarray, reference: np.ndarray, margin_m: float) -> np.ndarray:
    """Points of ``points (P, 3)`` inside the bounding box of ``reference`` ± ``margin_m`` (inclusive)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ref = np.asarray(reference, dtype=np.float64).reshape(-1, 3)
    if len(ref) == 0:
        return pts[:0]
    lo, hi = ref.min(axis=0) - margin_m, ref.max(axis=0) + margin_m
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    return pts[inside]


def nearest_distances(reference: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance from each ``query`` point to its nearest ``reference`` point."""
    if len(reference) == 0 or len(query) == 0:
        return np.zeros((0,), dtype=np.float64)
    distances, _ = cKDTree(reference).query(query, k=1, workers=-1)
    return np.asarray(distances, dtype=np.float64).reshape(-1)


def reconstruction_metrics(
    pred_points: np.ndarray,
    gt_points: np.ndarray,
    *,
    threshold_m: float,
    voxel_m: float | None,
    crop_margin_m: float | None = None,
) -> dict[str, float]:
    """DA3's ``evaluate_3d_reconstruction`` on point arrays (protocol §3.4).

    Optional crop of the prediction to the GT box ± ``crop_margin_m`` (ScanNet++, before
    down-sampling), voxel down-sampling of both clouds, then ``acc`` = mean pred->GT distance,
    ``comp`` = mean GT->pred distance, ``overall`` = their mean, ``precision``/``recall`` = share of
    distances strictly below ``threshold_m``, ``fscore`` = 2PR/(P+R) (0 when P+R = 0). An empty
    cloud gives inf distances and zero P/R/F. Also returns the point counts after down-sampling.
    """
    pred = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if crop_margin_m is not None:
        pred = crop_to_aabb(pred, gt, crop_margin_m)
    if voxel_m is not None and voxel_m > 0:
        pred = voxel_down_sample(pred, voxel_m)
        gt = voxel_down_sample(gt, voxel_m)
    counts = {"num_pred_points": float(len(pred)), "num_gt_points": float(len(gt))}
    if len(pred) == 0 or len(gt) == 0:
        inf = float("inf")
        return {"acc": inf, "comp": inf, "overall": inf, "precision": 0.0, "recall": 0.0, "fscore": 0.0, **counts}
    d_pred_to_gt = nearest_distances(gt, pred)
    d_gt_to_pred = nearest_distances(pred, gt)
    acc = float(np.mean(d_pred_to_gt))
    comp = float(np.mean(d_gt_to_pred))
    precision = float(np.mean((d_pred_to_gt < threshold_m).astype(float)))
    recall = float(np.mean((d_gt_to_pred < threshold_m).astype(float)))
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "acc": acc,
        "comp": comp,
        "overall": (acc + comp) / 2,
        "precision": precision,
        "recall": recall,
        "fscore": fscore,
        **counts,
    }
