"""DA3 benchmark layouts (7Scenes, ETH3D, ScanNet++, HiRoom) on tiny fixtures in their real layout."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from selfgeom.datasets import da3
from selfgeom.datasets.da3 import eth3d, hiroom, scannetpp
from selfgeom.datasets.gt_depth import read_gt_depth, read_gt_valid_mask
from selfgeom.datasets.folder import load_folder
from selfgeom.datasets.registry import detect_kind, list_scenes, load_scene
from selfgeom.pipeline.config import dataset_from_path
from selfgeom.datasets.sampling import da3_sample_indices
from selfgeom.errors import BadInputError


def _rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, 1.0, 3)
    return T


def _img(path: Path, w: int, h: int, seed: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)


def test_scene_lists_match_constants() -> None:
    assert da3.SEVENSCENES_SCENES == ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
    assert len(da3.ETH3D_SCENES) == 11 and "terrace" not in da3.ETH3D_SCENES and "meadow" not in da3.ETH3D_SCENES
    assert len(da3.SCANNETPP_SCENES) == 20 == len(set(da3.SCANNETPP_SCENES))
    assert da3.ETH3D_FILTER_KEYS["relief"][0] == "427.JPG" and da3.ETH3D_FILTER_KEYS["relief"][-1] == "438.JPG"
    assert len(da3.ETH3D_FILTER_KEYS["relief"]) == 12 and len(da3.ETH3D_FILTER_KEYS["relief_2"]) == 11
    assert da3.ETH3D_FILTER_KEYS["electro"][-1] == "9298.JPG"
    assert da3.DA3_EVAL_PRESETS == {k: k for k in ("7scenes", "eth3d", "scannetpp", "hiroom")}


# --------------------------------------------------------------------------------------- 7Scenes


def _sevenscenes(root: Path, scene: str, frames: list[int], seq: str = "seq-01") -> dict[str, np.ndarray]:
    """640x480 frames (the fixed K's resolution); returns frame stem -> camera-to-world."""
    folder = root / "7Scenes" / scene / seq
    folder.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", np.zeros((480, 640, 3), np.uint8))
    assert ok
    c2w = {}
    for i in frames:
        stem = f"frame-{i:06d}"
        (folder / f"{stem}.color.png").write_bytes(png.tobytes())
        T = np.linalg.inv(_rigid(i))
        np.savetxt(folder / f"{stem}.pose.txt", T)
        c2w[stem] = T
    return c2w


def test_sevenscenes_layout(tmp_path: Path) -> None:
    c2w = _sevenscenes(tmp_path, "chess", [0, 1, 2, 3, 5])
    folder = tmp_path / "7Scenes" / "chess" / "seq-01"
    (folder / "frame-000003.pose.txt").unlink()  # colour without pose: skipped
    np.savetxt(folder / "frame-000004.pose.txt", np.eye(4))  # pose without colour: skipped
    depth = np.full((480, 640), 1500, np.uint16)
    depth[0, :10] = 65535
    depth[1, :4] = 0
    cv2.imwrite(str(folder / "frame-000000.depth.png"), depth)
    (tmp_path / "7Scenes" / "meshes").mkdir()
    (tmp_path / "7Scenes" / "meshes" / "chess.ply").write_text("ply\n")
    m = load_scene("7scenes", tmp_path, scene="chess")
    assert m.scene_id == "7scenes-chess" and m.dataset == "7scenes"
    assert [v.name for v in m.views] == ["frame-000000", "frame-000001", "frame-000002", "frame-000005"]
    for v in m.views:
        np.testing.assert_allclose(np.array(v.gt.cam_from_world) @ c2w[v.name], np.eye(4), atol=1e-12)
        assert v.gt.K == ((585.0, 0.0, 320.0), (0.0, 585.0, 240.0), (0.0, 0.0, 1.0))
    assert m.views[0].image_path == "7Scenes/chess/seq-01/frame-000000.color.png"
    assert m.views[1].gt.depth_path is None  # no depth file: no GT mask
    d, valid = read_gt_depth(m, "frame-000000")
    assert valid.sum() == 480 * 640 - 14 and np.allclose(d[valid], 1.5)
    assert m.gt.geometry_path == "7Scenes/meshes/chess.ply" and m.gt.geometry_kind == "mesh"
    assert m.gt.eval_preset == "7scenes"
    assert list_scenes("7scenes", tmp_path) == ["chess"]


def test_sevenscenes_stairs_and_sampling(tmp_path: Path) -> None:
    _sevenscenes(tmp_path, "stairs", [0, 1, 499, 500], seq="seq-02")
    _sevenscenes(tmp_path, "stairs", [2, 3], seq="seq-01")  # not the protocol's sequence
    m = load_scene("7scenes", tmp_path, scene="stairs", check_images="header")
    assert [v.name for v in m.views] == ["frame-000000", "frame-000001", "frame-000499"]  # 500 slots
    _sevenscenes(tmp_path, "fire", list(range(130)))
    m = load_scene("7scenes", tmp_path, scene="fire", max_frames=100, check_images="header")
    sel = da3_sample_indices(130, 100)
    assert [v.name for v in m.views] == [f"frame-{i:06d}" for i in sel]
    assert m.provenance["frame_indices"] == sel and m.provenance["num_frames_total"] == 130


def test_sevenscenes_bad_input(tmp_path: Path) -> None:
    _sevenscenes(tmp_path, "heads", [0, 1])
    folder = tmp_path / "7Scenes" / "heads" / "seq-01"
    np.savetxt(folder / "frame-000001.pose.txt", np.eye(3))
    with pytest.raises(BadInputError, match="4x4") as exc:
        load_scene("7scenes", tmp_path, scene="heads")
    assert "frame-000001.pose.txt" in str(exc.value)
    np.savetxt(folder / "frame-000001.pose.txt", np.eye(4))
    cv2.imwrite(str(folder / "frame-000001.color.png"), np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(BadInputError, match="32x24 but its calibration"):
        load_scene("7scenes", tmp_path, scene="heads")
    (folder / "frame-000001.color.png").unlink()
    with pytest.raises(BadInputError, match="1 usable view") as exc:
        load_scene("7scenes", tmp_path, scene="heads")
    assert exc.value.scene == "7scenes-heads" and "seq-01" in str(exc.value.path)
    with pytest.raises(BadInputError, match="unknown 7Scenes scene"):
        load_scene("7scenes", tmp_path, scene="kitchen")


def _download_sequence(folder: Path, frames: list[int], ext: str) -> dict[str, np.ndarray]:
    """A sequence as 7-Scenes is downloaded: colour, depth and pose of each frame in one folder."""
    folder.mkdir(parents=True, exist_ok=True)
    c2w = {}
    for i in frames:
        stem = f"frame-{i:06d}"
        _img(folder / f"{stem}.color.{ext}", 640, 480, i)
        assert cv2.imwrite(str(folder / f"{stem}.depth.png"), np.full((480, 640), 1200 + i, np.uint16))
        c2w[stem] = np.linalg.inv(_rigid(i))
        np.savetxt(folder / f"{stem}.pose.txt", c2w[stem])
    return c2w


def test_sevenscenes_download_layout_is_detected(tmp_path: Path) -> None:
    c2w = _download_sequence(tmp_path / "chess" / "seq-01", [0, 1, 2, 10], "jpg")
    _download_sequence(tmp_path / "chess" / "seq-02", [0, 1], "png")
    _download_sequence(tmp_path / "fire" / "seq-03", [5, 6], "png")
    seq = tmp_path / "chess" / "seq-01"
    assert detect_kind(seq) == ("7scenes", seq, ())
    assert detect_kind(tmp_path) == ("7scenes", tmp_path, ())
    assert list_scenes("7scenes", tmp_path) == ["chess/seq-01", "chess/seq-02", "fire/seq-03"]
    assert list_scenes("7scenes", tmp_path / "chess") == ["seq-01", "seq-02"]
    config = dataset_from_path(tmp_path)
    assert (config.kind, config.root) == ("7scenes", str(tmp_path.absolute()))
    for m in (load_scene("7scenes", tmp_path, scene="chess/seq-01"), load_scene("7scenes", seq)):
        assert m.scene_id == "chess-seq-01" and m.dataset == "7scenes" and m.gt.eval_preset == "7scenes"
        assert m.gt.geometry_path is None  # downloads have no mesh: pose and depth metrics only
        assert [v.name for v in m.views] == ["frame-000000", "frame-000001", "frame-000002", "frame-000010"]
        assert [v.image_path for v in m.views][-1] == "frame-000010.color.jpg"
        for v in m.views:
            np.testing.assert_allclose(np.array(v.gt.cam_from_world) @ c2w[v.name], np.eye(4), atol=1e-9)
            assert v.gt.K == ((585.0, 0.0, 320.0), (0.0, 585.0, 240.0), (0.0, 0.0, 1.0))
        d, valid = read_gt_depth(m, "frame-000002")
        assert valid.all() and np.allclose(d, 1.202)
    png = load_scene("7scenes", tmp_path, scene="chess/seq-02")
    assert png.scene_id == "chess-seq-02" and png.views[0].image_path == "frame-000000.color.png"
    with pytest.raises(BadInputError, match="no 7Scenes DA3 root"):
        load_scene("7scenes", tmp_path, scene="chess/seq-09")
    # Loaded as a plain folder, the depth maps are not taken as views.
    assert [v.name for v in load_folder(seq).views] == [f"frame-0000{i:02d}.color.jpg" for i in (0, 1, 2, 10)]


def test_da3_roots_and_scene_dirs_are_detected(tmp_path: Path) -> None:
    _eth3d(tmp_path / "eth3d", "courtyard", ["dslr_images/DSC_0001.JPG", "dslr_images/DSC_0002.JPG"],
           ["dslr_images/DSC_0001.JPG", "dslr_images/DSC_0002.JPG"])  # fmt: skip
    assert detect_kind(tmp_path / "eth3d") == ("eth3d", tmp_path / "eth3d", ())
    assert detect_kind(tmp_path / "eth3d" / "courtyard") == ("eth3d", tmp_path / "eth3d", ("courtyard",))
    config = dataset_from_path(tmp_path / "eth3d" / "courtyard")
    assert config.kind == "eth3d" and config.scenes == ("courtyard",)
    _sevenscenes(tmp_path / "da3-7scenes", "heads", [0, 1])
    assert detect_kind(tmp_path / "da3-7scenes") == ("7scenes", tmp_path / "da3-7scenes", ())
    (tmp_path / "hiroom").mkdir()
    (tmp_path / "hiroom" / hiroom.SCENE_LIST).write_text("a/b/c\n")
    assert detect_kind(tmp_path / "hiroom")[0] == "hiroom"
    (tmp_path / "empty").mkdir()
    assert detect_kind(tmp_path / "empty") is None and detect_kind(tmp_path / "missing") is None


# --------------------------------------------------------------------------------------- ETH3D


def _eth3d(root: Path, scene: str, names: list[str], write: list[str]) -> dict[str, np.ndarray]:
    """images.txt lists ``names`` in that order; images exist for ``write``."""
    sdir = root / scene
    (sdir / "dslr_calibration_jpg").mkdir(parents=True)
    (sdir / "dslr_calibration_jpg" / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# Number of cameras: 1\n0 THIN_PRISM_FISHEYE 32 24 30.5 31.5 16.25 12.75 0.01 0.02 0 0 0 0 0 0\n"
    )
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(names)}"]  # fmt: skip
    poses = {}
    for i, name in enumerate(names):
        T = _rigid(100 + i)
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        vals = " ".join(repr(float(v)) for v in (w, x, y, z, *T[:3, 3]))
        lines += [f"{i + 1} {vals} 0 {name}", "1.0 2.0 -1" if i % 2 else ""]
        poses[name] = T
    (sdir / "dslr_calibration_jpg" / "images.txt").write_text("\n".join(lines) + "\n")
    for i, name in enumerate(write):
        _img(sdir / "images" / name, 32, 24, i)
    (sdir / "combined_mesh.ply").write_text("ply\n")
    return poses


def test_eth3d_layout(tmp_path: Path) -> None:
    names = [f"dslr_images/DSC_0{n}.JPG" for n in (600, 587, 590, 601, 599, 602)]
    poses = _eth3d(tmp_path, "playground", names, write=[n for n in names if "602" not in n])
    sdir = tmp_path / "playground"
    gt_depth = np.full((24, 32), 7.5, np.float32)
    gt_depth[0, :3] = np.inf
    gt_depth[1, :2] = 0
    (sdir / "ground_truth_depth" / "dslr_images").mkdir(parents=True)
    gt_depth.tofile(sdir / "ground_truth_depth" / "dslr_images" / "DSC_0600.JPG")
    mask = np.zeros((24, 32), np.uint8)
    mask[5] = 1
    (sdir / "masks_for_images" / "dslr_images").mkdir(parents=True)
    cv2.imwrite(str(sdir / "masks_for_images" / "dslr_images" / "DSC_0600.png"), mask)
    cv2.imwrite(str(sdir / "masks_for_images" / "dslr_images" / "DSC_0601.png"), mask)
    m = load_scene("eth3d", tmp_path, scene="playground")
    # images.txt order; 587 and 590 are filter keys of playground; 602 has no image.
    assert [v.name for v in m.views] == [
        "dslr_images/DSC_0600.JPG",
        "dslr_images/DSC_0601.JPG",
        "dslr_images/DSC_0599.JPG",
    ]
    assert m.provenance["num_filtered"] == 2 and m.provenance["num_missing"] == 1
    assert m.provenance["da3_principal_point_offset_px"] == 0.5
    for v in m.views:
        np.testing.assert_allclose(np.array(v.gt.cam_from_world), poses[v.name], atol=1e-12)
        np.testing.assert_allclose(np.array(v.gt.K), [[30.5, 0, 15.75], [0, 31.5, 12.25], [0, 0, 1]])
    depth, valid = read_gt_depth(m, 0)
    assert valid.sum() == 24 * 32 - 5 - 32 and np.all(depth[valid] == 7.5)
    v1 = read_gt_valid_mask(m, 1)  # mask without depth: the mask alone (DA3: depth = ones)
    assert v1 is not None and not v1[5].any() and v1.sum() == 24 * 32 - 32
    assert read_gt_valid_mask(m, 2) is None
    assert m.gt.geometry_path == "playground/combined_mesh.ply" and m.gt.eval_preset == "eth3d"
    assert eth3d.is_filtered("relief", "dslr_images/DSC_0427.JPG")
    assert not eth3d.is_filtered("courtyard", "dslr_images/DSC_0427.JPG")


def test_eth3d_bad_input(tmp_path: Path) -> None:
    names = ["dslr_images/a.JPG", "dslr_images/b.JPG"]
    _eth3d(tmp_path, "office", names, write=names)
    cams = tmp_path / "office" / "dslr_calibration_jpg" / "cameras.txt"
    cams.write_text("0 PINHOLE 32 24 30\n")
    with pytest.raises(BadInputError, match="malformed camera line") as exc:
        load_scene("eth3d", tmp_path, scene="office")
    assert "cameras.txt" in str(exc.value)
    cams.write_text("0 PINHOLE 64 48 30 30 32 24\n")
    with pytest.raises(BadInputError, match="cameras.txt"):  # images are 32x24
        load_scene("eth3d", tmp_path, scene="office")
    with pytest.raises(BadInputError, match="calibration file is missing"):
        load_scene("eth3d", tmp_path, scene="kicker")


# --------------------------------------------------------------------------------------- ScanNet++


def _scannetpp(root: Path, scene: str) -> dict[str, np.ndarray]:
    base = root / scene / "merge_dslr_iphone"
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 30.0, 40, 30)
    cam.params = [30.0, 31.0, 20.25, 15.5, -0.1, 0.02, 0.001, -0.002]
    rec.add_camera_with_trivial_rig(cam)
    dslr = pycolmap.Camera.create_from_model_name(2, "PINHOLE", 50.0, 64, 48)
    rec.add_camera_with_trivial_rig(dslr)
    names = ["iphone/frame_9.jpg", "dslr/DSC_0001.JPG", "iphone/frame_10.jpg", "iphone/frame_11.jpg"]
    poses = {}
    for i, name in enumerate(names):
        T = _rigid(200 + i)
        poses[name] = T
        cid = 2 if name.startswith("dslr") else 1
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=cid, image_id=i + 1), pycolmap.Rigid3d(T[:3])
        )
        if name != "iphone/frame_11.jpg":
            _img(base / "images" / name, 40 if cid == 1 else 64, 30 if cid == 1 else 48, i)
    model = base / "colmap" / "sparse_render_rgb"
    model.mkdir(parents=True)
    rec.write_binary(str(model))
    depth = np.full((30, 40), 2000, np.uint16)
    depth[:, :20] = 0
    (base / "render_depth").mkdir()
    cv2.imwrite(str(base / "render_depth" / "frame_10.png"), depth)
    (root / scene / "scans").mkdir()
    (root / scene / "scans" / "mesh_aligned_0.05.ply").write_text("ply\n")
    return poses


