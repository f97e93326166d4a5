"""Synthetic scenes: GT consistency, correspondences, determinism, disk format, cache, shipped sample."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from selfgeom.datasets.synthetic import (
    SyntheticSceneConfig,
    generate_sample,
    generate_scene,
    gt_correspondences,
    load_or_generate,
    read_scene_manifest,
    reproject_to_view,
    write_scene,
)
from selfgeom.datasets.synthetic.__main__ import main as cli_main
from selfgeom.datasets.synthetic.ply import read_ply_points, write_ply_points
from selfgeom.datasets.synthetic.primitives import signed_distance
from selfgeom.datasets.synthetic.scene import SyntheticScene
from selfgeom.errors import ArtifactError, BadInputError, ConfigError
from selfgeom.geometry.camera import project_points, transform_points
from selfgeom.geometry.epipolar import fundamental_from_poses, reproject_pixels, sampson_distance

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "data" / "sample_scene"


def _config(**kw: object) -> SyntheticSceneConfig:
    base = {
        "kind": "indoor",
        "trajectory": "orbit",
        "n_views": 8,
        "width": 96,
        "height": 72,
        "seed": 3,
        "gt_points": 20_000,
    }
    return SyntheticSceneConfig.from_dict({**base, **kw})


@pytest.fixture(scope="module")
def indoor() -> SyntheticScene:
    return generate_scene(_config())


@pytest.fixture(scope="module")
def outdoor() -> SyntheticScene:
    return generate_scene(_config(kind="outdoor", n_views=6, gt_points=5_000))


@pytest.fixture(scope="module")
def sample_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sample") / "scene"
    generate_sample(out)
    return out


# --------------------------------------------------------------------------- per-view GT


def test_valid_mask_depth_and_ids_agree(indoor: SyntheticScene, outdoor: SyntheticScene) -> None:
    for scene in (indoor, outdoor):
        for v in scene.views:
            assert v.rgb.dtype == torch.uint8 and v.rgb.shape == (72, 96, 3)
            assert v.depth_m.dtype == torch.float32 and v.depth_m.shape == (72, 96)
            assert torch.equal(v.valid, v.depth_m > 0) and torch.equal(v.valid, v.prim_id >= 0)
            assert torch.equal(v.valid, v.object_id >= 0)
            assert not bool(torch.isnan(v.depth_m).any())
            norms = v.normal_world.norm(dim=-1)
            assert torch.allclose(norms[v.valid], torch.ones(()), atol=1e-6) and bool((norms[~v.valid] == 0).all())
    assert all(bool(v.valid.all()) for v in indoor.views)  # a closed room
    sky = torch.stack([~v.valid for v in outdoor.views])
    assert 0.02 < float(sky.float().mean()) < 0.7  # outdoor: sky is invalid depth 0, not a surface
    rgb = torch.stack([v.rgb for v in outdoor.views])[sky]
    assert float(rgb.float().mean()) > 100  # and the sky is drawn (bright), not left black


def test_pixels_reproject_to_the_same_colour(indoor: SyntheticScene) -> None:
    for i, j in [(0, 1), (3, 4)]:
        c = gt_correspondences(indoor, i, j)
        assert len(c.uv_i_px) > 500
        ui = c.uv_i_px.long()
        uj = c.uv_j_px.round().long()
        col_i = indoor.views[i].rgb[ui[:, 1], ui[:, 0]].float()
        col_j = indoor.views[j].rgb[uj[:, 1].clamp(0, 71), uj[:, 0].clamp(0, 95)].float()
        diff = (col_i - col_j).abs().mean(1).median()
        shuffled = (
            (col_i - col_j[torch.randperm(len(col_j), generator=torch.Generator().manual_seed(0))])
            .abs()
            .mean(1)
            .median()
        )
        assert float(diff) < 0.35 * float(shuffled), (float(diff), float(shuffled))


def test_gt_correspondences_have_zero_reprojection_error(indoor: SyntheticScene) -> None:
    i, j = 0, 2
    c = gt_correspondences(indoor, i, j)
    K, Ti, Tj = indoor.K, indoor.cam_from_world[i], indoor.cam_from_world[j]
    uv_j, z_j = reproject_pixels(c.uv_i_px.double()[None], c.depth_i_m.double()[None], K, Ti, K, Tj)
    assert float((uv_j[0] - c.uv_j_px.double()).norm(dim=1).max()) < 1e-3
    assert torch.allclose(z_j[0].float(), c.depth_j_m, rtol=1e-5)
    F = fundamental_from_poses(K, Ti, K, Tj)
    assert float(sampson_distance(F, c.uv_i_px.double(), c.uv_j_px.double()).max()) < 1e-8
    # back from j with j's exact depth: the same pixel of i (edge pixels may flip surfaces)
    back, visible = reproject_to_view(indoor, j, i, c.uv_j_px.double())
    err = (back - c.uv_i_px.double()).norm(dim=1)[visible]
    assert float(visible.float().mean()) > 0.98 and float(err.quantile(0.99)) < 1e-3


def test_occlusion_test_agrees_with_the_target_depth_map(indoor: SyntheticScene) -> None:
    i, j = 1, 5  # far apart: many pixels of i are hidden in j
    c = gt_correspondences(indoor, i, j)
    depth_j = indoor.views[j].depth_m
    uj = c.uv_j_px.round().long()
    at_j = depth_j[uj[:, 1].clamp(0, 71), uj[:, 0].clamp(0, 95)]
    agree = ((at_j - c.depth_j_m).abs() <= 0.05 * c.depth_j_m).float().mean()
    assert float(agree) > 0.95
    # pixels of i that land inside j but were rejected are mostly hidden behind j's surface
    T_i, T_j, K = indoor.cam_from_world[i], indoor.cam_from_world[j], indoor.K
    v, u = torch.meshgrid(torch.arange(72.0), torch.arange(96.0), indexing="ij")
    uv_i = torch.stack([u, v], -1).reshape(-1, 2).double()
    uv_p, z_p = reproject_pixels(uv_i[None], indoor.views[i].depth_m.reshape(1, -1).double(), K, T_i, K, T_j)
    uv_p, z_p = uv_p[0], z_p[0]
    inside = (z_p > 0) & (uv_p[:, 0] > 0) & (uv_p[:, 0] < 95) & (uv_p[:, 1] > 0) & (uv_p[:, 1] < 71)
    kept = torch.zeros(len(uv_i), dtype=torch.bool)
    kept[(c.uv_i_px[:, 1].long() * 96 + c.uv_i_px[:, 0].long())] = True
    rejected = inside & ~kept
    assert int(rejected.sum()) > 200
    rp = uv_p[rejected].round().long()
    nearest_3x3 = -torch.nn.functional.max_pool2d(-depth_j[None, None], 3, stride=1, padding=1)[0, 0]
    surface = nearest_3x3[rp[:, 1], rp[:, 0]].double()  # an occluder may cover only part of the pixel
    hidden = surface < (1 - 5e-4) * z_p[rejected]  # posters and rugs hide what lies millimetres behind
    assert float(hidden.double().mean()) > 0.95


def test_correspondence_subsampling_and_arguments(indoor: SyntheticScene) -> None:
    a = gt_correspondences(indoor, 0, 1, max_points=300, seed=4)
    b = gt_correspondences(indoor, 0, 1, max_points=300, seed=4)
    c = gt_correspondences(indoor, 0, 1, max_points=300, seed=5)
    assert 0 < len(a.uv_i_px) <= 300 and torch.equal(a.uv_i_px, b.uv_i_px)
    assert not torch.equal(a.uv_i_px, c.uv_i_px)
    strict = gt_correspondences(indoor, 0, 1, occlusion_tol=0.0)
    loose = gt_correspondences(indoor, 0, 1)
    assert len(strict.uv_i_px) < len(loose.uv_i_px)  # float32 depth: exact equality rarely holds
    with pytest.raises(ValueError):
        gt_correspondences(indoor, 0, 99)


# --------------------------------------------------------------------------- determinism


def test_same_config_gives_identical_bytes() -> None:
    cfg = _config(n_views=3, width=40, height=30, noise_sigma=2.0, gt_points=2_000)
    a, b = generate_scene(cfg), generate_scene(cfg)
    for va, vb in zip(a.views, b.views):
        assert torch.equal(va.rgb, vb.rgb) and va.depth_m.numpy().tobytes() == vb.depth_m.numpy().tobytes()
    assert torch.equal(a.cam_from_world, b.cam_from_world) and torch.equal(
        a.gt_points.points_world, b.gt_points.points_world
    )
    other = generate_scene(cfg.replace(seed=4))
    assert not torch.equal(a.views[0].depth_m, other.views[0].depth_m)
    clean = generate_scene(cfg.replace(noise_sigma=0.0))
    assert torch.equal(clean.views[0].depth_m, a.views[0].depth_m)  # noise touches colour only
    residual = a.views[0].rgb.float() - clean.views[0].rgb.float()
    assert 1.5 < float(residual.std()) < 2.5


# --------------------------------------------------------------------------- GT geometry


def test_gt_points_lie_on_surfaces_seen_by_some_view(indoor: SyntheticScene) -> None:
    pts = indoor.gt_points.points_world
    assert 3_000 < len(pts) < 20_000  # the observed share of 20k samples
    sdf = signed_distance(indoor.geometry.primitives, pts)
    own = sdf[torch.arange(len(pts)), indoor.gt_points.prim_id]
    assert float(own.abs().max()) < 1e-9
    # independent check through the depth maps: each point matches some view's depth
    seen = torch.zeros(len(pts), dtype=torch.bool)
    for T, view in zip(indoor.cam_from_world, indoor.views):
        uv, z = project_points(transform_points(T, pts), indoor.K)
        r, c = uv[:, 1].round().long(), uv[:, 0].round().long()
        ok = (z > 0) & (r >= 0) & (r < 72) & (c >= 0) & (c < 96)
        d = torch.zeros_like(z)
        d[ok] = view.depth_m[r[ok], c[ok]].double()
        seen |= ok & ((d - z).abs() < 0.03 * z)
    assert float(seen.float().mean()) > 0.97


def test_gt_coverage_all_keeps_every_sample() -> None:
    scene = generate_scene(_config(n_views=2, width=32, height=24, gt_points=3_000, gt_coverage="all"))
    assert len(scene.gt_points.points_world) == 3_000


def test_ply_roundtrip_and_errors(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).normal(size=(50, 3))
    write_ply_points(tmp_path / "a.ply", pts, -pts)
    p, n = read_ply_points(tmp_path / "a.ply")
    np.testing.assert_allclose(p, pts, rtol=1e-6)
    np.testing.assert_allclose(n, -pts, rtol=1e-6)
    (tmp_path / "bad.ply").write_bytes((tmp_path / "a.ply").read_bytes()[:-10])
    with pytest.raises(BadInputError, match="truncated"):
        read_ply_points(tmp_path / "bad.ply")


# --------------------------------------------------------------------------- disk format and cache


def test_write_scene_manifest_matches_memory(indoor: SyntheticScene, tmp_path: Path) -> None:
    out = tmp_path / "scene"
    manifest = write_scene(indoor, out)
    loaded = read_scene_manifest(out)
    assert loaded == manifest and loaded.root == str(out.resolve())
    assert json.loads((out / "manifest.json").read_text())["root"] == "."  # relocatable directory
    assert loaded.dataset == "synthetic" and loaded.has_gt_poses and len(loaded.views) == 8
    assert loaded.gt is not None and loaded.gt.eval_preset == "synthetic" and loaded.gt.geometry_kind == "points"
    prov = loaded.provenance
    assert prov["config"] == indoor.config.to_dict() and prov["config_key"] == indoor.config.key()
    assert prov["seed"] == 3 and prov["generator_version"]
    for k, rec in enumerate(loaded.views):
        assert rec.gt is not None and rec.gt.depth_format == "npy" and rec.gt.depth_scale == 1.0
        rgb = np.array(Image.open(loaded.resolve(rec.image_path)))
        assert np.array_equal(rgb, indoor.views[k].rgb.numpy()) and (rec.width, rec.height) == (96, 72)
        depth = np.load(loaded.resolve(rec.gt.depth_path))
        assert depth.dtype == np.float32 and np.array_equal(depth, indoor.views[k].depth_m.numpy())
        mask = np.array(Image.open(loaded.resolve(rec.gt.mask_path)))
        assert np.array_equal(mask != 1, indoor.views[k].valid.numpy())
        assert np.allclose(np.array(rec.gt.K), indoor.K.numpy())
        assert np.allclose(np.array(rec.gt.cam_from_world), indoor.cam_from_world[k].numpy(), atol=1e-15)
        ids = np.array(Image.open(out / "ids" / f"{rec.name}.png")).astype(np.int64) - 1
        assert np.array_equal(ids, indoor.views[k].prim_id.numpy())
    pts, nrm = read_ply_points(loaded.resolve(loaded.gt.geometry_path))
    np.testing.assert_allclose(pts, indoor.gt_points.points_world.numpy(), atol=1e-5)
    assert nrm is not None and prov["gt_points"]["count"] == len(pts)


@pytest.mark.slow  # importing Open3D takes seconds
def test_gt_points_ply_reads_in_open3d(indoor: SyntheticScene, tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    write_ply_points(tmp_path / "gt.ply", indoor.gt_points.points_world.numpy(), indoor.gt_points.normals_world.numpy())
    cloud = o3d.io.read_point_cloud(str(tmp_path / "gt.ply"))
    np.testing.assert_allclose(np.asarray(cloud.points), indoor.gt_points.points_world.numpy(), atol=1e-5)
    assert cloud.has_normals()


def test_write_scene_refuses_foreign_or_nonempty_dirs(indoor: SyntheticScene, tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(ArtifactError, match="not a synthetic scene"):
        write_scene(indoor, tmp_path, overwrite=True)
    assert (tmp_path / "notes.txt").exists()
    out = tmp_path / "scene"
    write_scene(indoor, out)
    with pytest.raises(ArtifactError, match="overwrite=True"):
        write_scene(indoor, out)
    write_scene(indoor, out, overwrite=True)


def test_load_or_generate_caches_by_config(tmp_path: Path) -> None:
    cfg = _config(n_views=2, width=32, height=24, gt_points=500)
    first = load_or_generate(cfg, tmp_path)
    stamp = (Path(first.root) / "manifest.json").stat().st_mtime_ns
    again = load_or_generate(cfg, tmp_path)
    assert again == first and (Path(first.root) / "manifest.json").stat().st_mtime_ns == stamp
    other = load_or_generate(cfg.replace(seed=9), tmp_path)
    assert other.root != first.root
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp")) == []  # no partial dirs
    depth = np.load(first.resolve(first.views[0].gt.depth_path))  # type: ignore[union-attr]
    assert depth.shape == (24, 32)
    # a cache directory that holds something else is reported, not silently reused
    (Path(first.root) / first.views[1].image_path).unlink()
    with pytest.raises(ArtifactError, match="lacks"):
        load_or_generate(cfg, tmp_path)


# --------------------------------------------------------------------------- config and CLI


@pytest.mark.parametrize(
    "bad",
    [
        {"n_views": 1},
        {"width": 8},
        {"fov_deg": 5.0},
        {"kind": "space"},
        {"trajectory": "fly"},
        {"noise_sigma": -1.0},
        {"n_objects": 100},
        {"gt_points": -5},
        {"seed": -1},
        {"colour": "red"},
        {"width": 64.5},
    ],
)
def test_invalid_configs_raise(bad: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        SyntheticSceneConfig.from_dict(bad)


def test_presets_are_valid_and_distinct() -> None:
    names = ("demo", "train", "eval-indoor", "eval-outdoor")
    configs = [SyntheticSceneConfig.preset(n) for n in names]
    assert len({c.key() for c in configs}) == 4
    demo = configs[0]
    assert demo.kind == "indoor" and 8 <= demo.n_views <= 12 and (demo.width, demo.height) == (192, 144)
    assert configs[3].kind == "outdoor"
    assert SyntheticSceneConfig.from_json(demo.to_json()) == demo
    with pytest.raises(ConfigError):
        SyntheticSceneConfig.preset("nope")


def test_cli_generate_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    args = [
        "generate",
        "--preset",
        "train",
        "--set",
        "n_views=2",
        "--set",
        "width=32",
        "--set",
        "height=24",
        "--set",
        "gt_points=100",
        "--set",
        "kind=outdoor",
        str(out),
    ]
    assert cli_main(args) == 0
    manifest = read_scene_manifest(out)
    assert manifest.provenance["config"]["kind"] == "outdoor" and len(manifest.views) == 2
    assert cli_main(["generate", "--set", "n_views=1", str(tmp_path / "x")]) == 2
    assert "n_views" in capsys.readouterr().err


# --------------------------------------------------------------------------- shipped sample and SIFT


def _assert_same_json(fresh: object, shipped: object, where: str = "manifest") -> None:
    if isinstance(fresh, float) or isinstance(shipped, float):
        assert isinstance(fresh, int | float) and isinstance(shipped, int | float), where
        assert math.isclose(fresh, shipped, rel_tol=1e-12, abs_tol=1e-12), (where, fresh, shipped)
    elif isinstance(fresh, dict):
        assert isinstance(shipped, dict) and fresh.keys() == shipped.keys(), where
        for k in fresh:
            _assert_same_json(fresh[k], shipped[k], f"{where}.{k}")
    elif isinstance(fresh, list):
        assert isinstance(shipped, list) and len(fresh) == len(shipped), where
        for i, (x, y) in enumerate(zip(fresh, shipped, strict=True)):
            _assert_same_json(x, y, f"{where}[{i}]")
    else:
        assert fresh == shipped, (where, fresh, shipped)


def test_shipped_sample_is_current_and_small(sample_dir: Path) -> None:
    if not SAMPLE.is_dir():
        pytest.fail("data/sample_scene is missing: run `python -m selfgeom.datasets.synthetic sample`")
    size = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert size <= 5 * 1024 * 1024, f"sample is {size / 2**20:.2f} MB"
    fresh, shipped = (
        sorted(p.relative_to(sample_dir) for p in sample_dir.rglob("*") if p.is_file()),
        sorted(p.relative_to(SAMPLE) for p in SAMPLE.rglob("*") if p.is_file()),
    )
    assert fresh == shipped
    # the poses are products of float64 matrices: the last bit depends on the CPU's BLAS kernels
    # (seen between an Intel and an AMD machine), so numbers compare to 1e-12, everything else exactly
    _assert_same_json(
        json.loads((sample_dir / "manifest.json").read_text()), json.loads((SAMPLE / "manifest.json").read_text())
    )
    for rel in fresh:
        if rel.suffix == ".png":  # compare pixels: PNG bytes depend on the zlib build
            assert np.array_equal(np.array(Image.open(sample_dir / rel)), np.array(Image.open(SAMPLE / rel))), rel
        elif rel.suffix == ".npy":
            assert (sample_dir / rel).read_bytes() == (SAMPLE / rel).read_bytes(), rel
    a, _ = read_ply_points(sample_dir / "gt_points.ply")
    b, _ = read_ply_points(SAMPLE / "gt_points.ply")
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_sift_finds_and_matches_many_features(sample_dir: Path) -> None:
    manifest = read_scene_manifest(sample_dir)
    sift = cv2.SIFT_create()
    feats, geo = [], []
    for rec in manifest.views:
        grey = cv2.cvtColor(np.array(Image.open(manifest.resolve(rec.image_path))), cv2.COLOR_RGB2GRAY)
        feats.append(sift.detectAndCompute(grey, None))
        assert rec.gt is not None
        geo.append(
            (
                torch.tensor(rec.gt.K, dtype=torch.float64),
                torch.tensor(rec.gt.cam_from_world, dtype=torch.float64),
                torch.from_numpy(np.load(manifest.resolve(rec.gt.depth_path))).double(),
            )
        )
    assert min(len(k) for k, _ in feats) >= 150
    correct, total = [], 0
    for i in range(len(feats) - 1):
        (k0, d0), (k1, d1) = feats[i], feats[i + 1]
        good = [m for m, n in cv2.BFMatcher().knnMatch(d0, d1, k=2) if m.distance < 0.8 * n.distance]
        uv0 = torch.tensor([k0[m.queryIdx].pt for m in good], dtype=torch.float64)
        uv1 = torch.tensor([k1[m.trainIdx].pt for m in good], dtype=torch.float64)
        (K0, T0, D0), (K1, T1, _) = geo[i], geo[i + 1]
        z0 = D0[uv0[:, 1].round().long(), uv0[:, 0].round().long()]
        uv_gt, _ = reproject_pixels(uv0[None], z0[None], K0, T0, K1, T1)
        correct.append(int(((uv_gt[0] - uv1).norm(dim=1) < 3.0).sum()))
        total += len(good)
    assert float(np.median(correct)) >= 25, correct
    assert sum(correct) / total >= 0.6
