"""Generic loaders (folder, COLMAP bin/txt, Strecha, Middlebury) and the registry, on tiny
fixtures written in each dataset's real layout."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from selfgeom.datasets.colmap import load_colmap
from selfgeom.datasets.folder import load_folder
from selfgeom.datasets.images import read_image_rgb
from selfgeom.datasets.middlebury import load_middlebury
from selfgeom.datasets.registry import DatasetConfig, list_scenes, load_from_config, load_scene, scene_names
from selfgeom.datasets.sampling import da3_sample_indices
from selfgeom.datasets.strecha import load_strecha
from selfgeom.errors import BadInputError, ConfigError
from selfgeom.schemas.manifest import SceneManifest, ViewRecord

W, H = 32, 24


def _write_image(path: Path, seed: int = 0, size: tuple[int, int] = (W, H)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _rigid(seed: int) -> np.ndarray:
    """A random cam_from_world 4x4 looking roughly at the origin from ~3 m."""
    rng = np.random.default_rng(seed)
    R, _ = cv2.Rodrigues(rng.normal(0, 0.3, 3))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(0, 0.2, 3) + [0, 0, 3.0]
    return T


def _project(K: np.ndarray, T: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = K @ (T[:3, :3] @ X + T[:3, 3])
    return x[:2] / x[2]


# --------------------------------------------------------------------------------------- folder


def test_folder_natural_order_and_sizes(tmp_path: Path) -> None:
    for i, name in enumerate(["img10.png", "img2.jpg", "img1.png", "IMG3.png"]):
        _write_image(tmp_path / "scene" / name, i, size=(W + i, H))
    (tmp_path / "scene" / "notes.txt").write_text("not an image")
    (tmp_path / "scene" / "sub").mkdir()
    m = load_folder(tmp_path / "scene")
    assert [v.name for v in m.views] == ["img1.png", "img2.jpg", "IMG3.png", "img10.png"]
    assert [v.width for v in m.views] == [W + 2, W + 1, W + 3, W]
    assert all(v.gt is None for v in m.views) and m.scene_id == "scene" and m.dataset == "folder"
    assert m.resolve(m.views[0].image_path) == (tmp_path / "scene" / "img1.png").resolve()
    assert SceneManifest.from_json(m.to_json()) == m


def test_folder_skips_depth_maps_masks_and_label_images(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from PIL import Image

    d = tmp_path / "capture"
    _write_image(d / "0001.jpg", 1)
    _write_image(d / "0002.png", 2)
    Image.fromarray(np.random.default_rng(3).integers(0, 256, (H, W), dtype=np.uint8)).save(d / "0003.png")  # grey
    assert cv2.imwrite(str(d / "0004.png"), np.full((H, W), 1500, np.uint16))  # an unnamed 16-bit depth map
    _write_image(d / "frame-000001.depth.png", 5)  # named as a depth map
    _write_image(d / "0001_mask.png", 6)
    Image.fromarray(np.zeros((H, W), bool)).save(d / "binary.png")
    Image.fromarray(np.zeros((H, W), np.uint8)).convert("P").save(d / "labels.png")
    Image.fromarray(np.zeros((H, W), np.float32)).save(d / "0005.tif")
    with caplog.at_level(logging.WARNING, logger="selfgeom.datasets.folder"):
        m = load_folder(d)
    assert [v.name for v in m.views] == ["0001.jpg", "0002.png", "0003.png"]
    skipped = {f["name"]: f["why"] for f in m.provenance["skipped_files"]}
    assert set(skipped) == {
        "0004.png", "frame-000001.depth.png", "0001_mask.png", "binary.png", "labels.png", "0005.tif"
    }  # fmt: skip
    assert "depth" in skipped["frame-000001.depth.png"] and "mask" in skipped["0001_mask.png"]
    assert "I;16" in skipped["0004.png"] and "pixel format P" in skipped["labels.png"]
    assert "6 image files are not views" in caplog.text and "0004.png" in caplog.text


def test_folder_bad_images(tmp_path: Path) -> None:
    d = tmp_path / "s"
    for i in range(3):
        _write_image(d / f"{i}.png", i)
    _truncate(d / "1.png")
    with pytest.raises(BadInputError, match=r"truncated") as exc:
        load_folder(d)
    assert exc.value.path is not None and exc.value.path.endswith("1.png") and exc.value.scene == "s"
    # Header-only checking does not decode, so it cannot see the truncation.
    assert len(load_folder(d, check_images="header").views) == 3
    (d / "1.png").write_bytes(b"definitely not a PNG")
    with pytest.raises(BadInputError, match="not a readable image") as exc:
        load_folder(d, check_images="header")
    assert "1.png" in str(exc.value)


def test_read_image_rgb(tmp_path: Path) -> None:
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[..., 2] = 200  # red in OpenCV's BGR order
    cv2.imwrite(str(tmp_path / "red.png"), bgr)
    rgb = read_image_rgb(tmp_path / "red.png", expected_size=(W, H))
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8 and (rgb[..., 0] == 200).all() and (rgb[..., 1:] == 0).all()
    cv2.imwrite(str(tmp_path / "grey16.png"), np.full((H, W), 0x1234, np.uint16))
    assert (read_image_rgb(tmp_path / "grey16.png") == 0x12).all()
    cv2.imwrite(str(tmp_path / "rgba.png"), np.dstack([bgr, np.zeros((H, W), np.uint8)]))
    assert np.array_equal(read_image_rgb(tmp_path / "rgba.png"), rgb)
    with pytest.raises(BadInputError, match="calibration is for 64x48"):
        read_image_rgb(tmp_path / "red.png", expected_size=(64, 48))
    _truncate(tmp_path / "red.png")
    with pytest.raises(BadInputError, match="red.png"):
        read_image_rgb(tmp_path / "red.png")
    with pytest.raises(BadInputError, match="missing"):
        read_image_rgb(tmp_path / "none.png")


def test_folder_too_few_views(tmp_path: Path) -> None:
    _write_image(tmp_path / "one" / "a.png")
    with pytest.raises(BadInputError, match="1 usable view") as exc:
        load_folder(tmp_path / "one")
    assert exc.value.scene == "one" and exc.value.fix and exc.value.path
    with pytest.raises(BadInputError, match="does not exist"):
        load_folder(tmp_path / "nope")


# --------------------------------------------------------------------------------------- COLMAP


def _colmap_fixture(root: Path, fmt: str) -> dict[str, np.ndarray]:
    """4 images on 2 cameras (PINHOLE; SIMPLE_RADIAL with k != 0); returns name -> cam_from_world."""
    rec = pycolmap.Reconstruction()
    cam1 = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 30.0, W, H)
    cam1.params = [30.0, 31.0, 16.2, 11.7]
    cam2 = pycolmap.Camera.create_from_model_name(2, "SIMPLE_RADIAL", 28.0, 40, 30)
    cam2.params = [28.0, 20.5, 14.5, 0.05]
    rec.add_camera_with_trivial_rig(cam1)
    rec.add_camera_with_trivial_rig(cam2)
    poses = {}
    for i, name in enumerate(["img10.png", "img2.png", "img1.png", "img3.png"]):
        cam_id = 2 if name == "img3.png" else 1
        T = _rigid(i)
        poses[name] = T
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=cam_id, image_id=i + 1), pycolmap.Rigid3d(T[:3])
        )
        _write_image(root / "images" / name, i, size=(40, 30) if cam_id == 2 else (W, H))
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    (rec.write_binary if fmt == "bin" else rec.write_text)(str(model))
    return poses


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_colmap_model(tmp_path: Path, fmt: str, caplog: pytest.LogCaptureFixture) -> None:
    poses = _colmap_fixture(tmp_path, fmt)
    with caplog.at_level(logging.WARNING, logger="selfgeom.datasets.colmap"):
        m = load_colmap(tmp_path)
    assert "distortion" in caplog.text and "SIMPLE_RADIAL" in caplog.text
    assert [v.name for v in m.views] == ["img1.png", "img2.png", "img3.png", "img10.png"]
    rec = pycolmap.Reconstruction(tmp_path / "sparse" / "0")
    by_name = {im.name: im for im in rec.images.values()}
    X = np.array([0.1, -0.2, 0.3])
    for v in m.views:
        K, T = np.array(v.gt.K), np.array(v.gt.cam_from_world)
        np.testing.assert_allclose(T, poses[v.name], atol=1e-12)
        if v.name != "img3.png":  # pinhole camera: pycolmap projects in the corner convention
            uv_colmap = np.asarray(by_name[v.name].project_point(X))
            np.testing.assert_allclose(_project(K, T, X), uv_colmap - 0.5, atol=1e-9)
    K3 = np.array(m.views[2].gt.K)
    np.testing.assert_allclose(K3, [[28.0, 0, 20.0], [0, 28.0, 14.0], [0, 0, 1]])
    assert (m.views[2].width, m.views[2].height) == (40, 30)
    assert m.provenance["colmap_cameras"]["2"]["params"] == [28.0, 20.5, 14.5, 0.05]


def test_colmap_bin_and_txt_agree_and_old_layout(tmp_path: Path) -> None:
    _colmap_fixture(tmp_path / "b", "bin")
    _colmap_fixture(tmp_path / "t", "txt")
    mb, mt = load_colmap(tmp_path / "b"), load_colmap(tmp_path / "t")
    assert [v.gt for v in mb.views] == [v.gt for v in mt.views]
    # A COLMAP 3.x text model has no rigs/frames files.
    for f in ("rigs.txt", "frames.txt"):
        (tmp_path / "t" / "sparse" / "0" / f).unlink()
    assert [v.gt for v in load_colmap(tmp_path / "t").views] == [v.gt for v in mt.views]


def test_colmap_bad_input(tmp_path: Path) -> None:
    _colmap_fixture(tmp_path, "txt")
    (tmp_path / "images" / "img2.png").unlink()
    with pytest.raises(BadInputError, match="img2.png") as exc:
        load_colmap(tmp_path)
    assert "missing" in str(exc.value)
    _write_image(tmp_path / "images" / "img2.png", size=(W * 2, H * 2))
    with pytest.raises(BadInputError, match="calibration"):
        load_colmap(tmp_path)
    (tmp_path / "sparse" / "0" / "cameras.txt").write_text("1 PINHOLE not numbers\n")
    with pytest.raises(BadInputError, match="cannot read COLMAP model"):
        load_colmap(tmp_path)
    with pytest.raises(BadInputError, match="no COLMAP model"):
        load_colmap(tmp_path / "images")


# --------------------------------------------------------------------------------------- Strecha


def _strecha_fixture(
    root: Path, n: int = 3, size: tuple[int, int] = (W, H)
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    K = np.array([[27.5, 0, 15.2], [0, 27.6, 10.1], [0, 0, 1]])
    out = {}
    (root / "gt_dense_cameras").mkdir(parents=True)
    for i in range(n):
        name = f"{i:04d}.jpg"
        _write_image(root / "images" / name, i, size=size)
        T = _rigid(10 + i)
        R_c2w, C = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
        lines = [" ".join(f"{x:.12g}" for x in row) for row in K]
        lines += ["0 0 0"] + [" ".join(f"{x:.12g}" for x in row) for row in R_c2w]
        lines += [" ".join(f"{x:.12g}" for x in C), f"{W} {H}"]
        (root / "gt_dense_cameras" / f"{name}.camera").write_text("\n".join(lines) + "\n")
        out[name] = (K, T)
    (root / "images" / "K.txt").write_text("shared K, not an image\n")
    return out


def test_strecha(tmp_path: Path) -> None:
    truth = _strecha_fixture(tmp_path / "fountain")
    m = load_strecha(tmp_path / "fountain")
    assert [v.name for v in m.views] == ["0000.jpg", "0001.jpg", "0002.jpg"]
    for v in m.views:
        K, T = truth[v.name]
        np.testing.assert_allclose(np.array(v.gt.K), K)
        np.testing.assert_allclose(np.array(v.gt.cam_from_world), T, atol=1e-9)


def test_strecha_mismatches(tmp_path: Path) -> None:
    _strecha_fixture(tmp_path / "a")
    (tmp_path / "a" / "gt_dense_cameras" / "0001.jpg.camera").unlink()
    with pytest.raises(BadInputError, match="no GT camera file") as exc:
        load_strecha(tmp_path / "a")
    assert "0001.jpg" in str(exc.value)
    _strecha_fixture(tmp_path / "b")
    (tmp_path / "b" / "images" / "0002.jpg").unlink()
    with pytest.raises(BadInputError, match="without an image") as exc:
        load_strecha(tmp_path / "b")
    assert "0002.jpg.camera" in str(exc.value)
    _strecha_fixture(tmp_path / "c", size=(W // 2, H // 2))  # downscaled images, full-res calibration
    with pytest.raises(BadInputError, match="16x12 but its calibration") as exc:
        load_strecha(tmp_path / "c", check_images="header")
    assert "0000.jpg" in str(exc.value)
    _strecha_fixture(tmp_path / "d")
    cam = tmp_path / "d" / "gt_dense_cameras" / "0000.jpg.camera"
    cam.write_text("\n".join(cam.read_text().splitlines()[:8]))
    with pytest.raises(BadInputError, match="malformed Strecha camera"):
        load_strecha(tmp_path / "d")


# --------------------------------------------------------------------------------------- Middlebury


def _middlebury_fixture(root: Path, n: int = 3, declared: int | None = None) -> dict[str, np.ndarray]:
    K = np.array([[30.4, 0, 15.3], [0, 30.5, 12.1], [0, 0, 1]])
    rows, out = [], {}
    for i in range(n):
        name = f"templeSR{i + 1:04d}.png"
        _write_image(root / name, i)
        T = _rigid(20 + i)
        rows.append(
            " ".join(
                [
                    name,
                    *(f"{x:.15g}" for x in K.ravel()),
                    *(f"{x:.15g}" for x in T[:3, :3].ravel()),
                    *(f"{x:.15g}" for x in T[:3, 3]),
                ]
            )
        )
        out[name] = T
    (root / "templeSR_par.txt").write_text("\n".join([str(n if declared is None else declared), *rows]) + "\n")
    (root / "templeSR_ang.txt").write_text("ignored\n")
    return out


def test_middlebury(tmp_path: Path) -> None:
    truth = _middlebury_fixture(tmp_path / "temple")
    m = load_middlebury(tmp_path / "temple")
    assert [v.name for v in m.views] == list(truth)
    for v in m.views:
        np.testing.assert_allclose(np.array(v.gt.cam_from_world), truth[v.name], atol=1e-12)
        assert np.array(v.gt.K)[0, 0] == 30.4


def test_middlebury_bad_input(tmp_path: Path) -> None:
    _middlebury_fixture(tmp_path / "a", declared=4)
    with pytest.raises(BadInputError, match="declares 4 views but the file lists 3") as exc:
        load_middlebury(tmp_path / "a")
    assert "templeSR_par.txt" in str(exc.value)
    _middlebury_fixture(tmp_path / "b")
    (tmp_path / "b" / "templeSR0002.png").unlink()
    with pytest.raises(BadInputError, match="templeSR0002.png"):
        load_middlebury(tmp_path / "b")
    _middlebury_fixture(tmp_path / "c", n=1)
    with pytest.raises(BadInputError, match="1 usable view") as exc:
        load_middlebury(tmp_path / "c")
    assert exc.value.scene == "c" and "templeSR_par.txt" in str(exc.value.path)
    _middlebury_fixture(tmp_path / "d")
    par = tmp_path / "d" / "templeSR_par.txt"
    lines = par.read_text().splitlines()
    fields = lines[1].split()
    fields[10] = "2.0"  # scale a rotation entry: no longer a rotation
    par.write_text("\n".join([lines[0], " ".join(fields), *lines[2:]]) + "\n")
    with pytest.raises(BadInputError, match="not a rotation"):
        load_middlebury(tmp_path / "d")


# --------------------------------------------------------------------------------------- registry


def test_registry_dispatch_and_listing(tmp_path: Path) -> None:
    _strecha_fixture(tmp_path / "scenes" / "s10")
    _strecha_fixture(tmp_path / "scenes" / "s2")
    (tmp_path / "scenes" / "empty").mkdir()
    assert list_scenes("strecha", tmp_path / "scenes") == ["s2", "s10"]
    assert list_scenes("strecha", tmp_path / "scenes" / "s2") == ["s2"]
    m = load_scene("strecha", tmp_path / "scenes", scene="s10", max_frames=2)
    sel = da3_sample_indices(3, 2)
    assert m.scene_id == "s10" and m.provenance["frame_indices"] == sel
    assert [v.name for v in m.views] == [f"{i:04d}.jpg" for i in sel]
    assert load_scene("strecha", tmp_path / "scenes" / "s2", scene="s2").scene_id == "s2"
    _colmap_fixture(tmp_path / "c", "bin")
    (tmp_path / "c" / "sparse" / "0").rename(tmp_path / "c" / "model")
    m = load_scene("colmap", tmp_path / "c", model_dir="model", scene_id="my scene")
    assert m.scene_id == "my_scene" and len(m.views) == 4
    with pytest.raises(ConfigError, match="does not take options"):
        load_scene("strecha", tmp_path / "scenes", scene="s2", model_dir="x")
    with pytest.raises(ConfigError, match="unknown dataset kind"):
        load_scene("nerf", tmp_path)
    with pytest.raises(BadInputError, match="no strecha scene"):
        load_scene("strecha", tmp_path / "scenes", scene="s3")
    with pytest.raises(ConfigError, match="needs a scene"):
        load_scene("eth3d", tmp_path)


def test_dataset_config() -> None:
    cfg = DatasetConfig.preset("eth3d")
    assert (cfg.kind, cfg.root, cfg.max_frames, cfg.seed) == ("eth3d", "workspace/benchmark_dataset/eth3d", 100, 42)
    assert DatasetConfig.from_json(cfg.to_json()) == cfg and cfg.key() == DatasetConfig.from_json(cfg.to_json()).key()
    assert cfg.replace(max_frames=None).max_frames is None and cfg.replace(scenes=["a"]).scenes == ("a",)
    with pytest.raises(ConfigError, match="unknown keys"):
        DatasetConfig.from_dict({"kind": "folder", "root": "x", "frames": 3})
    with pytest.raises(ConfigError, match="not one of"):
        DatasetConfig(kind="nerf", root="x")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="max_frames"):
        DatasetConfig(kind="folder", root="x", max_frames=0)
    with pytest.raises(ConfigError, match="only apply"):
        DatasetConfig(kind="folder", root="x", model_dir="sparse")


def test_synthetic_manifest_and_config(tmp_path: Path) -> None:
    scene = tmp_path / "synth" / "room"
    views = []
    for i in range(3):
        _write_image(scene / "rgb" / f"{i:03d}.png", i)
        views.append(ViewRecord(name=f"{i:03d}", image_path=f"rgb/{i:03d}.png", width=W, height=H))
    SceneManifest(scene_id="room", root=".", views=tuple(views), dataset="synthetic").save(scene / "manifest.json")
    cfg = DatasetConfig(kind="synthetic", root=str(tmp_path / "synth"), max_frames=2)
    assert scene_names(cfg) == ["room"]
    m = load_from_config(cfg, "room")
    sel = da3_sample_indices(3, 2)
    assert Path(m.root) == scene.resolve() and [v.name for v in m.views] == [f"{i:03d}" for i in sel]
    assert m.provenance["frame_indices"] == sel
    data = json.loads((scene / "manifest.json").read_text())
    data["views"][1]["width"] = 99
    (scene / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(BadInputError, match="calibration is for 99x24"):
        load_scene("synthetic", scene)
