"""Plain image folder: every image directly inside one directory, natural name order, no GT."""

from __future__ import annotations

import logging
from pathlib import Path

from selfgeom.datasets._scene import ImageCheck, ViewCandidate, build_manifest
from selfgeom.datasets.images import list_image_files
from selfgeom.datasets.sampling import DA3_MAX_FRAMES, DA3_SEED
from selfgeom.schemas.manifest import SceneManifest

__all__ = ["is_folder_scene", "load_folder"]

logger = logging.getLogger(__name__)


def is_folder_scene(path: str | Path) -> bool:
    """True when ``path`` directly contains at least one image."""
    p = Path(path)
    return p.is_dir() and bool(list_image_files(p))


def load_folder(
    path: str | Path,
    *,
    scene_id: str | None = None,
    max_frames: int | None = DA3_MAX_FRAMES,
    seed: int = DA3_SEED,
    check_images: ImageCheck = "decode",
) -> SceneManifest:
    """Scene of the images directly in ``path`` (``img2`` before ``img10``); the root is ``path``.

    The scene id defaults to the folder name. Sub-folders and non-image files are ignored.
    """
    root = Path(path).resolve()
    sid = scene_id or root.name
    files = list_image_files(root, scene=sid)
    candidates = [ViewCandidate(name=f.name, image_path=f) for f in files]
    return build_manifest(
        scene_id=sid,
        root=root,
        dataset="folder",
        candidates=candidates,
        provenance={"loader": "folder", "source": str(root)},
        max_frames=max_frames,
        seed=seed,
        check_images=check_images,
        source=root,
    )
