"""Analytic test scenes for the evaluation tests: planar rectangles rendered by exact ray casting.

Every rectangle is seen whole by at least one camera, so the GT mesh is exactly the surface the
depth maps observe and a perfect prediction must reach precision = recall = 1.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from selfgeom.eval.recon import TriangleMesh


@dataclasses.dataclass(frozen=True)
class Rectangle:
    """``{origin + u * edge_u + v * edge_v : u, v in [0, 1]}``."""

    origin: np.ndarray
    edge_u: np.ndarray
    edge_v: np.ndarray


def corner_room(size_m: float = 2.0, height_m: float = 1.5) -> list[Rectangle]:
    """Floor ``z = 0`` and two walls ``x = 0``, ``y = 0`` meeting in a corner (world z up)."""
    o = np.zeros(3)
    ex, ey, ez = np.eye(3)
    return [
        Rectangle(o, size_m * ex, size_m * ey),
        Rectangle(o, size_m * ey, height_m * ez),
        Rectangle(o, size_m * ex, height_m * ez),
    ]


def rectangles_mesh(rects: list[Rectangle]) -> TriangleMesh:
    vertices, triangles = [], []
    for k, r in enumerate(rects):
        vertices += [r.origin, r.origin + r.edge_u, r.origin + r.edge_u + r.edge_v, r.origin + r.edge_v]
        triangles += [[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]]
    return TriangleMesh(np.array(vertices), np.array(triangles))


def look_at_cam_from_world(
    eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """OpenCV camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    up = np.asarray(up, dtype=float)
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def orbit_cameras(n: int, *, radius_m: float = 4.2, target=(0.8, 0.8, 0.5), seed: int = 0) -> np.ndarray:
    """``(n, 4, 4)`` cam_from_world on an arc in the open quadrant, heights varying (non-collinear)."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        a = np.deg2rad(20 + 50 * k / max(n - 1, 1))
        eye = np.array(
            [radius_m * np.cos(a), radius_m * np.sin(a), 1.4 + 0.5 * np.sin(3 * a) + 0.05 * rng.standard_normal()]
        )
        poses.append(look_at_cam_from_world(eye, np.asarray(target, dtype=float)))
    return np.stack(poses)


def intrinsics(height: int, width: int, focal_px: float) -> np.ndarray:
    return np.array([[focal_px, 0.0, (width - 1) / 2], [0.0, focal_px, (height - 1) / 2], [0.0, 0.0, 1.0]])


def render_depth(rects: list[Rectangle], K: np.ndarray, cam_from_world: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Exact z-depth ``(H, W)`` of the nearest rectangle hit at each centre-origin pixel; 0 = miss."""
    H, W = hw
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -R.T @ t
    rays = rays_cam @ R  # world directions with unit z in the camera frame
    depth = np.full((H, W), np.inf)
    for r in rects:
        normal = np.cross(r.edge_u, r.edge_v)
        denom = rays @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            z = ((r.origin - centre) @ normal) / denom
        hit = centre + z[..., None] * rays - r.origin
        gram = np.array([[r.edge_u @ r.edge_u, r.edge_u @ r.edge_v], [r.edge_u @ r.edge_v, r.edge_v @ r.edge_v]])
        uv = np.linalg.solve(gram, np.stack([hit @ r.edge_u, hit @ r.edge_v], axis=-1)[..., None])[..., 0]
        inside = (z > 1e-6) & np.all((uv >= 0) & (uv <= 1), axis=-1)
        depth = np.where(inside & (z < depth), z, depth)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def rectangles_fully_visible(rects: list[Rectangle], K: np.ndarray, poses: np.ndarray, hw: tuple[int, int]) -> bool:
    """Each rectangle has all four corners inside the image of at least one camera."""
    H, W = hw
    for r in rects:
        corners = np.stack([r.origin, r.origin + r.edge_u, r.origin + r.edge_u + r.edge_v, r.origin + r.edge_v])
        seen = False
        for T in poses:
            pc = corners @ T[:3, :3].T + T[:3, 3]
            uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            if np.all(pc[:, 2] > 0) and np.all((uv >= 0) & (uv <= [W - 1, H - 1])):
                seen = True
        if not seen:
            return False
    return True


BOX_SIZE_M = (2.0, 1.6, 1.2)


def closed_box(size_m: tuple[float, float, float] = BOX_SIZE_M) -> list[Rectangle]:
    """The six inner faces of the box ``[0, X] x [0, Y] x [0, Z]``: every ray from inside hits a
    face, so the fused surface has no open boundary."""
    X, Y, Z = size_m
    ex, ey, ez = np.eye(3)
    o = np.zeros(3)
    return [
        Rectangle(o, Y * ey, Z * ez),
        Rectangle(X * ex, Y * ey, Z * ez),
        Rectangle(o, X * ex, Z * ez),
        Rectangle(Y * ey, X * ex, Z * ez),
        Rectangle(o, X * ex, Y * ey),
        Rectangle(Z * ez, X * ex, Y * ey),
    ]


def box_cameras(size_m: tuple[float, float, float] = BOX_SIZE_M, margin_m: float = 0.05) -> np.ndarray:
    """``(8, 4, 4)``: one camera near each face centre looking at the opposite face (so each face
    is seen whole with a half field of view of ~47 x 39 deg), plus two oblique views."""
    X, Y, Z = size_m
    c = np.array([X, Y, Z]) / 2
    poses = []
    for axis in range(3):
        for side in (0, 1):
            eye = c.copy()
            eye[axis] = margin_m if side == 0 else size_m[axis] - margin_m
            target = c.copy()
            target[axis] = size_m[axis] - eye[axis]
            up = np.array([0.0, 0.0, 1.0]) if axis != 2 else np.array([0.0, 1.0, 0.0])
            poses.append(look_at_cam_from_world(eye, target, up))
    poses.append(look_at_cam_from_world(np.array([0.2 * X, 0.2 * Y, 0.8 * Z]), np.array([0.8 * X, 0.7 * Y, 0.2 * Z])))
    poses.append(
        look_at_cam_from_world(np.array([0.85 * X, 0.25 * Y, 0.3 * Z]), np.array([0.2 * X, 0.8 * Y, 0.75 * Z]))
    )
    return np.stack(poses)
