"""COLMAP model directory (binary or text) + image directory, the model's poses as reference GT.

Pixel convention: COLMAP places the centre of the top-left pixel at (0.5, 0.5); selfgeom at
(0, 0). This module is the boundary: ``K`` takes the focal lengths and principal point of the
camera model and ``cx, cy -= 0.5``. Distortion and fisheye projections are not representable by
``K``; they are dropped with a logged warning (the raw camera is kept in the manifest provenance
under ``colmap_cameras``). Poses are ``image.cam_from_world()`` (pycolmap >= 3.12 method), OpenCV
axes as in COLMAP. Works with pycolmap 4.x models (rigs/frames) and older ones without them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pycolmap

from selfgeom.datasets._scene import (
    SamplingOptions,
    ViewCandidate,
    build_manifest,
    cam_from_world_tuple,
    intrinsics_tuple,
)
from selfgeom.datasets.images import natural_sort_key
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = [
    "COLMAP_PIXEL_OFFSET",
    "MODEL_DIR_CANDIDATES",
    "camera_K",
    "camera_record",
    "find_model_dir",
    "load_colmap",
    "read_colmap_model",
]

logger = logging.getLogger(__name__)

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP principal point minus selfgeom principal point, in pixels."""

MODEL_DIR_CANDIDATES = ("sparse/0", "sparse", ".")
"""Where :func:`find_model_dir` looks, relative to a scene directory."""

_MODEL_FILES = ("cameras.bin", "cameras.txt")
_NO_DISTORTION = {"SIMPLE_PINHOLE", "PINHOLE"}
_NOT_PINHOLE = {"FOV", "EUCM"}


def find_model_dir(scene_dir: str | Path) -> Path | None:
    """First of :data:`MODEL_DIR_CANDIDATES` under ``scene_dir`` holding a cameras file, else None."""
    base = Path(scene_dir)
    for rel in MODEL_DIR_CANDIDATES:
        d = base / rel
        if any((d / f).is_file() for f in _MODEL_FILES):
            return d
    return None


def read_colmap_model(model_dir: str | Path, *, scene: str | None = None) -> pycolmap.Reconstruction:
    """Read a COLMAP model (binary preferred when both exist); BadInputError naming the directory."""
    d = Path(model_dir)
    if not d.is_dir():
        raise BadInputError("COLMAP model directory is missing", scene=scene, path=d, fix="pass the sparse model dir")
    try:
        return pycolmap.Reconstruction(d)
    except (ValueError, RuntimeError, OSError) as exc:
        raise BadInputError(
            f"cannot read COLMAP model: {exc}",
            scene=scene,
            path=d,
            fix="the directory needs cameras, images and points3D files (.bin or .txt)",
        ) from exc


def camera_K(
    camera: pycolmap.Camera, *, scene: str | None = None, path: str | Path | None = None
) -> tuple[tuple[float, ...], ...]:
    """Pinhole ``K`` (centre convention) from a COLMAP camera's ``f``/``fx, fy`` and ``cx, cy``.

    Warns when distortion or a non-pinhole projection is dropped; rejects models without a focal
    length (e.g. ``EQUIRECTANGULAR``).
    """
    model = camera.model.name
    names = [s.strip() for s in camera.params_info.split(",")]
    params = [float(x) for x in camera.params]
    idx = {n: i for i, n in enumerate(names)}
    if "cx" not in idx or "cy" not in idx or not ("f" in idx or ("fx" in idx and "fy" in idx)):
        raise BadInputError(
            f"camera {camera.camera_id} has model {model}, which has no pinhole intrinsics",
            scene=scene,
            path=path,
            fix="undistort the images to a PINHOLE model (colmap image_undistorter)",
        )
    fx = params[idx["f"]] if "f" in idx else params[idx["fx"]]
    fy = params[idx["f"]] if "f" in idx else params[idx["fy"]]
    extra = [params[i] for i, n in enumerate(names) if n not in ("f", "fx", "fy", "cx", "cy")]
    if "FISHEYE" in model or model in _NOT_PINHOLE:
        logger.warning(
            "COLMAP camera %d (%s): not a pinhole projection; K is only its pinhole part", camera.camera_id, model
        )
    elif model not in _NO_DISTORTION and any(x != 0.0 for x in extra):
        logger.warning(
            "COLMAP camera %d (%s): distortion %s ignored; K is the pinhole part only", camera.camera_id, model, extra
        )
    return intrinsics_tuple(
        fx, fy, params[idx["cx"]] - COLMAP_PIXEL_OFFSET, params[idx["cy"]] - COLMAP_PIXEL_OFFSET, scene=scene, path=path
    )


