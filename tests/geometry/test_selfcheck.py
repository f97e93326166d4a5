"""Tests of selfgeom.selfcheck.run_selfcheck."""

from __future__ import annotations

import time

import pytest
import torch

from selfgeom import selfcheck
from selfgeom.selfcheck import CheckResult, make_two_view_scene, run_selfcheck

EXPECTED = [
    "project_unproject_round_trip",
    "pose_inverse",
    "quaternion_round_trip",
    "geodesic_angle_known_rotation",
    "sampson_exact_correspondences",
    "reprojection_exact_correspondences",
    "fundamental_epipoles",
    "fundamental_rank2",
    "essential_from_fundamental",
]


@pytest.mark.parametrize("seed", [0, 1, 7, 12345])
def test_all_checks_pass(seed: int) -> None:
    results = run_selfcheck(seed)
    assert [r.name for r in results] == EXPECTED
    for r in results:
        assert isinstance(r, CheckResult)
        assert r.passed, r
        assert 0.0 <= r.max_error <= r.tolerance
        assert r.unit


def test_deterministic_and_fast() -> None:
    run_selfcheck(3)  # warm-up (lazy torch initialisation)
    start = time.perf_counter()
    first = run_selfcheck(3)
    elapsed = time.perf_counter() - start
    assert first == run_selfcheck(3)
    assert elapsed < 2.0
    assert [r.max_error for r in first] != [r.max_error for r in run_selfcheck(4)]


def test_broken_geometry_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    """The self-check must fail when the geometry is wrong: swap the views of F (a classic
    convention bug), and break the pose inverse."""

    real_fundamental = selfcheck.fundamental_from_poses
    monkeypatch.setattr(
        selfcheck,
        "fundamental_from_poses",
        lambda *a: real_fundamental(*a).transpose(-1, -2),
    )
    monkeypatch.setattr(selfcheck, "invert_pose", lambda T: T.transpose(-1, -2))
    by_name = {r.name: r for r in run_selfcheck(0)}
    assert not by_name["sampson_exact_correspondences"].passed
    assert not by_name["fundamental_epipoles"].passed
    assert not by_name["pose_inverse"].passed
    assert by_name["quaternion_round_trip"].passed


def test_nan_is_a_failure() -> None:
    r = selfcheck._result("x", torch.tensor([float("nan")]), 1.0, "px")
    assert not r.passed


def test_two_view_scene_is_in_front_of_both_cameras() -> None:
    s = make_two_view_scene(
        torch.Generator().manual_seed(0), n_points=100, dtype=torch.float32
    )
    assert s.uv_i.shape == s.uv_j.shape == (100, 2)
    assert s.uv_i.dtype == torch.float32
    assert (s.depth_i > 1).all() and (s.depth_j > 1).all()
    assert ((s.uv_i > -300) & (s.uv_i < 1000)).all()
