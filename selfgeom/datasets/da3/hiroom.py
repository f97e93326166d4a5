"""HiRoom in the DA3 benchmark layout (``depth_anything_3/bench/datasets/hiroom.py``).

Layout under ``root`` (DA3 default ``workspace/benchmark_dataset/hiroom``)::

    selected_scene_list_val.txt                 one scene path per line (a/b/c)
    data/{scene}/image/*                        all files, sorted(os.listdir)
    data/{scene}/pose/{f}.npy                   4x4 cam_from_world (f = name up to the first '.')
    data/{scene}/cam_K.npy                      shared K, used as given (centre convention)
    data/{scene}/depth/{f}.png                  uint16, metres = v / 65535 * 100
    data/{scene}/aliasing_mask/{f}.png          valid where 0
    fused_pcd/{'-'.join(scene.split('/')[-3:])}.ply    GT point cloud

Frame order: sorted file names of ``image/`` that have a pose file. A view without a depth file
has no GT mask at all (the protocol ignores its aliasing mask then). DA3 silently evaluates no
scene when the scene list is missing; here that is an error. Blank lines of the list are skipped.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from selfgeom.datasets._scene import SamplingOptions, ViewCandidate, cam_from_world_tuple, check_K, relpath
from selfgeom.datasets.da3._protocol import protocol_manifest
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = ["DEPTH_SCALE_M", "EVAL_PRESET", "SCENE_LIST", "gt_point_cloud_path", "list_scenes", "load_hiroom"]

logger = logging.getLogger(__name__)

EVAL_PRESET = "hiroom"
SCENE_LIST = "selected_scene_list_val.txt"
DEPTH_SCALE_M = 100.0 / 65535.0


def gt_point_cloud_path(root: str | Path, scene: str) -> Path:
    """``fused_pcd/<last three path parts joined by '-'>.ply``."""
    return Path(root) / "fused_pcd" / f"{'-'.join(scene.split('/')[-3:])}.ply"


def list_scenes(root: str | Path) -> list[str]:
    """The lines of ``selected_scene_list_val.txt`` (the protocol's scene list)."""
    p = Path(root) / SCENE_LIST
    if not p.is_file():
        raise BadInputError(
            "HiRoom scene list is missing", path=p, fix=f"point root at the hiroom directory holding {SCENE_LIST}"
        )
    return [ln.strip() for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip()]


def _load_npy(path: Path, shape: tuple[int, int], scene_id: str, what: str) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise BadInputError(f"unreadable {what}: {exc}", scene=scene_id, path=path) from exc
    if arr.shape != shape:
        raise BadInputError(f"{what} must be {shape[0]}x{shape[1]}, got shape {arr.shape}", scene=scene_id, path=path)
    return arr.astype(np.float64)


def load_hiroom(root: str | Path, scene: str, **sampling: Unpack[SamplingOptions]) -> SceneManifest:
    """One HiRoom scene as the protocol reads it; manifest root = ``root``."""
    r = Path(root).resolve()
    sid = f"hiroom-{scene}"
    sdir = r / "data" / scene
    image_dir = sdir / "image"
    if not image_dir.is_dir():
        raise BadInputError("scene image folder is missing", scene=sid, path=image_dir, fix="point root at hiroom/")
    k_path = sdir / "cam_K.npy"
    if not k_path.is_file():
        raise BadInputError("shared intrinsics cam_K.npy is missing", scene=sid, path=k_path)
    K = check_K(_load_npy(k_path, (3, 3), sid, "cam_K"), scene=sid, path=k_path)
    candidates = []
    no_pose = 0
    for name in sorted(os.listdir(image_dir)):
        frame = name.split(".")[0]
        pose = sdir / "pose" / f"{frame}.npy"
        if not pose.is_file():
            no_pose += 1
            continue
        depth = sdir / "depth" / f"{frame}.png"
        mask = sdir / "aliasing_mask" / f"{frame}.png"
        has_depth = depth.is_file()
        gt = ViewGT(
            K=K,
            cam_from_world=cam_from_world_tuple(_load_npy(pose, (4, 4), sid, "pose"), scene=sid, path=pose),
            depth_path=relpath(depth, r) if has_depth else None,
            depth_format="png_u16",
            depth_scale=DEPTH_SCALE_M,
            mask_path=relpath(mask, r) if has_depth and mask.is_file() else None,
            mask_rule="valid_if_eq_0",
        )
        candidates.append(ViewCandidate(name=name, image_path=image_dir / name, gt=gt, calib_path=pose))
    if no_pose:
        logger.info("scene %s: %d images without a pose file skipped", sid, no_pose)
    return protocol_manifest(
        "hiroom",
        scene,
        r,
        candidates,
        geometry=gt_point_cloud_path(r, scene),
        kind="points",
        eval_preset=EVAL_PRESET,
        source=image_dir,
        **sampling,
    )
