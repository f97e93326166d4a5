"""Camera trajectories: hand-held walks, orbits and look-around rotations.

Poses are ``cam_from_world`` ``(V, 4, 4)`` float64 with OpenCV camera axes (x right, y down,
z forward) in a world frame with z up. Random draws come from a ``numpy.random.Generator``;
angles are computed with Python's ``math`` on scalars.

Orbit and look-around trajectories span relative rotations from 0 to 180 degrees; among a few
seeded jitter draws they keep the one that populates the most SO(3) bins (15 degree bins, the last
one open-ended at 135 degrees: the bins used by FAN view sampling).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
import torch

from selfgeom.errors import GeometryError
from selfgeom.geometry.camera import camera_centers
from selfgeom.geometry.so3 import axis_angle_to_rotmat, geodesic_angle_rad

logger = logging.getLogger(__name__)

__all__ = [
    "ROTATION_BIN_DEG",
    "ROTATION_N_BINS",
    "look_around",
    "look_at",
    "orbit",
    "rotation_bins",
    "walk",
]

ROTATION_BIN_DEG = 15.0
ROTATION_N_BINS = 10
"""Bins ``[0, 15), [15, 30), ..., [120, 135), [135, 180]`` of pairwise relative rotation."""

_ATTEMPTS = 24


def look_at(
    eye: tuple[float, float, float],
    target: tuple[float, float, float],
    *,
    roll_rad: float = 0.0,
) -> torch.Tensor:
    """``cam_from_world`` ``(4, 4)`` float64 of a camera at ``eye`` looking at ``target``.

    The image x axis is horizontal (world z up) before the roll about the optical axis.

    Raises:
        GeometryError: when ``eye == target`` or the view direction is vertical.
    """
    e = torch.tensor(eye, dtype=torch.float64)
    forward = torch.tensor(target, dtype=torch.float64) - e
    norm = torch.linalg.vector_norm(forward)
    if norm < 1e-9:
        raise GeometryError(f"look_at: eye and target coincide at {eye}")
    forward = forward / norm
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    right = torch.linalg.cross(forward, up)
    if torch.linalg.vector_norm(right) < 1e-6:
        raise GeometryError("look_at: the view direction is vertical; the image x axis is undefined")
    right = right / torch.linalg.vector_norm(right)
    down = torch.linalg.cross(forward, right)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    R = torch.stack([c * right + s * down, -s * right + c * down, forward])
    return _pose(R, e)


def _pose(R: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = -(R @ centre)
    return T


def _jitter(T: torch.Tensor, rng: np.random.Generator, rot_deg: float, pos_m: float) -> torch.Tensor:
    """Hand-held shake: a small camera-frame rotation and a centre offset (Gaussian, std given)."""
    R = T[:3, :3]
    centre = camera_centers(T[None])[0] + torch.tensor(rng.normal(0.0, pos_m, size=3), dtype=torch.float64)
    rotvec = torch.tensor(rng.normal(0.0, math.radians(rot_deg), size=3), dtype=torch.float64)
    return _pose(axis_angle_to_rotmat(rotvec) @ R, centre)


def rotation_bins(cam_from_world: torch.Tensor) -> torch.Tensor:
    """Pair counts per SO(3) bin of the relative rotation over all pairs ``i < j``.

    Args:
        cam_from_world: ``(V, 4, 4)`` or ``(V, 3, 4)``.

    Returns:
        ``(ROTATION_N_BINS,)`` int64 counts; bin ``b`` holds angles in
        ``[15 b, 15 (b + 1))`` degrees, the last bin everything from 135 degrees on.
    """
    R = cam_from_world[:, :3, :3]
    i, j = torch.triu_indices(R.shape[0], R.shape[0], offset=1)
    deg = torch.rad2deg(geodesic_angle_rad(R[i], R[j]))
    idx = torch.floor(deg / ROTATION_BIN_DEG).to(torch.int64).clamp(0, ROTATION_N_BINS - 1)
    return torch.bincount(idx, minlength=ROTATION_N_BINS)


def _best_draw(draw: Callable[[], list[torch.Tensor]], n_views: int) -> torch.Tensor:
    """Up to ``_ATTEMPTS`` trajectories from ``draw``, stopping at one that fills every rotation
    bin (at once for fewer than 6 views); the one filling the most bins (the first on ties)."""
    draws = []
    for _ in range(_ATTEMPTS):
        draws.append(torch.stack(draw()))
        if bool((rotation_bins(draws[-1]) > 0).all()) or n_views < 6:
            break
    scores = [int((rotation_bins(T) > 0).sum()) for T in draws]
    best = int(np.argmax(scores))
    logger.debug("trajectory bin coverage %s, kept draw %d", scores, best)
    return draws[best]


def orbit(
    rng: np.random.Generator,
    n_views: int,
    *,
    centre: tuple[float, float, float],
    radius_m: float,
    height_m: tuple[float, float],
    rot_jitter_deg: float,
    pos_jitter_m: float,
) -> torch.Tensor:
    """Cameras on a full circle around ``centre`` (look-at target), with varying heights.

    Azimuths are evenly spaced plus up to +-45% of a step of jitter; radii vary by +-10%.
    """

    def draw() -> list[torch.Tensor]:
        yaw0 = rng.uniform(0.0, 2 * math.pi)
        step = 2 * math.pi / n_views
        phase, cycles = rng.uniform(0, 2 * math.pi), int(rng.integers(1, 4))
        poses = []
        for k in range(n_views):
            yaw = yaw0 + k * step + rng.uniform(-0.45, 0.45) * step
            r = radius_m * rng.uniform(0.9, 1.1)
            mid, amp = 0.5 * (height_m[0] + height_m[1]), 0.5 * (height_m[1] - height_m[0])
            h = mid + amp * (0.7 * math.sin(cycles * 2 * math.pi * k / n_views + phase) + 0.3 * rng.uniform(-1, 1))
            eye = (centre[0] + r * math.cos(yaw), centre[1] + r * math.sin(yaw), h)
            tgt = tuple(c + rng.normal(0.0, 0.08 * radius_m) for c in centre)
            T = look_at(eye, tgt, roll_rad=math.radians(rng.normal(0.0, 3.0)))  # type: ignore[arg-type]
            poses.append(_jitter(T, rng, rot_jitter_deg, pos_jitter_m))
        return poses

    return _best_draw(draw, n_views)


def look_around(
    rng: np.random.Generator,
    n_views: int,
    *,
    position: tuple[float, float, float],
    pitch_deg: tuple[float, float],
    rot_jitter_deg: float,
    pos_jitter_m: float,
) -> torch.Tensor:
    """A camera standing roughly at ``position``, turning once around (yaw 0-360 degrees).

    The centre wobbles by ``pos_jitter_m`` (a hand-held camera, a few centimetres), so views share
    almost no baseline.
    """

    def draw() -> list[torch.Tensor]:
        yaw0 = rng.uniform(0.0, 2 * math.pi)
        step = 2 * math.pi / n_views
        poses = []
        for k in range(n_views):
            yaw = yaw0 + k * step + rng.uniform(-0.4, 0.4) * step
            pitch = math.radians(rng.uniform(*pitch_deg))
            eye = tuple(p + rng.normal(0.0, pos_jitter_m) for p in position)
            d = (math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch))
            tgt = (eye[0] + d[0], eye[1] + d[1], eye[2] + d[2])
            T = look_at(eye, tgt, roll_rad=math.radians(rng.normal(0.0, 3.0)))  # type: ignore[arg-type]
            poses.append(_jitter(T, rng, rot_jitter_deg, 0.0))
        return poses

    return _best_draw(draw, n_views)


def walk(
    rng: np.random.Generator,
    n_views: int,
    *,
    centre: tuple[float, float],
    radius_m: tuple[float, float],
    height_m: tuple[float, float],
    arc_deg: float,
    inward_deg: float,
    rot_jitter_deg: float,
    pos_jitter_m: float,
) -> torch.Tensor:
    """A hand-held walk along a wobbly elliptic arc of ``arc_deg`` around ``centre``.

    The camera looks along the walking direction turned ``inward_deg`` towards the centre, with
    a slow head sway (yaw +-15 degrees, pitch), a small bob, and per-frame jitter.
    """
    s0 = rng.uniform(0.0, 2 * math.pi)
    arc = math.radians(arc_deg)
    direction = 1.0 if rng.uniform() < 0.5 else -1.0
    sway_phase, bob_phase, wobble_phase = rng.uniform(0, 2 * math.pi, size=3)
    h_mid = rng.uniform(*height_m)
    poses = []
    for k in range(n_views):
        u = k / max(n_views - 1, 1)
        s = s0 + direction * arc * u
        wobble = 1.0 + 0.08 * math.sin(3 * s + wobble_phase)
        x = centre[0] + radius_m[0] * wobble * math.cos(s)
        y = centre[1] + radius_m[1] * wobble * math.sin(s)
        h = h_mid + 0.03 * math.sin(2 * math.pi * 4 * u + bob_phase)
        tangent = math.atan2(direction * radius_m[1] * math.cos(s), -direction * radius_m[0] * math.sin(s))
        to_centre = math.atan2(centre[1] - y, centre[0] - x)
        turn = (to_centre - tangent + math.pi) % (2 * math.pi) - math.pi
        yaw = tangent + math.copysign(min(abs(turn), math.radians(inward_deg)), turn)
        yaw += math.radians(15.0) * math.sin(2 * math.pi * 1.5 * u + sway_phase)
        pitch = math.radians(-8.0 + 6.0 * math.sin(2 * math.pi * u + bob_phase))
        d = (math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch))
        T = look_at((x, y, h), (x + d[0], y + d[1], h + d[2]))
        poses.append(_jitter(T, rng, rot_jitter_deg, pos_jitter_m))
    return torch.stack(poses)
