"""Strecha et al. (CVPR 2008) dense MVS scenes: ``images/`` + ``gt_dense_cameras/<image>.camera``.

A ``.camera`` file holds 9 text lines: ``K`` (3 lines), radial distortion (1 line), ``R`` (3
lines, camera-to-world rotation: columns are the camera axes in world), the camera centre ``C``
in world (metres) and ``width height``. The projection is ``x ~ K [R^T | -R^T C] X``, so
``cam_from_world = [R^T | -R^T C]``. ``K`` is used as given (the benchmark's images are already
undistorted; a non-zero distortion line is ignored with a warning). The files pair by name:
``0000.jpg`` <- ``0000.jpg.camera``; openMVG's JPEG re-encodes of the original PNGs may keep
``0000.png.camera``, which is accepted as well.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from selfgeom.datasets._scene import SamplingOptions, ViewCandidate, build_manifest, cam_from_world_tuple, check_K
from selfgeom.datasets.images import list_image_files
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = ["StrechaCamera", "is_strecha_scene", "load_strecha", "read_strecha_camera"]

logger = logging.getLogger(__name__)

CAMERAS_DIR = "gt_dense_cameras"
IMAGES_DIR = "images"


@dataclasses.dataclass(frozen=True, eq=False)
class StrechaCamera:
    """One parsed ``.camera`` file (world units: metres)."""

    K: np.ndarray
    radial: np.ndarray
    world_R_cam: np.ndarray
    center_world: np.ndarray
    width: int
    height: int

    @property
    def cam_from_world(self) -> np.ndarray:
        """``[R^T | -R^T C]`` as 4x4."""
        T = np.eye(4)
        T[:3, :3] = self.world_R_cam.T
        T[:3, 3] = -self.world_R_cam.T @ self.center_world
        return T


def read_strecha_camera(path: str | Path, *, scene: str | None = None) -> StrechaCamera:
    """Parse a ``.camera`` file; BadInputError naming it on any format problem."""
    p = Path(path)
    try:
        lines = [ln.split() for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"cannot read camera file: {exc}", scene=scene, path=p) from exc
    try:
        if len(lines) < 9:
            raise ValueError(f"{len(lines)} non-empty lines, expected 9")
        K = np.array([[float(x) for x in lines[i]] for i in range(3)])
        radial = np.array([float(x) for x in lines[3]])
        R = np.array([[float(x) for x in lines[i]] for i in range(4, 7)])
        C = np.array([float(x) for x in lines[7]])
        size = [round(float(x)) for x in lines[8]]
        if K.shape != (3, 3) or R.shape != (3, 3) or C.shape != (3,) or len(size) != 2:
            raise ValueError("expected 3x3 K, 3x3 R, 3-vector centre and 'width height'")
    except ValueError as exc:
        raise BadInputError(
            f"malformed Strecha camera file ({exc})",
            scene=scene,
            path=p,
            fix="9 lines: K (3), distortion, R (3), centre, width height",
        ) from exc
    cam = StrechaCamera(check_K(K, scene=scene, path=p), radial, R, C, size[0], size[1])
    cam_from_world_tuple(cam.cam_from_world, scene=scene, path=p)
    return cam


def is_strecha_scene(path: str | Path) -> bool:
    """True when ``path`` holds ``images/`` and ``gt_dense_cameras/``."""
    p = Path(path)
    return (p / IMAGES_DIR).is_dir() and (p / CAMERAS_DIR).is_dir()


def _camera_file(cam_dir: Path, image: Path) -> Path | None:
    for name in (f"{image.name}.camera", f"{image.stem}.png.camera", f"{image.stem}.jpg.camera"):
        if (cam_dir / name).is_file():
            return cam_dir / name
    return None


def load_strecha(
    scene_dir: str | Path,
    *,
    scene_id: str | None = None,
    **sampling: Unpack[SamplingOptions],
) -> SceneManifest:
    """Scene of a Strecha directory; images in natural name order, every one with its camera.

    An image without a camera file, or a camera file without an image, is an error.
    """
    root = Path(scene_dir).resolve()
    sid = scene_id or root.name
    cam_dir = root / CAMERAS_DIR
    if not cam_dir.is_dir():
        raise BadInputError(f"no {CAMERAS_DIR}/ directory", scene=sid, path=root, fix="point at a Strecha scene")
    images = list_image_files(root / IMAGES_DIR, scene=sid)
    used: set[Path] = set()
    candidates = []
    for img in images:
        cpath = _camera_file(cam_dir, img)
        if cpath is None:
            raise BadInputError(
                f"image {img.name} has no GT camera file {CAMERAS_DIR}/{img.name}.camera",
                scene=sid,
                path=img,
                fix="restore the camera file or remove the image",
            )
        used.add(cpath)
        cam = read_strecha_camera(cpath, scene=sid)
        if np.any(cam.radial != 0):
            logger.warning("scene %s: %s declares distortion %s; ignored", sid, cpath.name, cam.radial.tolist())
        gt = ViewGT(
            K=tuple(map(tuple, cam.K)),
            cam_from_world=cam_from_world_tuple(cam.cam_from_world, scene=sid, path=cpath),
        )
        candidates.append(
            ViewCandidate(name=img.name, image_path=img, gt=gt, expected_size=(cam.width, cam.height), calib_path=cpath)
        )
    orphans = sorted(p.name for p in cam_dir.glob("*.camera") if p not in used)
    if orphans:
        raise BadInputError(
            f"{len(orphans)} GT camera file(s) without an image: {orphans[:5]}",
            scene=sid,
            path=cam_dir / orphans[0],
            fix=f"restore the images in {IMAGES_DIR}/ or remove the camera files",
        )
    return build_manifest(
        scene_id=sid,
        root=root,
        dataset="strecha",
        candidates=candidates,
        provenance={"loader": "strecha", "source": str(root)},
        **sampling,
        source=root,
    )
