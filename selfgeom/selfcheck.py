"""Numerical self-check of the geometry core on a random synthetic two-view scene.

:func:`run_selfcheck` takes well under a second on a CPU and is what the CLI prints to show
that an installation computes geometry correctly (float64; each check compares a measured
maximum error with a tolerance a few orders of magnitude above float64 round-off).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

from selfgeom.geometry.camera import (
    camera_centers,
    intrinsics_from_params,
    invert_pose,
    project_points,
    to_homogeneous_pose,
    transform_points,
    unproject_pixels,
)
from selfgeom.geometry.epipolar import (
    essential_from_poses,
    fundamental_from_poses,
    reproject_pixels,
    sampson_distance,
)
from selfgeom.geometry.so3 import (
    axis_angle_to_rotmat,
    geodesic_angle_rad,
    quat_xyzw_to_rotmat,
    rotmat_to_quat_xyzw,
)

logger = logging.getLogger(__name__)

__all__ = ["CheckResult", "TwoViewScene", "make_two_view_scene", "run_selfcheck"]


@dataclass(frozen=True, kw_only=True)
class CheckResult:
    """One self-check: the largest error measured, the tolerance, and the verdict."""

    name: str
    max_error: float
    tolerance: float
    unit: str
    passed: bool


@dataclass(frozen=True, kw_only=True)
class TwoViewScene:
    """Two cameras observing the same points; every point is in front of both cameras.

    Shapes: ``K_* (3, 3)``, ``cam_from_world_* (4, 4)``, ``points_world (N, 3)``,
    ``uv_* (N, 2)`` (centre-origin px), ``depth_* (N,)`` (z-depth).
    """

    K_i: torch.Tensor
    K_j: torch.Tensor
    cam_from_world_i: torch.Tensor
    cam_from_world_j: torch.Tensor
    points_world: torch.Tensor
    uv_i: torch.Tensor
    uv_j: torch.Tensor
    depth_i: torch.Tensor
    depth_j: torch.Tensor


def _uniform(
    g: torch.Generator, shape: tuple[int, ...], lo: float, hi: float, dtype: torch.dtype
) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=g, dtype=dtype)


def make_two_view_scene(
    generator: torch.Generator, n_points: int = 64, dtype: torch.dtype = torch.float64
) -> TwoViewScene:
    """Random two-view scene: points in the cube ``[-1, 1]^3``, cameras about 4 units away
    (rotations up to ~0.5 rad, a sideways baseline of 0.5-1.5 units), focal lengths 300-800 px,
    principal points near the centre of a 640x480 image, distinct per camera."""

    def random_K() -> torch.Tensor:
        f = _uniform(generator, (2,), 300.0, 800.0, dtype)
        c = torch.tensor([319.5, 239.5], dtype=dtype) + _uniform(
            generator, (2,), -20, 20, dtype
        )
        return intrinsics_from_params(f[0], f[1], c[0], c[1])

    def random_pose(baseline: float) -> torch.Tensor:
        R = axis_angle_to_rotmat(_uniform(generator, (3,), -0.3, 0.3, dtype))
        t = torch.tensor([baseline, 0.0, 4.0], dtype=dtype) + _uniform(
            generator, (3,), -0.2, 0.2, dtype
        )
        return to_homogeneous_pose(torch.cat([R, t[:, None]], dim=-1))

    side = float(_uniform(generator, (), 0.5, 1.5, dtype))
    K_i, K_j = random_K(), random_K()
    T_i, T_j = random_pose(-side / 2), random_pose(side / 2)
    points = _uniform(generator, (n_points, 3), -1.0, 1.0, dtype)
    uv_i, z_i = project_points(transform_points(T_i, points), K_i)
    uv_j, z_j = project_points(transform_points(T_j, points), K_j)
    return TwoViewScene(
        K_i=K_i,
        K_j=K_j,
        cam_from_world_i=T_i,
        cam_from_world_j=T_j,
        points_world=points,
        uv_i=uv_i,
        uv_j=uv_j,
        depth_i=z_i,
        depth_j=z_j,
    )


def _result(name: str, error: torch.Tensor, tolerance: float, unit: str) -> CheckResult:
    value = float(error.max())
    passed = math.isfinite(value) and value <= tolerance
    if not passed:
        logger.warning(
            "self-check %s failed: %.3g %s > %.3g", name, value, unit, tolerance
        )
    return CheckResult(
        name=name, max_error=value, tolerance=tolerance, unit=unit, passed=passed
    )


def run_selfcheck(seed: int = 0) -> list[CheckResult]:
    """Run the geometry self-checks on a scene drawn from ``seed``.

    Checks (float64): project/unproject round trip; pose inverse; quaternion round trip;
    geodesic angle of rotations of known angle (0, pi/2, pi, random); Sampson distance and
    reprojection error of exact correspondences (both zero in exact arithmetic); and, without
    any 8-point estimate, that the F built from the poses annihilates the epipoles (the images
    of the other camera's centre), has rank 2, and that ``K_i^T F K_j`` satisfies the essential
    matrix identity ``2 E E^T E - tr(E E^T) E = 0``.

    Returns:
        One :class:`CheckResult` per check, in the order above.
    """
    g = torch.Generator().manual_seed(seed)
    dt = torch.float64
    s = make_two_view_scene(g, n_points=256, dtype=dt)
    results = []

    points_cam = transform_points(s.cam_from_world_j, s.points_world)
    back = unproject_pixels(s.uv_j, s.depth_j, s.K_j)
    results.append(
        _result("project_unproject_round_trip", (back - points_cam).abs(), 1e-9, "m")
    )

    eye = torch.eye(4, dtype=dt)
    T = s.cam_from_world_i
    err = torch.maximum(
        (T @ invert_pose(T) - eye).abs(), (invert_pose(T) @ T - eye).abs()
    )
    results.append(_result("pose_inverse", err, 1e-12, "abs"))

    R = quat_xyzw_to_rotmat(torch.randn(1000, 4, generator=g, dtype=dt))
    R_back = quat_xyzw_to_rotmat(rotmat_to_quat_xyzw(R))
    results.append(_result("quaternion_round_trip", (R_back - R).abs(), 1e-12, "abs"))

    axes = torch.nn.functional.normalize(
        torch.randn(4, 3, generator=g, dtype=dt), dim=-1
    )
    angles = torch.cat(
        [
            torch.tensor([0.0, math.pi / 2, math.pi], dtype=dt),
            _uniform(g, (1,), 0.0, math.pi, dt),
        ]
    )
    R_base = quat_xyzw_to_rotmat(torch.randn(4, 4, generator=g, dtype=dt))
    R_rel = axis_angle_to_rotmat(axes * angles[:, None])
    measured = geodesic_angle_rad(R_rel @ R_base, R_base)
    results.append(
        _result("geodesic_angle_known_rotation", (measured - angles).abs(), 1e-9, "rad")
    )

    F = fundamental_from_poses(s.K_i, s.cam_from_world_i, s.K_j, s.cam_from_world_j)
    sampson_px = sampson_distance(F, s.uv_i, s.uv_j).sqrt()
    results.append(_result("sampson_exact_correspondences", sampson_px, 1e-6, "px"))

    uv_back, _ = reproject_pixels(
        s.uv_j, s.depth_j, s.K_j, s.cam_from_world_j, s.K_i, s.cam_from_world_i
    )
    results.append(
        _result(
            "reprojection_exact_correspondences", (uv_back - s.uv_i).abs(), 1e-8, "px"
        )
    )

    F_unit = F / torch.linalg.matrix_norm(F)
    e_i = (
        s.K_i
        @ transform_points(
            s.cam_from_world_i, camera_centers(s.cam_from_world_j)[None]
        )[0]
    )
    e_j = (
        s.K_j
        @ transform_points(
            s.cam_from_world_j, camera_centers(s.cam_from_world_i)[None]
        )[0]
    )
    e_i, e_j = e_i / e_i.norm(), e_j / e_j.norm()
    epipole_err = torch.cat([(F_unit @ e_j).abs(), (F_unit.T @ e_i).abs()])
    results.append(_result("fundamental_epipoles", epipole_err, 1e-12, "rel"))

    sv = torch.linalg.svdvals(F)
    results.append(_result("fundamental_rank2", sv[-1:] / sv[0], 1e-12, "rel"))

    E = s.K_i.T @ F @ s.K_j
    E = E / torch.linalg.matrix_norm(E)
    identity = 2 * E @ E.T @ E - torch.trace(E @ E.T) * E
    E_direct = essential_from_poses(s.cam_from_world_i, s.cam_from_world_j)
    E_direct = E_direct / torch.linalg.matrix_norm(E_direct)
    err = torch.cat([identity.abs().flatten(), (E - E_direct).abs().flatten()])
    results.append(_result("essential_from_fundamental", err, 1e-12, "rel"))
    return results
