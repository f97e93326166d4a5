"""ETH3D high-res multi-view in the DA3 benchmark layout (``depth_anything_3/bench/datasets/eth3d.py``).

Layout under ``root`` (DA3 default ``workspace/benchmark_dataset/eth3d``)::

    {scene}/images/<NAME>                                 NAME from images.txt, e.g. dslr_images/DSC_0286.JPG
    {scene}/dslr_calibration_jpg/{cameras,images}.txt     COLMAP text model, images.txt = world->cam
    {scene}/combined_mesh.ply                             GT mesh
    {scene}/ground_truth_depth/dslr_images/<basename>     raw float32 HxW (optional)
    {scene}/masks_for_images/dslr_images/<basename .JPG->.png>   value 1 = invalid (optional)

Frame order: the order of ``images.txt``, minus names ending with a key of
:data:`FILTER_KEYS`, minus images missing on disk or with an unknown camera (logged).
Intrinsics: the first four camera parameters read as ``fx fy cx cy`` whatever the model
(distortion ignored), exactly as DA3. The calibration is in COLMAP's pixel convention, so we store
``cx - 0.5, cy - 0.5``; DA3 uses the raw values (``provenance["da3_principal_point_offset_px"]``
= 0.5 records the difference: ``K_da3 = K + 0.5`` on ``cx, cy``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from selfgeom.datasets._scene import (
    SamplingOptions,
    ViewCandidate,
    cam_from_world_tuple,
    intrinsics_tuple,
    present_scenes,
    relpath,
)
from selfgeom.datasets.colmap import COLMAP_PIXEL_OFFSET
from selfgeom.datasets.da3._protocol import protocol_manifest
from selfgeom.errors import BadInputError
from selfgeom.geometry.so3 import quat_wxyz_to_rotmat
from selfgeom.schemas.manifest import SceneManifest, ViewGT

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = [
    "CALIB_DIR",
    "EVAL_PRESET",
    "FILTER_KEYS",
    "SCENES",
    "TextCamera",
    "TextImage",
    "is_filtered",
    "list_scenes",
    "load_eth3d",
    "read_cameras_txt",
    "read_images_txt",
]

logger = logging.getLogger(__name__)

SCENES = (
    "courtyard",
    "electro",
    "kicker",
    "pipes",
    "relief",
    "delivery_area",
    "facade",
    "office",
    "playground",
    "relief_2",
    "terrains",
)
"""``ETH3D_SCENES`` of ``depth_anything_3/utils/constants.py`` (terrace and meadow excluded)."""

FILTER_KEYS: dict[str, tuple[str, ...]] = {
    "delivery_area": ("711.JPG", "712.JPG", "713.JPG", "714.JPG"),
    "electro": ("9289.JPG", "9290.JPG", "9291.JPG", "9292.JPG", "9293.JPG", "9298.JPG"),
    "playground": ("587.JPG", "588.JPG", "589.JPG", "590.JPG", "591.JPG", "592.JPG"),
    "relief": tuple(f"{i}.JPG" for i in range(427, 439)),
    "relief_2": tuple(f"{i}.JPG" for i in range(458, 469)),
}
"""``ETH3D_FILTER_KEYS``: an image is dropped when its name *ends with* one of its scene's keys."""

EVAL_PRESET = "eth3d"
CALIB_DIR = "dslr_calibration_jpg"

TextCamera = tuple[int, int, float, float, float, float]
"""``(width, height, fx, fy, cx, cy)`` as stored (COLMAP convention)."""
TextImage = tuple[str, tuple[float, float, float, float], tuple[float, float, float], str]
"""``(name, quat_wxyz, t, camera_id)`` of one images.txt entry; ``(q, t)`` is world->cam."""


def _data_lines(path: Path, scene: str | None) -> list[str]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"cannot read calibration file: {exc}", scene=scene, path=path) from exc
    return [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]


