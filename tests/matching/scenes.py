"""Self-contained synthetic test scenes with exact ground truth.

- :func:`noise_texture`: band-limited random texture (SIFT-friendly).
- :func:`homography_pair`: a textured image and its warp by a known homography; GT ``x_j = H x_i``
  (cv2.warpPerspective maps source pixel ``x`` to ``H x``, both centre-origin).
- :class:`BoxRoom`: the inside of a textured box; analytic z-depth by ray-plane intersection,
  images by texture lookup; cameras from :func:`look_at` on an orbit.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import torch


def noise_texture(h: int, w: int, seed: int, sigmas: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)) -> np.ndarray:
    """``(h, w)`` uint8 texture: sum of Gaussian-blurred white noise at several scales."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w), np.float32)
    for s in sigmas:
        n = rng.standard_normal((h, w)).astype(np.float32)
        b = cv2.GaussianBlur(n, (0, 0), s)
        acc += b / (b.std() + 1e-6)
    acc = (acc - acc.mean()) / (acc.std() + 1e-6)
    return np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)


def homography_pair(h: int = 240, w: int = 320, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(image_i, image_j, H)`` with ``x_j = H x_i`` (mild rotation, scale and perspective)."""
    tex = noise_texture(h, w, seed)
    a = math.radians(8.0)
    c = np.array([w / 2, h / 2])
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) * 0.92
    H = np.eye(3)
    H[:2, :2] = R
    H[:2, 2] = c - R @ c + np.array([6.0, -4.0])
    H[2, :2] = [2e-4, -1.5e-4]
    warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return tex, warped, H


def apply_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1) @ H.T
    return p[:, :2] / p[:, 2:3]


def look_at(center: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``cam_from_world`` 4x4 (OpenCV axes) of a camera at ``center`` looking at ``target``."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world = cam_from_world rotation
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


@dataclasses.dataclass
class BoxRoom:
    """Inside of the box ``[-ax, ax] x [-ay, ay] x [-az, az]`` with a texture on each of 6 walls."""

    half: tuple[float, float, float] = (4.0, 3.0, 1.5)
    tex_px_per_m: float = 96.0
    seed: int = 0

    def __post_init__(self) -> None:
        self._tex = {}
        for k, (axis, sign) in enumerate([(a, s) for a in range(3) for s in (-1, 1)]):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            th = int(2 * self.half[v_ax] * self.tex_px_per_m) + 2
            tw = int(2 * self.half[u_ax] * self.tex_px_per_m) + 2
            self._tex[(axis, sign)] = (u_ax, v_ax, noise_texture(th, tw, self.seed * 10 + k))

    def _rays(self, K: np.ndarray, cam_from_world: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        h, w = hw
        v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        d_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        return -R.T @ t, d_cam @ R  # origin (3,), world directions (h, w, 3) with cam z = 1

    def depth(self, K: np.ndarray, cam_from_world: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
        """``(h, w)`` float32 z-depth (the ray parameter, since the camera-frame direction has z = 1)."""
        return self._hit(K, cam_from_world, hw)[0].astype(np.float32)

    def _hit(
        self, K: np.ndarray, cam_from_world: np.ndarray, hw: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        o, d = self._rays(K, cam_from_world, hw)
        best = np.full(d.shape[:2], np.inf)
        wall = np.full(d.shape[:2], -1)
        for k, (axis, sign) in enumerate(self._tex):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (sign * self.half[axis] - o[axis]) / d[..., axis]
            better = (t > 1e-6) & (t < best)
            best = np.where(better, t, best)
            wall = np.where(better, k, wall)
        return best, wall, o + best[..., None] * d

    def render(self, K: np.ndarray, cam_from_world: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
        """``(h, w, 3)`` uint8 image (gray texture in three channels)."""
        _, wall, p = self._hit(K, cam_from_world, hw)
        out = np.zeros(wall.shape, np.uint8)
        for k, (u_ax, v_ax, tex) in enumerate(self._tex.values()):
            sel = wall == k
            if not sel.any():
                continue
            mu = ((p[..., u_ax] + self.half[u_ax]) * self.tex_px_per_m).astype(np.float32)
            mv = ((p[..., v_ax] + self.half[v_ax]) * self.tex_px_per_m).astype(np.float32)
            img = cv2.remap(tex, mu, mv, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            out[sel] = img[sel]
        return np.repeat(out[..., None], 3, axis=2)


def orbit_cameras(n: int, radius: float = 1.5, seed: int = 0, z_jitter: float = 0.2) -> np.ndarray:
    """``(n, 4, 4)`` cameras on a circle around the room centre, each looking outward at the walls
    (heading = azimuth + small noise), so neighbours overlap and opposite views do not."""
    rng = np.random.default_rng(seed)
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n
        c = np.array([radius * math.cos(a), radius * math.sin(a), rng.uniform(-z_jitter, z_jitter)])
        head = a + rng.uniform(-0.15, 0.15)
        target = c + np.array([math.cos(head), math.sin(head), rng.uniform(-0.1, 0.1)])
        cams.append(look_at(c, target))
    return np.stack(cams)


def intrinsics(hw: tuple[int, int], f: float) -> np.ndarray:
    h, w = hw
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def perturb_cameras(T: np.ndarray, rot_deg: float, trans_m: float, seed: int) -> np.ndarray:
    """Cameras with random rotation (axis-angle, ``rot_deg`` std) and centre noise (``trans_m`` std)."""
    rng = np.random.default_rng(seed)
    out = T.copy()
    for k in range(T.shape[0]):
        rvec = rng.standard_normal(3) * math.radians(rot_deg)
        dR, _ = cv2.Rodrigues(rvec)
        R = dR @ T[k, :3, :3]
        c = -T[k, :3, :3].T @ T[k, :3, 3] + rng.standard_normal(3) * trans_m
        out[k, :3, :3] = R
        out[k, :3, 3] = -R @ c
    return out


def t64(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).double()