def camera_record(camera: pycolmap.Camera) -> dict[str, Any]:
    """JSON-ready raw camera (COLMAP convention, as stored): model, width, height, params."""
    return {
        "model": camera.model.name,
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(x) for x in camera.params],
    }


def load_colmap(
    scene_dir: str | Path,
    *,
    model_dir: str | Path | None = None,
    images_dir: str | Path | None = None,
    scene_id: str | None = None,
    name_filter: Callable[[str], bool] | None = None,
    order: Literal["natural", "lexicographic"] = "natural",
    **sampling: Unpack[SamplingOptions],
) -> SceneManifest:
    """Scene from a COLMAP model: registered images, ordered by name, with K and pose as GT.

    Args:
        scene_dir: manifest root; ``model_dir`` and ``images_dir`` are relative to it.
        model_dir: default: first of ``sparse/0``, ``sparse``, ``.`` holding a model.
        images_dir: default ``images``; image paths are ``images_dir / image.name``.
        scene_id: default: the name of ``scene_dir``.
        name_filter: keep only images whose COLMAP name passes.
        order: ``natural`` (``img2`` < ``img10``) or plain ``lexicographic``.

    Unregistered images are skipped (logged). An image of the model missing on disk is an error;
    images on disk that the model lacks are ignored.
    """
    root = Path(scene_dir).resolve()
    sid = scene_id or root.name
    mdir = root / model_dir if model_dir is not None else find_model_dir(root)
    if mdir is None:
        raise BadInputError(
            f"no COLMAP model found (looked in {', '.join(MODEL_DIR_CANDIDATES)})",
            scene=sid,
            path=root,
            fix="pass model_dir",
        )
    idir = root / (images_dir if images_dir is not None else "images")
    rec = read_colmap_model(mdir, scene=sid)
    images = list(rec.images.values())
    if name_filter is not None:
        images = [im for im in images if name_filter(im.name)]
    key: Callable[[Any], Any] = (lambda im: natural_sort_key(im.name)) if order == "natural" else (lambda im: im.name)
    images.sort(key=key)
    candidates = []
    skipped = 0
    cameras: dict[str, dict[str, Any]] = {}
    view_camera: dict[str, int] = {}
    Ks: dict[int, tuple[tuple[float, ...], ...]] = {}
    for im in images:
        if not im.has_pose:
            skipped += 1
            continue
        cam = rec.cameras[im.camera_id]
        if im.camera_id not in Ks:
            Ks[im.camera_id] = camera_K(cam, scene=sid, path=mdir)
        path = idir / im.name
        if not path.is_file():
            raise BadInputError(
                f"image {im.name!r} of the COLMAP model is missing",
                scene=sid,
                path=path,
                fix="point images_dir at the images the model was built from",
            )
        T = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        gt = ViewGT(
            K=Ks[im.camera_id],
            cam_from_world=cam_from_world_tuple(T, scene=sid, path=mdir, what=f"pose of {im.name}"),
        )
        candidates.append(
            ViewCandidate(
                name=im.name, image_path=path, gt=gt, expected_size=(int(cam.width), int(cam.height)), calib_path=mdir
            )
        )
        cameras[str(im.camera_id)] = camera_record(cam)
        view_camera[im.name] = int(im.camera_id)
    if skipped:
        logger.info("scene %s: %d unregistered COLMAP images skipped", sid, skipped)
    return build_manifest(
        scene_id=sid,
        root=root,
        dataset="colmap",
        candidates=candidates,
        provenance={
            "loader": "colmap",
            "model_dir": str(mdir),
            "images_dir": str(idir),
            "pycolmap": pycolmap.__version__,
            "colmap_cameras": cameras,
            "view_camera_ids": view_camera,
        },
        **sampling,
        source=mdir,
    )