def test_scannetpp_layout(tmp_path: Path) -> None:
    scene = da3.SCANNETPP_SCENES[0]
    poses = _scannetpp(tmp_path, scene)
    m = load_scene("scannetpp", tmp_path, scene=scene)
    # Lexicographic order of the iPhone names (frame_10 < frame_9); frame_11 has no image.
    assert [v.name for v in m.views] == ["iphone/frame_10.jpg", "iphone/frame_9.jpg"]
    assert m.scene_id == f"scannetpp-{scene}"
    for v in m.views:
        np.testing.assert_allclose(np.array(v.gt.cam_from_world), poses[v.name], atol=1e-12)
        np.testing.assert_allclose(np.array(v.gt.K), [[30, 0, 19.75], [0, 31, 15.0], [0, 0, 1]])
    assert m.views[0].image_path == f"{scene}/merge_dslr_iphone/images/iphone/frame_10.jpg"
    depth, valid = read_gt_depth(m, "iphone/frame_10.jpg")
    assert valid[:, 20:].all() and not valid[:, :20].any() and np.allclose(depth[valid], 2.0)
    assert m.views[1].gt.depth_path is None
    mask = scannetpp.read_protocol_valid_mask(m, "iphone/frame_10.jpg")
    assert mask is not None and mask.shape == scannetpp.FUSION_HW
    # Linear resizing blends the 0 | 2 m edge (source x = 19 | 20 -> 498.7 | 524.3): the blend counts as valid.
    assert mask[:, 499:].all() and not mask[:, :498].any()
    assert scannetpp.read_protocol_valid_mask(m, "iphone/frame_9.jpg") is None
    K_raw, dist, K_new, roi = scannetpp.undistorted_camera(m, "iphone/frame_10.jpg")
    np.testing.assert_array_equal(K_raw, np.array(m.views[0].gt.K))
    np.testing.assert_allclose(dist, [-0.1, 0.02, 0.001, -0.002, 0.0])
    K_cv, roi_cv = cv2.getOptimalNewCameraMatrix(K_raw, dist, (40, 30), 1, (40, 30))
    np.testing.assert_allclose(K_new, K_cv) and roi == tuple(roi_cv)
    assert not np.allclose(K_new, K_raw)
    assert m.gt.geometry_path == f"{scene}/scans/mesh_aligned_0.05.ply" and m.gt.eval_preset == "scannetpp"
    assert list_scenes("scannetpp", tmp_path) == [scene]


