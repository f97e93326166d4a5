"""7Scenes in the DA3 benchmark layout (``depth_anything_3/bench/datasets/sevenscenes.py``), and
sequences as users download them.

DA3 layout under ``root`` (DA3 default ``workspace/benchmark_dataset/7scenes``)::

    7Scenes/{scene}/seq-01/frame-000000.{color,depth,pose}.{png,png,txt}   (stairs: seq-02)
    7Scenes/meshes/{scene}.ply                                             GT mesh

Download layout (:func:`load_sevenscenes_sequence`): one folder of ``frame-XXXXXX.color.png`` (or
``.color.jpg``), ``frame-XXXXXX.pose.txt`` and ``frame-XXXXXX.depth.png``, e.g. ``chess/seq-01/``;
every frame with a colour image and a pose, in frame order; no GT mesh (pose and depth metrics
only); scene id ``<parent>-<folder>`` for a ``seq-XX`` folder (``chess-seq-01``).

Frame order (DA3): indices 0..999 (stairs 0..499), keeping frames whose colour and pose files exist.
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
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from selfgeom.datasets._scene import (
    SamplingOptions,
    ViewCandidate,
    build_manifest,
    cam_from_world_tuple,
    present_scenes,
    relpath,
)
from selfgeom.datasets.da3._protocol import protocol_manifest
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneGT, SceneManifest, ViewGT

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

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
    "is_da3_root",
    "is_sequence_folder",
    "list_scenes",
    "load_sevenscenes",
    "load_sevenscenes_sequence",
    "sequence_frames",
    "sequence_of",
]

logger = logging.getLogger(__name__)

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
EVAL_PRESET = "7scenes"
FX, FY, CX, CY = 585.0, 585.0, 320.0, 240.0
IMAGE_SIZE = (640, 480)
DEPTH_SCALE_M = 0.001
DEPTH_INVALID = 65535.0
_FRAME = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def sequence_of(scene: str) -> tuple[str, int]:
    """``(sequence directory, number of frame slots)`` the protocol reads for ``scene``."""
    return ("seq-02", 500) if scene == "stairs" else ("seq-01", 1000)


def _data(root: Path) -> Path:
    return root / "7Scenes"


def list_scenes(root: str | Path) -> list[str]:
    """Protocol scenes present under ``root`` (missing ones are logged)."""
    r = Path(root)
    return present_scenes(SCENES, lambda s: _data(r) / s / sequence_of(s)[0], dataset="7Scenes", root=r)


def is_da3_root(root: str | Path) -> bool:
    """Whether ``root`` is a DA3-layout 7Scenes root (it holds ``7Scenes/``)."""
    return _data(Path(root)).is_dir()


def sequence_frames(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """``(stem, colour image, pose file)`` of the frames of a download-layout folder with both, by frame index."""
    d = Path(folder)
    if not d.is_dir():
        return []
    frames = []
    for p in d.iterdir():
        m = _FRAME.match(p.name)
        if m is None or not p.is_file():
            continue
        stem = p.name[: -len(".color." + m.group(2))]
        pose = d / f"{stem}.pose.txt"
        if pose.is_file():
            frames.append((int(m.group(1)), stem, p, pose))
    return [(stem, img, pose) for _, stem, img, pose in sorted(frames)]


def is_sequence_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds 7Scenes frames in the download layout (a colour image and a pose each)."""
    return bool(sequence_frames(folder))


def _read_pose(path: Path, scene_id: str) -> np.ndarray:
    try:
        c2w = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise BadInputError(f"unreadable pose file: {exc}", scene=scene_id, path=path, fix="restore the file") from exc
    if c2w.shape != (4, 4):
        raise BadInputError(f"pose must be 4x4, got shape {c2w.shape}", scene=scene_id, path=path)
    cam_from_world_tuple(c2w, scene=scene_id, path=path, what="camera-to-world pose")
    return np.linalg.inv(c2w)


def _frame_gt(pose: Path, depth: Path, root: Path, scene_id: str) -> ViewGT:
    return ViewGT(
        K=((FX, 0.0, CX), (0.0, FY, CY), (0.0, 0.0, 1.0)),
        cam_from_world=cam_from_world_tuple(_read_pose(pose, scene_id), scene=scene_id, path=pose),
        depth_path=relpath(depth, root) if depth.is_file() else None,
        depth_format="png_u16",
        depth_scale=DEPTH_SCALE_M,
        depth_invalid_value=DEPTH_INVALID,
    )


def load_sevenscenes_sequence(
    folder: str | Path,
    *,
    scene_id: str | None = None,
    **sampling: Unpack[SamplingOptions],
) -> SceneManifest:
    """One 7Scenes sequence in the download layout (see the module docstring); manifest root = ``folder``."""
    d = Path(folder).resolve()
    sid = scene_id or (f"{d.parent.name}-{d.name}" if d.name.lower().startswith("seq-") else d.name)
    frames = sequence_frames(d)
    if not frames:
        raise BadInputError(
            "no 7Scenes frames (frame-XXXXXX.color.png|jpg with frame-XXXXXX.pose.txt)",
            scene=sid, path=d, fix="point at a sequence folder such as chess/seq-01",
        )  # fmt: skip
    candidates = [
        ViewCandidate(
            name=stem, image_path=img, gt=_frame_gt(pose, d / f"{stem}.depth.png", d, sid),
            expected_size=IMAGE_SIZE, calib_path=pose,
        )  # fmt: skip
        for stem, img, pose in frames
    ]
    no_depth = sum(c.gt is not None and c.gt.depth_path is None for c in candidates)
    if no_depth:
        logger.warning("scene %s: %d frames have no depth file (no GT depth for them)", sid, no_depth)
    return build_manifest(
        scene_id=sid,
        root=d,
        dataset="7scenes",
        candidates=candidates,
        scene_gt=SceneGT(eval_preset=EVAL_PRESET),
        provenance={"loader": "7scenes-sequence", "source": str(d), "da3_principal_point_offset_px": 0.0},
        source=d,
        **sampling,
    )


def load_sevenscenes(root: str | Path, scene: str, **sampling: Unpack[SamplingOptions]) -> SceneManifest:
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
    candidates = []
    skipped = no_depth = 0
    for i in range(n_slots):
        stem = f"frame-{i:06d}"
        img, pose, depth = (folder / f"{stem}.{kind}" for kind in ("color.png", "pose.txt", "depth.png"))
        if not img.is_file() or not pose.is_file():
            skipped += 1
            continue
        no_depth += not depth.is_file()
        gt = _frame_gt(pose, depth, r, sid)
        candidates.append(ViewCandidate(name=stem, image_path=img, gt=gt, expected_size=IMAGE_SIZE, calib_path=pose))
    if skipped:
        logger.info("scene %s: %d of %d frame slots lack a colour or pose file", sid, skipped, n_slots)
    if no_depth:
        logger.warning("scene %s: %d frames have no depth file (no GT mask for them)", sid, no_depth)
    return protocol_manifest(
        "7scenes",
        scene,
        r,
        candidates,
        geometry=_data(r) / "meshes" / f"{scene}.ply",
        kind="mesh",
        eval_preset=EVAL_PRESET,
        source=folder,
        provenance={"sequence": seq},
        **sampling,
    )