def read_cameras_txt(path: str | Path, *, scene: str | None = None) -> dict[str, TextCamera]:
    """COLMAP ``cameras.txt``: id -> first four parameters, read positionally as DA3 does."""
    p = Path(path)
    out: dict[str, TextCamera] = {}
    for n, line in enumerate(_data_lines(p, scene), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            if len(parts) < 8:
                raise ValueError(f"{len(parts)} fields, need ID MODEL W H and 4 parameters")
            out[parts[0]] = (int(parts[2]), int(parts[3]), *(float(x) for x in parts[4:8]))  # type: ignore[assignment]
        except ValueError as exc:
            raise BadInputError(f"malformed camera line {n}: {exc}", scene=scene, path=p) from exc
    return out


def read_images_txt(path: str | Path, *, scene: str | None = None) -> list[TextImage]:
    """COLMAP ``images.txt`` entries in file order (each pose line is followed by a points line,
    possibly empty)."""
    p = Path(path)
    lines = _data_lines(p, scene)
    out: list[TextImage] = []
    i = 0
    while i < len(lines):
        parts = lines[i].split()
        if not parts:
            i += 1
            continue
        try:
            if len(parts) < 10:
                raise ValueError(f"{len(parts)} fields, need IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
            q = tuple(float(x) for x in parts[1:5])
            t = tuple(float(x) for x in parts[5:8])
        except ValueError as exc:
            raise BadInputError(f"malformed image line: {exc}", scene=scene, path=p) from exc
        out.append((" ".join(parts[9:]), q, t, parts[8]))  # type: ignore[arg-type]
        i += 2
    return out


def is_filtered(scene: str, image_name: str) -> bool:
    """Whether DA3 drops ``image_name`` from ``scene`` (suffix match on :data:`FILTER_KEYS`)."""
    return any(image_name.endswith(k) for k in FILTER_KEYS.get(scene, ()))


def list_scenes(root: str | Path) -> list[str]:
    """Protocol scenes present under ``root`` (missing ones are logged)."""
    r = Path(root)
    return present_scenes(SCENES, lambda s: r / s / CALIB_DIR, dataset="ETH3D", root=r)


def load_eth3d(root: str | Path, scene: str, **sampling: Unpack[SamplingOptions]) -> SceneManifest:
    """One ETH3D scene as the protocol reads it; manifest root = ``root``."""
    r = Path(root).resolve()
    sid = f"eth3d-{scene}"
    if scene not in SCENES:
        raise BadInputError(f"unknown ETH3D scene {scene!r}", scene=sid, fix=f"choose one of {list(SCENES)}")
    sdir = r / scene
    cams_p, imgs_p = sdir / CALIB_DIR / "cameras.txt", sdir / CALIB_DIR / "images.txt"
    for p in (cams_p, imgs_p):
        if not p.is_file():
            raise BadInputError("calibration file is missing", scene=sid, path=p, fix="point root at the eth3d root")
    cameras = read_cameras_txt(cams_p, scene=sid)
    entries = read_images_txt(imgs_p, scene=sid)
    candidates = []
    filtered = missing = 0
    for name, q, t, cam_id in entries:
        if is_filtered(scene, name):
            filtered += 1
            continue
        img = sdir / "images" / name
        cam = cameras.get(cam_id)
        if not img.is_file() or cam is None:
            missing += 1
            continue
        width, height, fx, fy, cx, cy = cam
        T = np.eye(4)
        T[:3, :3] = quat_wxyz_to_rotmat(torch.tensor(q, dtype=torch.float64)).numpy()
        T[:3, 3] = t
        base = Path(name).name
        depth = sdir / "ground_truth_depth" / "dslr_images" / base
        mask = sdir / "masks_for_images" / "dslr_images" / base.replace(".JPG", ".png")
        gt = ViewGT(
            K=intrinsics_tuple(fx, fy, cx - COLMAP_PIXEL_OFFSET, cy - COLMAP_PIXEL_OFFSET, scene=sid, path=cams_p),
            cam_from_world=cam_from_world_tuple(T, scene=sid, path=imgs_p, what=f"pose of {name}"),
            depth_path=relpath(depth, r) if depth.is_file() else None,
            depth_format="raw_f32",
            depth_scale=1.0,
            mask_path=relpath(mask, r) if mask.is_file() else None,
            mask_rule="valid_if_ne_1",
        )
        candidates.append(
            ViewCandidate(name=name, image_path=img, gt=gt, expected_size=(width, height), calib_path=cams_p)
        )
    logger.info(
        "scene %s: %d of %d images used (filtered %d, missing image or camera %d)",
        sid, len(candidates), len(entries), filtered, missing,
    )  # fmt: skip
    return protocol_manifest(
        "eth3d",
        scene,
        r,
        candidates,
        geometry=sdir / "combined_mesh.ply",
        kind="mesh",
        eval_preset=EVAL_PRESET,
        source=imgs_p,
        provenance={"num_filtered": filtered, "num_missing": missing},
        principal_point_offset_px=COLMAP_PIXEL_OFFSET,
        **sampling,
    )