# --------------------------------------------------------------------------------------- HiRoom


def _hiroom(root: Path, scene: str) -> dict[str, np.ndarray]:
    sdir = root / "data" / scene
    K = np.array([[29.0, 0, 15.5], [0, 29.0, 11.5], [0, 0, 1]])
    (sdir / "pose").mkdir(parents=True)
    np.save(sdir / "cam_K.npy", K.astype(np.float32))
    poses = {}
    for i, name in enumerate(["00001.jpg", "00000.jpg", "00002.jpg", "00003.jpg"]):
        _img(sdir / "image" / name, 32, 24, i)
        frame = name.split(".")[0]
        if frame != "00002":
            T = _rigid(300 + i).astype(np.float32)
            np.save(sdir / "pose" / f"{frame}.npy", T)
            poses[name] = T.astype(np.float64)
    (sdir / "depth").mkdir()
    (sdir / "aliasing_mask").mkdir()
    depth = np.full((24, 32), 3000, np.uint16)
    cv2.imwrite(str(sdir / "depth" / "00000.png"), depth)
    alias = np.zeros((24, 32), np.uint8)
    alias[3] = 255
    cv2.imwrite(str(sdir / "aliasing_mask" / "00000.png"), alias)
    cv2.imwrite(str(sdir / "aliasing_mask" / "00001.png"), alias)  # ignored: no depth file for 00001
    pcd = hiroom.gt_point_cloud_path(root, scene)
    pcd.parent.mkdir(parents=True, exist_ok=True)
    pcd.write_text("ply\n")
    return poses


