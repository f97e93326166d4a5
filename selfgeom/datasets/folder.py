"""Plain image folder: every photo directly inside one directory, natural name order, no GT.

Not every image file of a capture folder is a view: depth maps, masks and label images often sit
beside the photos. A file is skipped (and listed in the log and ``provenance["skipped_files"]``)
when its name says what it is (a name part in :data:`NOT_VIEW_NAME_PARTS`, e.g.
``frame-000000.depth.png``, ``img_mask.png``) or its pixel format is not a photo's (16-bit,
32-bit or float, binary, palette: :data:`NOT_VIEW_MODES`, read from the header only). Grey 8-bit
images are views.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import TYPE_CHECKING

from PIL import Image, UnidentifiedImageError

from selfgeom.datasets._scene import SamplingOptions, ViewCandidate, build_manifest
from selfgeom.datasets.images import list_image_files
from selfgeom.schemas.manifest import SceneManifest

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = ["NOT_VIEW_MODES", "NOT_VIEW_NAME_PARTS", "is_folder_scene", "load_folder", "view_image_files"]

logger = logging.getLogger(__name__)

NOT_VIEW_NAME_PARTS = frozenset(
    {"depth", "depths", "mask", "masks", "disp", "disparity", "seg", "segmentation", "normals", "semantic"}
)
"""Name parts (the stem split at non-alphanumerics, lower case) that mark a file as not a photo."""
NOT_VIEW_MODES = frozenset({"1", "I", "I;16", "I;16B", "I;16L", "I;16N", "F", "P"})
"""PIL modes of depth maps (16/32-bit, float), masks (binary) and label images (palette)."""
_NAME_PARTS = re.compile(r"[^0-9a-z]+")


def _not_a_view(path: Path) -> str | None:
    """Why ``path`` is not a view (a depth map, mask, ...), or None for a photo."""
    parts = set(_NAME_PARTS.split(path.stem.lower()))
    named = sorted(parts & NOT_VIEW_NAME_PARTS)
    if named:
        return f"its name says {named[0]}"
    try:
        with Image.open(path) as im:
            mode = im.mode
    except (OSError, UnidentifiedImageError, ValueError):
        return None  # unreadable files are reported by the image check of the views
    if mode in NOT_VIEW_MODES:
        return f"pixel format {mode} (a depth map, mask or label image)"
    return None


def view_image_files(directory: str | Path, *, scene: str | None = None) -> tuple[list[Path], list[tuple[str, str]]]:
    """The photos directly in ``directory`` (natural order) and ``(file name, why)`` of the image files skipped."""
    views, skipped = [], []
    for path in list_image_files(directory, scene=scene):
        why = _not_a_view(path)
        if why is None:
            views.append(path)
        else:
            skipped.append((path.name, why))
    return views, skipped


def is_folder_scene(path: str | Path) -> bool:
    """True when ``path`` directly contains at least one photo."""
    p = Path(path)
    return p.is_dir() and bool(view_image_files(p)[0])


def load_folder(
    path: str | Path,
    *,
    scene_id: str | None = None,
    **sampling: Unpack[SamplingOptions],
) -> SceneManifest:
    """Scene of the photos directly in ``path`` (``img2`` before ``img10``); the root is ``path``.

    The scene id defaults to the folder name. Sub-folders, non-image files and image files that
    are not photos (see the module docstring; logged) are ignored.
    """
    root = Path(path).resolve()
    sid = scene_id or root.name
    files, skipped = view_image_files(root, scene=sid)
    if skipped:
        listed = ", ".join(f"{name} ({why})" for name, why in skipped[:5])
        more = f" and {len(skipped) - 5} more" if len(skipped) > 5 else ""
        logger.warning("scene %s: %d image files are not views and were skipped: %s%s", sid, len(skipped), listed, more)
    candidates = [ViewCandidate(name=f.name, image_path=f) for f in files]
    return build_manifest(
        scene_id=sid,
        root=root,
        dataset="folder",
        candidates=candidates,
        provenance={
            "loader": "folder",
            "source": str(root),
            "skipped_files": [{"name": name, "why": why} for name, why in skipped],
        },
        **sampling,
        source=root,
    )
