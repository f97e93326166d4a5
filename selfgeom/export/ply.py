"""Fused point cloud of a prediction set: confident depth pixels of every view, back-projected, coloured,
voxel down-sampled, written as binary little-endian PLY (``x y z`` float32, ``red green blue`` uint8).

Pixels kept: finite positive depth and confidence at or above the ``keep_fraction`` quantile of
the scene's confidences (the top ``keep_fraction`` of pixels over all views; confidence scales
differ per model, a quantile does not). Down-sampling averages the points and colours in each
voxel (the voxel rule of :func:`selfgeom.eval.recon.voxel_down_sample`, Open3D's). The voxel edge
is ``voxel_fraction`` times the median kept depth, so it follows the model's length unit.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from selfgeom.errors import BadInputError, ShapeError
from selfgeom.eval.recon import voxel_down_sample
from selfgeom.geometry.camera import depth_to_world_points
from selfgeom.schemas.artifacts import atomic_write_bytes

logger = logging.getLogger(__name__)

__all__ = ["fused_point_cloud", "read_ply", "write_ply"]


def _voxel_colours(points: np.ndarray, colours: np.ndarray, voxel_size: float) -> np.ndarray:
    """Mean colour per voxel, rows in :func:`voxel_down_sample`'s order (sorted voxel index)."""
    origin = points.min(axis=0) - voxel_size * 0.5
    index = np.floor((points - origin) / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(index, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack([np.bincount(inverse, weights=colours[:, k], minlength=len(counts)) for k in range(3)], 1)
    return np.rint(sums / counts[:, None]).clip(0, 255).astype(np.uint8)


def fused_point_cloud(
    depth: np.ndarray,
    conf: np.ndarray,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    colours: np.ndarray | None = None,
    *,
    keep_fraction: float = 0.5,
    voxel_fraction: float = 0.005,
) -> tuple[np.ndarray, np.ndarray]:
    """``(points (P, 3) float64, colours (P, 3) uint8)`` of the confident pixels, voxel down-sampled.

    Args:
        depth, conf: ``(N, h, w)``; ``K (N, 3, 3)`` at ``(h, w)``; ``cam_from_world (N, 4, 4)``.
        colours: ``(N, h, w, 3)`` uint8 at the depth resolution (grey 128 without).
    """
    depth = np.asarray(depth, np.float64)
    conf = np.asarray(conf, np.float64)
    if depth.ndim != 3 or conf.shape != depth.shape:
        raise ShapeError(f"depth and conf must be equal (N, h, w), got {depth.shape} and {conf.shape}")
    if colours is not None and np.asarray(colours).shape != (*depth.shape, 3):
        raise ShapeError(f"colours must be {(*depth.shape, 3)}, got {np.asarray(colours).shape}")
    if not 0.0 < keep_fraction <= 1.0 or not voxel_fraction > 0.0:
        raise BadInputError(
            f"keep_fraction must be in (0, 1] and voxel_fraction > 0, got {keep_fraction}, {voxel_fraction}"
        )
    valid = np.isfinite(depth) & (depth > 0) & np.isfinite(conf)
    if not valid.any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    threshold = np.quantile(conf[valid], 1.0 - keep_fraction)
    keep = valid & (conf >= threshold)
    world = depth_to_world_points(
        torch.as_tensor(np.where(valid, depth, 0.0)),
        torch.as_tensor(np.asarray(K, np.float64)),
        torch.as_tensor(np.asarray(cam_from_world, np.float64)),
    ).numpy()
    points = world[keep]
    rgb = np.full((len(points), 3), 128.0) if colours is None else np.asarray(colours, np.float64)[keep]
    voxel = voxel_fraction * float(np.median(depth[keep]))
    down = voxel_down_sample(points, voxel)
    down_rgb = _voxel_colours(points, rgb, voxel)
    logger.debug("fused cloud: %d pixels -> %d points (voxel %.4g)", len(points), len(down), voxel)
    return down, down_rgb


def write_ply(path: str | Path, points: np.ndarray, colours: np.ndarray) -> Path:
    """Binary little-endian PLY of ``points (P, 3)`` (stored float32) and ``colours (P, 3)`` uint8; atomic."""
    points = np.asarray(points)
    colours = np.asarray(colours)
    if points.ndim != 2 or points.shape[1] != 3 or colours.shape != points.shape:
        raise ShapeError(f"points and colours must be (P, 3), got {points.shape} and {colours.shape}")
    vertex = np.empty(
        len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    for k, name in enumerate("xyz"):
        vertex[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertex[name] = colours[:, k]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    path = Path(path)
    atomic_write_bytes(path, header.encode("ascii") + vertex.tobytes())
    return path


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`write_ply` (only that exact layout): ``(points float32, colours uint8)``."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    header = data[:end].decode("ascii", errors="replace").splitlines() if end >= 0 else []
    counts = [line.split()[-1] for line in header if line.startswith("element vertex")]
    if end < 0 or not header or header[0] != "ply" or len(counts) != 1:
        raise BadInputError("not a PLY file written by selfgeom.export.ply", path=path)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex = np.frombuffer(data, dtype=dtype, count=int(counts[0]), offset=end + len(b"end_header\n"))
    points = np.stack([vertex[c] for c in "xyz"], 1)
    colours = np.stack([vertex[c] for c in ("red", "green", "blue")], 1)
    return points, colours