def test_hiroom_layout(tmp_path: Path) -> None:
    (tmp_path / "selected_scene_list_val.txt").write_text("home/r1/cam0\n\nhome/r2/cam0\n")
    assert list_scenes("hiroom", tmp_path) == ["home/r1/cam0", "home/r2/cam0"]
    poses = _hiroom(tmp_path, "home/r1/cam0")
    m = load_scene("hiroom", tmp_path, scene="home/r1/cam0")
    assert m.scene_id == "hiroom-home-r1-cam0"
    assert [v.name for v in m.views] == ["00000.jpg", "00001.jpg", "00003.jpg"]  # 00002 has no pose
    for v in m.views:
        np.testing.assert_allclose(np.array(v.gt.cam_from_world), poses[v.name], atol=1e-7)
        assert v.gt.K == ((29.0, 0.0, 15.5), (0.0, 29.0, 11.5), (0.0, 0.0, 1.0))
    depth, valid = read_gt_depth(m, "00000.jpg")
    assert not valid[3].any() and valid.sum() == 23 * 32
    np.testing.assert_allclose(depth[valid], 3000 / 65535 * 100, rtol=1e-6)
    assert m.views[1].gt.depth_path is None and m.views[1].gt.mask_path is None
    assert m.gt.geometry_path == "fused_pcd/home-r1-cam0.ply" and m.gt.geometry_kind == "points"
    assert m.gt.eval_preset == "hiroom"


def test_hiroom_bad_input(tmp_path: Path) -> None:
    with pytest.raises(BadInputError, match="scene list is missing"):
        list_scenes("hiroom", tmp_path)
    _hiroom(tmp_path, "a/b/c")
    np.save(tmp_path / "data" / "a/b/c" / "pose" / "00003.npy", np.eye(3))
    with pytest.raises(BadInputError, match="00003.npy"):
        load_scene("hiroom", tmp_path, scene="a/b/c")
    (tmp_path / "data" / "a/b/c" / "cam_K.npy").unlink()
    with pytest.raises(BadInputError, match="cam_K.npy"):
        load_scene("hiroom", tmp_path, scene="a/b/c")
