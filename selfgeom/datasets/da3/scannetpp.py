"""ScanNet++ (DA3 re-calibrated iPhone frames) in the DA3 benchmark layout
(``depth_anything_3/bench/datasets/scannetpp.py``).

Layout under ``root`` (DA3 default ``workspace/benchmark_dataset/scannetpp``)::

    {scene}/merge_dslr_iphone/colmap/sparse_render_rgb/{cameras,images,points3D}.{bin|txt}
    {scene}/merge_dslr_iphone/images/<COLMAP image name>     e.g. iphone/frame_000010.jpg
    {scene}/merge_dslr_iphone/render_depth/<stem>.png         uint16 mm
    {scene}/scans/mesh_aligned_0.05.ply                       GT mesh

Frame order: lexicographically sorted COLMAP image names containing ``"iphone"``, keeping those
whose image exists. ``K = params[:4]`` with ``cx, cy -= 0.5`` (the protocol's own conversion to
the centre convention; it matches ours). The model is fed the raw, distorted images, so the
manifest ``K`` is this raw pinhole part. For the TSDF colour images the protocol undistorts
OPENCV cameras with ``getOptimalNewCameraMatrix(alpha=1)`` and crops to the ROI; that camera is
recomputed by :func:`undistorted_camera` from the raw cameras kept in the provenance.

GT depth: the protocol's validity mask is ``render_depth`` in metres, *linearly* resized to
1024x768, ``> 0`` (:func:`read_protocol_valid_mask`); :func:`~selfgeom.datasets.gt_depth.read_gt_depth`
reads the same file at its own resolution, which must equal the image size.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from selfgeom.datasets._scene import SamplingOptions, ViewCandidate, cam_from_world_tuple, present_scenes, relpath
from selfgeom.datasets.colmap import camera_K, camera_record, read_colmap_model
from selfgeom.datasets.da3._protocol import protocol_manifest
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT, ViewRecord

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = [
    "DEPTH_SCALE_M",
    "EVAL_PRESET",
    "FUSION_HW",
    "MODEL_SUBDIR",
    "SCENES",
    "list_scenes",
    "load_scannetpp",
    "read_protocol_valid_mask",
    "undistorted_camera",
]

logger = logging.getLogger(__name__)

SCENES = (
    "09c1414f1b",
    "1ada7a0617",
    "40aec5fffa",
    "3e8bba0176",
    "acd95847c5",
    "578511c8a9",
    "5f99900f09",
    "c4c04e6d6c",
    "f3d64c30f8",
    "7bc286c1b6",
    "c5439f4607",
    "286b55a2bf",
    "fb5a96b1a2",
    "7831862f02",
    "38d58a7a31",
    "bde1e479ad",
    "9071e139d9",
    "21d970d8de",
    "bcd2436daf",
    "cc5237fd77",
)
"""``SCANNETPP_SCENES`` of ``depth_anything_3/utils/constants.py``."""

EVAL_PRESET = "scannetpp"
FUSION_HW = (768, 1024)
"""(height, width) of the protocol's fusion and GT-mask resolution."""
DEPTH_SCALE_M = 0.001
MODEL_SUBDIR = "merge_dslr_iphone/colmap/sparse_render_rgb"
_PINHOLE_FIRST = {"PINHOLE", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV"}


def list_scenes(root: str | Path) -> list[str]:
    """Protocol scenes present under ``root`` (missing ones are logged)."""
    r = Path(root)
    return present_scenes(SCENES, lambda s: r / s / MODEL_SUBDIR, dataset="ScanNet++", root=r)


def load_scannetpp(root: str | Path, scene: str, **sampling: Unpack[SamplingOptions]) -> SceneManifest:
    """One ScanNet++ scene as the protocol reads it; manifest root = ``root``."""
    r = Path(root).resolve()
    sid = f"scannetpp-{scene}"
    if scene not in SCENES:
        logger.warning("scene %s is not one of the 20 protocol scenes", scene)
    base = r / scene / "merge_dslr_iphone"
    mdir = r / scene / MODEL_SUBDIR
    rec = read_colmap_model(mdir, scene=sid)
    names = sorted(im.name for im in rec.images.values() if "iphone" in im.name)
    by_name = {im.name: im for im in rec.images.values()}
    candidates = []
    missing = 0
    cameras: dict[str, dict] = {}
    view_camera: dict[str, int] = {}
    Ks: dict[int, tuple[tuple[float, ...], ...]] = {}
    for name in names:
        im = by_name[name]
        img = base / "images" / name
        if not img.is_file() or not im.has_pose:
            missing += 1
            continue
        cam = rec.cameras[im.camera_id]
        if cam.model.name not in _PINHOLE_FIRST:
            raise BadInputError(
                f"camera {im.camera_id} has model {cam.model.name}; the protocol reads params[:4] as fx fy cx cy",
                scene=sid,
                path=mdir,
            )
        if im.camera_id not in Ks:
            Ks[im.camera_id] = camera_K(cam, scene=sid, path=mdir)
        depth = base / "render_depth" / f"{Path(name).name[:-4]}.png"
        gt = ViewGT(
            K=Ks[im.camera_id],
            cam_from_world=cam_from_world_tuple(
                im.cam_from_world().matrix(), scene=sid, path=mdir, what=f"pose of {name}"
            ),
            depth_path=relpath(depth, r) if depth.is_file() else None,
            depth_format="png_u16",
            depth_scale=DEPTH_SCALE_M,
        )
        candidates.append(
            ViewCandidate(
                name=name, image_path=img, gt=gt, expected_size=(int(cam.width), int(cam.height)), calib_path=mdir
            )
        )
        cameras[str(im.camera_id)] = camera_record(cam)
        view_camera[name] = int(im.camera_id)
    if missing:
        logger.info("scene %s: %d iPhone images missing on disk or unregistered", sid, missing)
    return protocol_manifest(
        "scannetpp",
        scene,
        r,
        candidates,
        geometry=r / scene / "scans" / "mesh_aligned_0.05.ply",
        kind="mesh",
        eval_preset=EVAL_PRESET,
        source=mdir,
        provenance={"colmap_cameras": cameras, "view_camera_ids": view_camera},
        **sampling,
    )


def _view(manifest: SceneManifest, view: ViewRecord | str) -> ViewRecord:
    name = view.name if isinstance(view, ViewRecord) else view
    for v in manifest.views:
        if v.name == name:
            return v
    raise BadInputError(f"no view named {name!r}", scene=manifest.scene_id)


def undistorted_camera(
    manifest: SceneManifest, view: ViewRecord | str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """The protocol's undistortion of one view's camera, centre convention.

    Returns ``(K_raw, dist, K_new, roi)``: the raw pinhole ``K`` (= manifest ``K``), the OpenCV
    distortion ``(k1, k2, p1, p2, 0)`` (zeros unless the model is OPENCV, as DA3), the
    ``getOptimalNewCameraMatrix(alpha=1)`` camera and its ROI ``(x, y, w, h)``.
    """
    v = _view(manifest, view)
    cam_id = manifest.provenance["view_camera_ids"][v.name]
    cam = manifest.provenance["colmap_cameras"][str(cam_id)]
    K_raw = np.array(v.gt.K if v.gt is not None and v.gt.K is not None else np.eye(3), dtype=np.float64)
    dist = np.zeros(5, dtype=np.float64)
    size = (int(cam["width"]), int(cam["height"]))
    if cam["model"] != "OPENCV":
        return K_raw, dist, K_raw.copy(), (0, 0, size[0], size[1])
    dist[:4] = cam["params"][4:8]
    K_new, roi = cv2.getOptimalNewCameraMatrix(K_raw, dist, size, 1, size)
    return K_raw, dist, np.asarray(K_new, dtype=np.float64), tuple(int(x) for x in roi)  # type: ignore[return-value]


def read_protocol_valid_mask(manifest: SceneManifest, view: ViewRecord | str) -> np.ndarray | None:
    """The protocol's GT mask ``(768, 1024)``: depth in metres, ``INTER_LINEAR`` to 1024x768, ``> 0``.

    ``None`` when the view has no depth file (the protocol then drops only NaN, inf, <= 0).
    """
    v = _view(manifest, view)
    if v.gt is None or v.gt.depth_path is None:
        return None
    path = manifest.resolve(v.gt.depth_path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise BadInputError("unreadable or non-single-channel depth PNG", scene=manifest.scene_id, path=path)
    depth_m = raw.astype(np.float64) * v.gt.depth_scale
    h, w = FUSION_HW
    resized = cv2.resize(depth_m, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    return (resized > 0) & np.isfinite(resized)
