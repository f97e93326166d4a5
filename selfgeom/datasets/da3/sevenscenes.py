"""7Scenes in the DA3 benchmark layout (``depth_anything_3/bench/datasets/sevenscenes.py``).

Layout under ``root`` (DA3 default ``workspace/benchmark_dataset/7scenes``)::

    7Scenes/{scene}/seq-01/frame-000000.{color,depth,pose}.{png,png,txt}   (stairs: seq-02)
    7Scenes/meshes/{scene}.ply                                             GT mesh

Frame order: indices 0..999 (stairs 0..499), keeping frames whose colour and pose files exist.
Poses on disk are camera-to-world 4x4; they are inverted (``np.linalg.inv``, as DA3) to
``cam_from_world``. Depth: uint16 PNG in millimetres, 0 and 65535 invalid.

Intrinsics convention: 7Scenes publishes only the nominal Kinect calibration fx = fy = 585,
cx = 320, cy = 240 for its 640x480 frames. DA3 hands these numbers unchanged to Open3D, whose
pixel indices are centre-origin, so the protocol treats them as centre-convention values; we store
them unchanged in our centre convention, which reproduces the protocol exactly. (Read as
corner-convention values they would be (319.5, 239.5); the 0.5 px is below the accuracy of a
nominal calibration. Note also that 7Scenes' depth frames are not registered to the colour frames;
the protocol uses depth only as a validity mask.)
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from selfgeom.datasets._scene import (
    ImageCheck,
    ViewCandidate,
    build_manifest,
    cam_from_world_tuple,
    gt_geometry,
    present_scenes,
    relpath,
)
from selfgeom.datasets.sampling import DA3_MAX_FRAMES, DA3_SEED
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT

__all__ = [
    "CX",
    "CY",
    "DEPTH_INVALID",
    "DEPTH_SCALE_M",
    "EVAL_PRESET",
    "FX",
    "FY",
    "IMAGE_SIZE",
    "SCENES",
    "list_scenes",
    "load_sevenscenes",
    "sequence_of",
]

logger = logging.getLogger(__name__)

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
EVAL_PRESET = "7scenes"
FX, FY, CX, CY = 585.0, 585.0, 320.0, 240.0
IMAGE_SIZE = (640, 480)
DEPTH_SCALE_M = 0.001
DEPTH_INVALID = 65535.0


def sequence_of(scene: str) -> tuple[str, int]:
    """``(sequence directory, number of frame slots)`` the protocol reads for ``scene``."""
    return ("seq-02", 500) if scene == "stairs" else ("seq-01", 1000)


def _data(root: Path) -> Path:
    return root / "7Scenes"


def list_scenes(root: str | Path) -> list[str]:
    """Protocol scenes present under ``root`` (missing ones are logged)."""
    r = Path(root)
    return present_scenes(SCENES, lambda s: _data(r) / s / sequence_of(s)[0], dataset="7Scenes", root=r)


def _read_pose(path: Path, scene_id: str) -> np.ndarray:
    try:
        c2w = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise BadInputError(f"unreadable pose file: {exc}", scene=scene_id, path=path, fix="restore the file") from exc
    if c2w.shape != (4, 4):
        raise BadInputError(f"pose must be 4x4, got shape {c2w.shape}", scene=scene_id, path=path)
    cam_from_world_tuple(c2w, scene=scene_id, path=path, what="camera-to-world pose")
    return np.linalg.inv(c2w)


def load_sevenscenes(
    root: str | Path,
    scene: str,
    *,
    max_frames: int | None = DA3_MAX_FRAMES,
    seed: int = DA3_SEED,
    check_images: ImageCheck = "decode",
) -> SceneManifest:
    """One 7Scenes scene as the protocol reads it; manifest root = ``root``.

    Frames missing their colour or pose file are skipped (logged); a missing depth file leaves
    the view without GT depth, as in the protocol.
    """
    r = Path(root).resolve()
    sid = f"7scenes-{scene}"
    if scene not in SCENES:
        raise BadInputError(f"unknown 7Scenes scene {scene!r}", scene=sid, fix=f"choose one of {list(SCENES)}")
    seq, n_slots = sequence_of(scene)
    folder = _data(r) / scene / seq
    if not folder.is_dir():
        raise BadInputError("scene folder is missing", scene=sid, path=folder, fix="point root at the 7scenes root")
    K = ((FX, 0.0, CX), (0.0, FY, CY), (0.0, 0.0, 1.0))
    candidates = []
    skipped = no_depth = 0
    for i in range(n_slots):
        stem = f"frame-{i:06d}"
        img, pose, depth = (folder / f"{stem}.{kind}" for kind in ("color.png", "pose.txt", "depth.png"))
        if not img.is_file() or not pose.is_file():
            skipped += 1
            continue
        has_depth = depth.is_file()
        no_depth += not has_depth
        gt = ViewGT(
            K=K,
            cam_from_world=cam_from_world_tuple(_read_pose(pose, sid), scene=sid, path=pose),
            depth_path=relpath(depth, r) if has_depth else None,
            depth_format="png_u16",
            depth_scale=DEPTH_SCALE_M,
            depth_invalid_value=DEPTH_INVALID,
        )
        candidates.append(ViewCandidate(name=stem, image_path=img, gt=gt, expected_size=IMAGE_SIZE, calib_path=pose))
    if skipped:
        logger.info("scene %s: %d of %d frame slots lack a colour or pose file", sid, skipped, n_slots)
    if no_depth:
        logger.warning("scene %s: %d frames have no depth file (no GT mask for them)", sid, no_depth)
    mesh = _data(r) / "meshes" / f"{scene}.ply"
    return build_manifest(
        scene_id=sid,
        root=r,
        dataset="7scenes",
        candidates=candidates,
        scene_gt=gt_geometry(mesh, r, kind="mesh", eval_preset=EVAL_PRESET, scene=sid),
        provenance={"loader": "7scenes", "scene": scene, "sequence": seq, "da3_principal_point_offset_px": 0.0},
        max_frames=max_frames,
        seed=seed,
        check_images=check_images,
        source=folder,
    )
