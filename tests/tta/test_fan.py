"""FAN: SO(3) bins, GRV target selection and Angular-Neighbor Sampling on constructed rotation sets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import BadInputError, ConfigError, GeometryError, ShapeError
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.tta.fan import (
    AngularNeighborSampler,
    FANConfig,
    grv_select,
    num_bins,
    relative_angles_rad,
    resolve_target,
    so3_bins,
)

W15 = math.radians(15.0)


def yaw(deg: list[float], *, tilt_deg: float = 0.0) -> torch.Tensor:
    """Rotations about z by ``deg`` (float64), each followed by a common tilt about x (a world change)."""
    a = torch.deg2rad(torch.tensor(deg, dtype=torch.float64))
    R = axis_angle_to_rotmat(torch.stack([torch.zeros_like(a), torch.zeros_like(a), a], dim=-1))
    Q = axis_angle_to_rotmat(torch.tensor([math.radians(tilt_deg), 0.0, 0.0], dtype=torch.float64))
    return R @ Q


def entropy(counts: list[int]) -> float:
    n = sum(counts)
    return -sum(c / n * math.log(c / n) for c in counts if c)


def test_num_bins_cover_0_to_pi() -> None:
    assert [num_bins(math.radians(w)) for w in (15.0, 30.0, 45.0, 180.0, 7.0, 50.0)] == [12, 6, 4, 1, 26, 4]
    with pytest.raises(ConfigError):
        num_bins(0.0)


def test_angles_match_the_paper_formula() -> None:
    gen = torch.Generator().manual_seed(0)
    R = axis_angle_to_rotmat(torch.randn(7, 3, generator=gen, dtype=torch.float64))
    theta = relative_angles_rad(R)
    M = R[:, None] @ R[None].transpose(-1, -2)
    ref = torch.arccos(((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    torch.testing.assert_close(theta, ref, atol=1e-6, rtol=0)
    assert torch.equal(theta, theta.T) and torch.all(theta.diagonal() == 0)


def test_hand_computed_bins_and_target_on_boundaries() -> None:
    # Yaw angles 0, 10, 20, 35, 50, 100, 170 deg: several differences sit exactly on 15 deg boundaries
    # (15, 30, 90, 135, 150), which belong to the upper bin.
    R = yaw([0, 10, 20, 35, 50, 100, 170], tilt_deg=33.0)
    assert so3_bins(R, 0, W15).tolist() == [-1, 0, 1, 2, 3, 6, 11]
    assert so3_bins(R, 6, W15).tolist() == [11, 10, 10, 9, 8, 4, -1]
    assert so3_bins(R, 3, W15).tolist() == [2, 1, 1, -1, 1, 4, 9]
    g = grv_select(R, W15)
    assert g.active_bins.tolist() == [6, 5, 5, 4, 4, 4, 5]
    assert g.target == 0 and g.candidates == (0,)
    assert float(g.entropy[0]) == pytest.approx(math.log(6))
    assert float(g.entropy[3]) == pytest.approx(entropy([1, 3, 1, 1]))
    assert g.bin_counts[0].tolist() == [1, 1, 1, 1, 0, 0, 1, 0, 0, 0, 0, 1]
    assert g.bins().tolist() == so3_bins(R, 0, W15).tolist()


def test_entropy_breaks_ties_in_active_bins() -> None:
    # Views 0, 1 (40, 41 deg) and 3, 4, 5 (0, 1, 2 deg) all see 3 active bins; the latter spread their
    # sources 2/1/2 over the bins (H = 1.055), the former 1/1/3 (H = 0.950); view 2 (20 deg) sees 1 bin.
    R = yaw([40, 41, 20, 0, 1, 2])
    g = grv_select(R, W15)
    assert g.active_bins.tolist() == [3, 3, 1, 3, 3, 3]
    assert g.candidates == (0, 1, 3, 4, 5)
    assert g.entropy.tolist() == pytest.approx([entropy([1, 1, 3])] * 2 + [0.0] + [entropy([2, 1, 2])] * 3)
    assert g.target == 3  # the lowest index of the three with the largest entropy


def test_orbit_ties_to_view_0_and_clusters_avoid_it() -> None:
    orbit = yaw([30.0 * k for k in range(12)], tilt_deg=-20.0)
    g = grv_select(orbit, W15)
    assert torch.all(g.active_bins == 6) and g.target == 0 and g.candidates == tuple(range(12))
    assert g.bin_counts[0].tolist() == [0, 0, 2, 0, 2, 0, 2, 0, 2, 0, 2, 1]
    # Two clusters (0-2 deg, 60-62 deg) and a view between them (30 deg): view 0 sees 3 active bins
    # (0, 2, 4); views 1, 2, 4, 5 see 4 with the same 2/1/1/2 spread, so GRV takes view 1.
    clustered = yaw([0, 1, 2, 30, 60, 61, 62])
    g = grv_select(clustered, W15)
    assert g.active_bins.tolist() == [3, 4, 4, 2, 4, 4, 3]
    assert g.candidates == (1, 2, 4, 5) and g.target == 1
    assert g.bin_counts[1].tolist()[:5] == [2, 1, 0, 1, 2]
    assert float(g.entropy[1]) == pytest.approx(entropy([2, 1, 1, 2]))
    assert float(g.entropy[0]) == pytest.approx(entropy([2, 1, 3]))


def test_degenerate_sets() -> None:
    with pytest.raises(GeometryError, match="at least 2 views"):
        grv_select(yaw([10.0]), W15)
    with pytest.raises(GeometryError):
        AngularNeighborSampler(yaw([10.0]), 0, FANConfig())
    with pytest.raises(GeometryError):
        resolve_target(yaw([10.0]), FANConfig(target="fixed0"))
    two = grv_select(yaw([0.0, 80.0]), W15)
    assert two.target == 0 and two.candidates == (0, 1) and two.entropy.tolist() == [0.0, 0.0]
    assert AngularNeighborSampler(yaw([0.0, 80.0]), 1, FANConfig()).sample(5) == [1, 0]
    same = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
    g = grv_select(same, W15)
    assert g.target == 0 and torch.all(g.active_bins == 1) and torch.all(g.bin_counts[:, 0] == 4)
    s = AngularNeighborSampler(same, 0, FANConfig())
    assert s.bins == [(0, (1, 2, 3, 4))] and s.views_per_iteration == 2
    assert [s.sample(t) for t in range(5)] == [[0, 1], [0, 2], [0, 3], [0, 4], [0, 1]]
    one_bin = grv_select(yaw([0, 50, 100, 170]), math.pi)  # one bin of width 180 deg
    assert one_bin.bin_counts.shape == (4, 1) and one_bin.target == 0


def test_bad_inputs() -> None:
    R = yaw([0, 20, 40])
    with pytest.raises(ShapeError):
        grv_select(R[:, :, :2], W15)
    with pytest.raises(ShapeError):
        grv_select(R[None], W15)
    bad = R.clone()
    bad[1, 0, 0] = float("nan")
    with pytest.raises(GeometryError, match="NaN"):
        grv_select(bad, W15)
    with pytest.raises(BadInputError):
        so3_bins(R, 3, W15)
    with pytest.raises(BadInputError):
        AngularNeighborSampler(R, -1, FANConfig())
    with pytest.raises(ConfigError, match="match_counts"):
        AngularNeighborSampler(R, 0, FANConfig(order="asc_matches"))
    with pytest.raises(ShapeError):
        AngularNeighborSampler(R, 0, FANConfig(order="asc_matches"), match_counts=np.zeros((2, 2)))
    with pytest.raises(BadInputError):
        AngularNeighborSampler(R, 0, FANConfig()).sample(-1)
    for bad_cfg in ({"bin_width_deg": 0.0}, {"bin_width_deg": 200.0}, {"views_per_bin": 0}, {"max_views": 1}):
        with pytest.raises(ConfigError):
            FANConfig(**bad_cfg)
    with pytest.raises(ConfigError):
        FANConfig.from_dict({"target": "middle"})


def test_sequential_order_cycles_by_angle_then_index() -> None:
    # Target 0; bin 0 holds 3 deg (view 3), 5 deg (views 1 and 4, equal angle), 12 deg (view 2); bin 2 holds 31 deg.
    R = yaw([0, 5, 12, 3, 5, 31])
    s = AngularNeighborSampler(R, 0, FANConfig())
    assert s.bins == [(0, (3, 1, 4, 2)), (2, (5,))]
    assert [s.sample(t) for t in range(5)] == [[0, 3, 5], [0, 1, 5], [0, 4, 5], [0, 2, 5], [0, 3, 5]]
    s2 = AngularNeighborSampler(R, 0, FANConfig(views_per_bin=3))
    assert s2.views_per_iteration == 1 + 3 + 1
    assert [s2.sample(t) for t in range(3)] == [[0, 3, 1, 4, 5], [0, 2, 3, 1, 5], [0, 4, 2, 3, 5]]


def test_match_count_orders() -> None:
    R = yaw([0, 5, 12, 3, 5, 31])
    counts = np.zeros((6, 6), np.int64)
    for v, c in {1: 40, 2: 10, 3: 25, 4: 40, 5: 7}.items():
        counts[0, v] = counts[v, 0] = c
    asc = AngularNeighborSampler(R, 0, FANConfig(order="asc_matches"), match_counts=counts)
    desc = AngularNeighborSampler(R, 0, FANConfig(order="desc_matches"), match_counts=torch.from_numpy(counts))
    assert asc.bins == [(0, (2, 3, 1, 4)), (2, (5,))]  # 10, 25, 40, 40 (tie: same angle, lower index)
    assert desc.bins == [(0, (1, 4, 3, 2)), (2, (5,))]


def test_random_order_is_seeded_and_covers_every_view() -> None:
    R = yaw([0.0] + [0.5 * k for k in range(1, 21)])  # 20 sources in bin 0
    cfg = FANConfig(order="random", views_per_bin=3)
    a, b = AngularNeighborSampler(R, 0, cfg, seed=1), AngularNeighborSampler(R, 0, cfg, seed=1)
    c = AngularNeighborSampler(R, 0, cfg, seed=2)
    assert a.bins == b.bins and a.bins != c.bins
    assert sorted(a.bins[0][1]) == list(range(1, 21))
    used = {v for t in range(7) for v in a.sample(t)}  # ceil(20 / 3) = 7 iterations
    assert used == set(range(21))


def test_max_views_drops_the_farthest_bins() -> None:
    R = yaw([0, 5, 6, 20, 21, 50, 100])  # target 0: bins 0 (1, 2), 1 (3, 4), 3 (5), 6 (6)
    s = AngularNeighborSampler(R, 0, FANConfig(views_per_bin=2, max_views=4))
    assert s.views_per_iteration == 4 and s.unused_views == (5, 6)
    assert [s.sample(t) for t in range(2)] == [[0, 1, 2, 3], [0, 1, 2, 4]]  # bin 1 keeps one of its two
    full = AngularNeighborSampler(R, 0, FANConfig(views_per_bin=2))
    assert full.views_per_iteration == 7 and full.unused_views == ()


def test_targets_and_dynamic_retarget() -> None:
    R = yaw([40, 41, 20, 0, 1, 2])
    assert resolve_target(R, FANConfig()) == 3
    assert resolve_target(R, FANConfig(target="dynamic")) == 3
    assert resolve_target(R, FANConfig(target="fixed0")) == 0
    s = AngularNeighborSampler(R, 3, FANConfig(target="dynamic"))
    moved = yaw([0, 10, 20, 35, 50, 100, 170])[:6]  # now view 0 sees the most bins
    assert s.retarget(moved) == grv_select(moved, W15).target == 0
    assert s.sample(0)[0] == 0 and sorted(s.sample(0)[1:]) == sorted(set(s.sample(0)[1:]))
    with pytest.raises(ShapeError):
        s.retarget(moved[:4])


def test_state_dict_round_trip_resumes_identically() -> None:
    R = yaw([0, 5, 12, 3, 5, 31, 47, 48])
    cfg = FANConfig(views_per_bin=2, target="dynamic")
    s = AngularNeighborSampler(R, 0, cfg, seed=4)
    s.retarget(yaw([60, 5, 12, 3, 5, 31, 47, 48]))
    state = json.loads(json.dumps(s.state_dict()))
    fresh = AngularNeighborSampler(R, 0, cfg, seed=4)
    fresh.load_state_dict(state)
    assert fresh.target == s.target and [fresh.sample(t) for t in range(10)] == [s.sample(t) for t in range(10)]
    with pytest.raises(ConfigError):
        AngularNeighborSampler(R, 0, FANConfig(), seed=4).load_state_dict(state)
    with pytest.raises(ConfigError):
        AngularNeighborSampler(R, 0, cfg, seed=5).load_state_dict(state)


def test_presets_build() -> None:
    presets = FANConfig.presets()
    assert presets["paper"] == FANConfig()
    assert presets["bin30"].bin_width_deg == 30.0 and presets["fixed-target"].target == "fixed0"


# ---- properties on random rotation sets -----------------------------------------------------------


@st.composite
def rotation_sets(draw: st.DrawFn) -> torch.Tensor:
    n = draw(st.integers(2, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    spread = draw(st.sampled_from([0.05, 0.5, 1.5, 3.0]))  # clustered ... spread over SO(3)
    gen = torch.Generator().manual_seed(seed)
    return axis_angle_to_rotmat(torch.randn(n, 3, generator=gen, dtype=torch.float64) * spread)


@settings(max_examples=60, deadline=None)
@given(
    R=rotation_sets(),
    width_deg=st.sampled_from([15.0, 30.0, 45.0, 10.0, 90.0]),
    k=st.integers(1, 3),
    order=st.sampled_from(["sequential", "asc_matches", "desc_matches", "random"]),
    start=st.integers(0, 50),
)
def test_sampling_properties(R: torch.Tensor, width_deg: float, k: int, order: str, start: int) -> None:
    n = R.shape[0]
    cfg = FANConfig(bin_width_deg=width_deg, views_per_bin=k, order=order)  # type: ignore[arg-type]
    g = grv_select(R, cfg.bin_width_rad)
    assert g.target in g.candidates and int(g.active_bins[g.target]) == int(g.active_bins.max())
    assert float(g.entropy[g.target]) == pytest.approx(float(g.entropy[list(g.candidates)].max()), abs=1e-12)
    assert torch.all(g.bin_counts.sum(dim=1) == n - 1)
    bins = so3_bins(R, g.target, cfg.bin_width_rad)
    assert bins[g.target] == -1 and bins.tolist().count(-1) == 1
    assert all(0 <= b < num_bins(cfg.bin_width_rad) for v, b in enumerate(bins.tolist()) if v != g.target)
    counts = np.random.default_rng(n).integers(0, 100, size=(n, n))
    s = AngularNeighborSampler(R, g.target, cfg, match_counts=counts + counts.T, seed=start)
    sizes = [len(members) for _, members in s.bins]
    assert s.views_per_iteration == 1 + sum(min(k, size) for size in sizes) <= 1 + len(sizes) * k
    span = math.ceil(max(sizes) / k)
    used: set[int] = set()
    for t in range(start, start + span):
        views = s.sample(t)
        assert views[0] == g.target and len(views) == len(set(views)) == s.views_per_iteration
        for b, members in s.bins:  # every bin contributes min(k, size) of its own members
            assert len([v for v in views[1:] if v in members]) == min(k, len(members))
            assert all(int(bins[v]) == b for v in members)
        used.update(views)
    assert used == set(range(n))
    assert s.sample(start) == AngularNeighborSampler(
        R, g.target, cfg, match_counts=counts + counts.T, seed=start
    ).sample(start)


@settings(max_examples=40, deadline=None)
@given(R=rotation_sets(), seed=st.integers(0, 1000), cap=st.integers(2, 6))
def test_world_frame_invariance_and_cap(R: torch.Tensor, seed: int, cap: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    Q = axis_angle_to_rotmat(torch.randn(3, generator=gen, dtype=torch.float64))
    torch.testing.assert_close(relative_angles_rad(R @ Q), relative_angles_rad(R), atol=1e-9, rtol=0)
    g = grv_select(R, W15)
    s = AngularNeighborSampler(R, g.target, FANConfig(max_views=cap, views_per_bin=2))
    assert len(s.sample(0)) == s.views_per_iteration <= cap
    kept = [b for b, _ in s.bins]
    dropped = {int(b) for b in so3_bins(R, g.target, W15)[list(s.unused_views)].tolist()}
    assert not dropped or min(dropped) >= max(kept)  # only the farthest bins are dropped


def test_min_source_matches_keeps_sources_without_matches_out() -> None:
    angles = torch.tensor([0.0, 10.0, 20.0, 40.0, 70.0], dtype=torch.float64)
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    R = axis_angle_to_rotmat(axis * torch.deg2rad(angles)[:, None])
    counts = np.zeros((5, 5), dtype=np.int64)
    counts[0, [1, 3]] = counts[[1, 3], 0] = 40
    counts[0, 2] = counts[2, 0] = 5
    cfg = FANConfig(views_per_bin=4, min_source_matches=16)
    sampler = AngularNeighborSampler(R, 0, cfg, counts)
    assert sorted(sampler.sample(0)[1:]) == [1, 3]
    assert sampler.unused_views == (2, 4)
    every = AngularNeighborSampler(R, 0, FANConfig(views_per_bin=4), counts)
    assert sorted(every.sample(0)[1:]) == [1, 2, 3, 4]
    none = np.zeros((5, 5), dtype=np.int64)
    assert sorted(AngularNeighborSampler(R, 0, cfg, none).sample(0)[1:]) == [1, 2, 3, 4]
    with pytest.raises(ConfigError):
        AngularNeighborSampler(R, 0, cfg, None)
