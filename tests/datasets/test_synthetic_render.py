"""Synthetic renderer: exact depth and normals of analytic primitives, culling, textures, poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.datasets.synthetic import layout as layout_mod
from selfgeom.datasets.synthetic.config import SyntheticSceneConfig
from selfgeom.datasets.synthetic.layout import INDOOR_CLEARANCE_M, OUTDOOR_CLEARANCE_M, build_layout
from selfgeom.datasets.synthetic.primitives import (
    PrimitiveSpec,
    build_primitive_set,
    cast_rays,
    sample_surface,
    signed_distance,
)
from selfgeom.datasets.synthetic.render import SceneGeometry, camera_rays, render_view
from selfgeom.datasets.synthetic.textures import Lighting, build_material_table, sample_material, value_noise
from selfgeom.datasets.synthetic.trajectories import look_at, rotation_bins
from selfgeom.errors import GeometryError, ShapeError
from selfgeom.geometry.camera import camera_centers, intrinsics_from_params, pixel_grid
from selfgeom.geometry.so3 import geodesic_angle_rad

H, W = 25, 33  # odd sizes: the principal point (16, 12) is a pixel centre
EYE = (0.0, 0.0, 0.0)
I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _K(f: float = 30.0) -> torch.Tensor:
    t = lambda x: torch.tensor(x, dtype=torch.float64)
    return intrinsics_from_params(t(f), t(f), t((W - 1) / 2), t((H - 1) / 2))


def _geometry(specs: list[PrimitiveSpec]) -> SceneGeometry:
    rng = np.random.default_rng(0)
    materials = build_material_table([sample_material(rng, "wall")])
    return SceneGeometry(build_primitive_set(specs), materials, Lighting("directional", (0.0, 0.0, 1.0), 0.4), None)


def _rot_columns(x: tuple[float, ...], z: tuple[float, ...]) -> tuple[tuple[float, ...], ...]:
    xa, za = np.array(x, float), np.array(z, float)
    m = np.stack([xa, np.cross(za, xa), za], axis=1)
    return tuple(tuple(float(v) for v in row) for row in m)


def _spec(kind: str, centre: tuple[float, ...], size: tuple[float, ...], rot=I3, obj: int = 0) -> PrimitiveSpec:
    return PrimitiveSpec(kind=kind, centre=centre, rotation=rot, size=size, object_id=obj, material_id=0)  # type: ignore[arg-type]


def _world_points(view, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    uv = pixel_grid(H, W, dtype=torch.float64).reshape(-1, 2)
    origin, d = camera_rays(K, T, uv)
    return origin + view.depth_m.reshape(-1, 1).to(torch.float64) * d


def test_plane_facing_camera_has_exactly_constant_depth() -> None:
    wall = _spec("quad", (3.0, 0.0, 0.0), (10.0, 10.0, 0.0), _rot_columns((0, 1, 0), (-1, 0, 0)))
    T = look_at(EYE, (1.0, 0.0, 0.0))
    view = render_view(_geometry([wall]), _K(), T, H, W)
    assert view.depth_m.dtype == torch.float32
    assert torch.equal(view.depth_m, torch.full((H, W), 3.0))
    assert torch.equal(view.normal_world, torch.tensor([-1.0, 0.0, 0.0]).expand(H, W, 3))
    assert bool(view.valid.all()) and bool((view.prim_id == 0).all())


_unit = st.floats(-1.0, 1.0)


@settings(max_examples=60, deadline=None)
@given(
    normal=st.tuples(st.floats(-1.0, -0.3), _unit, _unit),
    point=st.tuples(st.floats(2.0, 8.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
    eye=st.tuples(_unit, _unit, _unit),
    target=st.tuples(st.just(4.0), _unit, _unit),
    roll=st.floats(-0.5, 0.5),
)
def test_tilted_plane_depth_matches_closed_form(normal, point, eye, target, roll) -> None:
    n = np.array(normal) / np.linalg.norm(normal)
    p0 = np.array(point)
    side = np.cross(n, [0.0, 0.0, 1.0])
    quad = _spec("quad", tuple(p0), (500.0, 500.0, 0.0), _rot_columns(tuple(side / np.linalg.norm(side)), tuple(n)))
    T = look_at(eye, target, roll_rad=roll)
    view = render_view(_geometry([quad]), _K(), T, H, W)
    # independent closed form in the camera frame: z = (n_c . p_c) / (n_c . (x, y, 1))
    R, t = T[:3, :3].numpy(), T[:3, 3].numpy()
    n_c, p_c = R @ n, R @ p0 + t
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - (W - 1) / 2) / 30.0, (v - (H - 1) / 2) / 30.0, np.ones_like(u)], -1)
    expected = (n_c @ p_c) / (rays @ n_c)
    expected = np.where(expected > 0, expected, 0.0)  # the plane behind the camera: no hit
    near = expected < 200.0  # farther hits could leave the (finite) quad
    np.testing.assert_allclose(view.depth_m.numpy()[near], expected[near], rtol=1.2e-7, atol=0)


@settings(max_examples=40, deadline=None)
@given(
    centre=st.tuples(st.floats(3.0, 9.0), st.floats(-1.5, 1.5), st.floats(-1.0, 1.0)),
    radius=st.floats(0.2, 1.8),
    eye=st.tuples(_unit, _unit, _unit),
)
def test_sphere_hits_lie_on_the_sphere(centre, radius, eye) -> None:
    T = look_at(eye, (4.0, 0.0, 0.0))
    K = _K()
    view = render_view(_geometry([_spec("sphere", centre, (radius, radius, radius))]), K, T, H, W)
    c = np.array(centre)
    p = _world_points(view, K, T).numpy()
    hit = view.valid.reshape(-1).numpy()
    dist = np.linalg.norm(p[hit] - c, axis=1)
    np.testing.assert_allclose(dist, radius, rtol=0, atol=1e-6 * (1 + np.linalg.norm(c - np.array(eye))))
    # the nearer intersection: the hit point faces the camera
    toward = np.einsum("ij,ij->i", p[hit] - c, np.array(eye) - p[hit])
    assert (toward >= -1e-6).all()
    uv = pixel_grid(H, W, dtype=torch.float64).reshape(-1, 2)
    origin, d = camera_rays(K, T, uv)
    d = d.numpy() / np.linalg.norm(d.numpy(), axis=1, keepdims=True)
    miss_dist = np.linalg.norm(np.cross(d, c - origin.numpy()[0]), axis=1)
    assert (miss_dist[~hit] > radius - 1e-9).all() and (miss_dist[hit] < radius + 1e-9).all()


def test_sphere_depth_and_normals_are_exact() -> None:
    centre, r = np.array([5.0, 0.0, 0.0]), 1.5
    T = look_at(EYE, (1.0, 0.0, 0.0))
    K = _K()
    view = render_view(_geometry([_spec("sphere", tuple(centre), (r, r, r))]), K, T, H, W)
    assert float(view.depth_m[(H - 1) // 2, (W - 1) // 2]) == 3.5  # D - r, exactly
    p = _world_points(view, K, T).numpy()
    hit = view.valid.reshape(-1).numpy()
    assert 50 < hit.sum() < H * W
    np.testing.assert_allclose(np.linalg.norm(p[hit] - centre, axis=1), r, rtol=0, atol=2e-6)
    np.testing.assert_allclose(view.normal_world.reshape(-1, 3).numpy()[hit], (p[hit] - centre) / r, atol=2e-6)
    # misses: the ray passes the centre farther than r
    uv = pixel_grid(H, W, dtype=torch.float64).reshape(-1, 2)
    _, d = camera_rays(K, T, uv)
    d = d.numpy() / np.linalg.norm(d.numpy(), axis=1, keepdims=True)
    dist = np.linalg.norm(np.cross(d, centre), axis=1)
    assert (dist[~hit] > r - 1e-9).all() and (dist[hit] < r + 1e-9).all()


def test_boxes_axis_aligned_face_and_oriented_surface() -> None:
    T = look_at(EYE, (1.0, 0.0, 0.0))
    K = _K()
    view = render_view(_geometry([_spec("box", (4.0, 0.0, 0.0), (0.5, 20.0, 20.0))]), K, T, H, W)
    assert torch.equal(view.depth_m, torch.full((H, W), 3.5))
    assert torch.equal(view.normal_world, torch.tensor([-1.0, 0.0, 0.0]).expand(H, W, 3))

    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    rot = tuple(tuple(float(v) for v in row) for row in q)
    half = np.array([0.6, 0.9, 0.4])
    centre = np.array([4.0, 0.2, -0.1])
    view = render_view(_geometry([_spec("box", tuple(centre), tuple(half), rot)]), K, T, H, W)
    hit = view.valid.reshape(-1).numpy()
    assert hit.sum() > 100
    local = (_world_points(view, K, T).numpy()[hit] - centre) @ q  # R^T (p - c)
    rel = np.abs(local) / half
    np.testing.assert_allclose(rel.max(axis=1), 1.0, atol=2e-6)
    axis = rel.argmax(axis=1)
    expected_n = q[:, axis].T * np.sign(local[np.arange(len(axis)), axis])[:, None]
    np.testing.assert_allclose(view.normal_world.reshape(-1, 3).numpy()[hit], expected_n, atol=1e-6)


def test_cylinder_cap_and_side_depths() -> None:
    T = look_at(EYE, (1.0, 0.0, 0.0))
    K = _K()
    along_x = _rot_columns((0, 1, 0), (1, 0, 0))
    view = render_view(_geometry([_spec("cylinder", (5.0, 0.0, 0.0), (1.0, 1.0, 0.5), along_x)]), K, T, H, W)
    cap = view.valid
    assert 100 < int(cap.sum()) < H * W
    assert bool((view.depth_m[cap] == 4.5).all())
    upright = render_view(_geometry([_spec("cylinder", (5.0, 0.0, 0.0), (1.0, 1.0, 0.5))]), K, T, H, W)
    assert float(upright.depth_m[(H - 1) // 2, (W - 1) // 2]) == 4.0
    n = upright.normal_world[(H - 1) // 2, (W - 1) // 2]
    assert torch.equal(n, torch.tensor([-1.0, 0.0, 0.0]))


def test_nearest_surface_wins_and_ids_follow_it() -> None:
    T = look_at(EYE, (1.0, 0.0, 0.0))
    wall = _spec("quad", (6.0, 0.0, 0.0), (10.0, 10.0, 0.0), _rot_columns((0, 1, 0), (-1, 0, 0)), obj=0)
    ball = _spec("sphere", (4.0, 0.0, 0.0), (0.5, 0.5, 0.5), obj=1)
    view = render_view(_geometry([wall, ball]), _K(), T, H, W)
    on_ball = view.prim_id == 1
    assert 10 < int(on_ball.sum()) < H * W
    assert bool((view.object_id[on_ball] == 1).all()) and bool((view.object_id[~on_ball] == 0).all())
    assert bool((view.depth_m[on_ball] < 4.0).all()) and bool((view.depth_m[~on_ball] >= 6.0).all())


def test_culling_never_changes_hits() -> None:
    cfg = SyntheticSceneConfig(kind="indoor", trajectory="walk", n_views=3, width=48, height=36, seed=5)
    lay = build_layout(cfg, np.random.default_rng(1))
    K = torch.tensor([[40.0, 0, 23.5], [0, 40.0, 17.5], [0, 0, 1]], dtype=torch.float64)
    uv = pixel_grid(36, 48, dtype=torch.float64).reshape(-1, 2)
    origin, d = camera_rays(K, lay.cam_from_world[1], uv)
    culled = cast_rays(lay.geometry.primitives, origin, d)
    full = cast_rays(lay.geometry.primitives, origin.expand(d.shape[0], 3).contiguous(), d)
    assert torch.equal(culled.t, full.t) and torch.equal(culled.prim_id, full.prim_id)
    assert bool(culled.hit.all())


def test_cast_rays_rejects_bad_shapes() -> None:
    prims = build_primitive_set([_spec("sphere", (1.0, 0.0, 0.0), (0.5, 0.5, 0.5))])
    with pytest.raises(ShapeError):
        cast_rays(prims, torch.zeros(1, 3, dtype=torch.float64), torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ShapeError):
        cast_rays(prims, torch.zeros(1, 3), torch.zeros(4, 3))
    with pytest.raises(ShapeError):
        build_primitive_set([_spec("box", (0.0, 0.0, 0.0), (1.0, -1.0, 1.0))])
    with pytest.raises(ShapeError):
        build_primitive_set([_spec("box", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), ((1.0, 0, 0), (0, 1.0, 0), (0, 0, -1.0)))])


def test_signed_distance_and_surface_samples() -> None:
    specs = [
        _spec("sphere", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
        _spec("box", (5.0, 0.0, 0.0), (1.0, 2.0, 0.5)),
        _spec("cylinder", (0.0, 5.0, 0.0), (0.5, 0.5, 1.0)),
        _spec("quad", (0.0, 0.0, -3.0), (2.0, 2.0, 0.0)),
    ]
    prims = build_primitive_set(specs)
    pts = torch.tensor([[0.0, 0.0, 0.5], [5.0, 0.0, 1.5], [0.0, 5.0, 0.0], [3.0, 0.0, -3.0]], dtype=torch.float64)
    sdf = signed_distance(prims, pts)
    assert sdf[0, 0] == pytest.approx(-0.5) and sdf[1, 1] == pytest.approx(1.0)
    assert sdf[2, 2] == pytest.approx(-0.5) and sdf[3, 3] == pytest.approx(1.0)
    s = sample_surface(prims, 4000, torch.Generator().manual_seed(0))
    d = signed_distance(prims, s.points_world)
    own = d[torch.arange(len(s.prim_id)), s.prim_id]
    assert float(own.abs().max()) < 1e-12  # every sample lies on its primitive
    assert torch.allclose(s.normals_world.norm(dim=1), torch.ones(4000, dtype=torch.float64))
    areas = torch.tensor([4 * math.pi, 8 * (2 + 1 + 0.5), 2 * math.pi * 0.5 * 2 + 2 * math.pi * 0.25, 16.0])
    counts = torch.bincount(s.prim_id, minlength=4).double()
    assert torch.allclose(counts / 4000, areas.double() / areas.sum(), atol=0.03)  # uniform by area


def test_value_noise_is_deterministic_bounded_and_continuous() -> None:
    p = torch.rand(5000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 50 - 25
    seed = torch.full((5000,), 17, dtype=torch.int64)
    a, b = value_noise(p, seed), value_noise(p, seed)
    assert torch.equal(a, b)
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0 and float(a.std()) > 0.1
    assert float((value_noise(p + 1e-6, seed) - a).abs().max()) < 1e-4  # C2 interpolation: no jumps
    assert float((value_noise(p, seed + 1) - a).abs().mean()) > 0.1  # seeds select other fields


def test_look_at_axes_and_degenerate_view() -> None:
    T = look_at((1.0, 2.0, 1.5), (4.0, 2.0, 1.5))
    assert torch.allclose(T[2, :3], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))  # z forward
    assert torch.allclose(T[1, :3], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))  # y down
    assert torch.allclose(camera_centers(T[None])[0], torch.tensor([1.0, 2.0, 1.5], dtype=torch.float64))
    with pytest.raises(GeometryError):
        look_at((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
@pytest.mark.parametrize("trajectory", ["orbit", "look_around"])
def test_relative_rotations_populate_all_so3_bins(kind: str, trajectory: str) -> None:
    for preset in ("demo", "eval-indoor"):
        cfg = SyntheticSceneConfig.preset(preset, kind=kind, trajectory=trajectory, seed=11)
        poses = build_layout(cfg, np.random.default_rng(4)).cam_from_world
        counts = rotation_bins(poses)
        assert bool((counts > 0).all()), counts  # 15-degree bins 0..8 and the >= 135 degree bin 9
        R = poses[:, :3, :3]
        i, j = torch.triu_indices(len(R), len(R), 1)
        assert float(torch.rad2deg(geodesic_angle_rad(R[i], R[j])).max()) > 160.0


def test_walk_is_smooth_with_jitter() -> None:
    cfg = SyntheticSceneConfig.preset("train", seed=2)
    poses = build_layout(cfg, np.random.default_rng(0)).cam_from_world
    R, C = poses[:, :3, :3], camera_centers(poses)
    step_deg = torch.rad2deg(geodesic_angle_rad(R[1:], R[:-1]))
    step_m = (C[1:] - C[:-1]).norm(dim=1)
    assert float(step_deg.max()) < 30.0 and float(step_deg.min()) > 0.0
    assert float(step_m.max()) < 1.5 and float(step_m.min()) > 0.05
    second = C[2:] - 2 * C[1:-1] + C[:-2]  # smooth path: small accelerations relative to steps
    assert float(second.norm(dim=1).max()) < 0.75 * float(step_m.mean())  # a random walk: ~1.4


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
@pytest.mark.parametrize("trajectory", ["orbit", "walk", "look_around"])
def test_cameras_never_inside_geometry(kind: str, trajectory: str) -> None:
    clearance = INDOOR_CLEARANCE_M if kind == "indoor" else OUTDOOR_CLEARANCE_M
    for seed in range(3):
        cfg = SyntheticSceneConfig(kind=kind, trajectory=trajectory, n_views=16, seed=seed, n_objects=16)
        lay = build_layout(cfg, np.random.default_rng(seed))
        centres = camera_centers(lay.cam_from_world)
        sdf = signed_distance(lay.geometry.primitives, centres)
        assert float(sdf.min()) >= 0.5 * clearance
        specs = lay.geometry.primitives.specs
        assert len({s.object_id for s in specs}) >= 8  # objects were placed despite the clearance
        if kind == "indoor":  # inside the room: the floor and ceiling quads bound the camera heights
            floor, ceiling = specs[0], specs[1]
            assert bool(((centres[:, 2] > floor.centre[2]) & (centres[:, 2] < ceiling.centre[2])).all())
            walls = specs[2:6]
            half_x, half_y = walls[1].centre[0], walls[3].centre[1]
            assert bool(((centres[:, 0].abs() < half_x) & (centres[:, 1].abs() < half_y)).all())
        else:
            assert bool((centres[:, 2] > 1.0).all())


def test_unplaceable_trajectory_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(layout_mod, "INDOOR_CLEARANCE_M", 5.0)  # no room is 10 m wide
    with pytest.raises(GeometryError, match="inside the room"):
        build_layout(SyntheticSceneConfig(kind="indoor", trajectory="orbit"), np.random.default_rng(0))
