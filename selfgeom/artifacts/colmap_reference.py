"""The colmap_reference stage's SfM model (binary, image names = view names) and ``reference.json``."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import pycolmap

from selfgeom.errors import ArtifactError
from selfgeom.pipeline.layout import RunLayout

__all__ = ["ColmapReference", "read_colmap_reference"]


@dataclasses.dataclass(frozen=True, eq=False)
class ColmapReference:
    """The stored reference: the model (image names = view names) and ``reference.json``."""

    reconstruction: pycolmap.Reconstruction
    info: dict[str, Any]


def read_colmap_reference(layout: RunLayout, scene: str) -> ColmapReference:
    """The model and ``reference.json`` the colmap_reference stage stored for ``scene``."""
    info_path = layout.colmap_reference_info(scene)
    model_dir = layout.colmap_reference_dir(scene)
    if not info_path.is_file() or not model_dir.is_dir():
        raise ArtifactError(f"scene {scene!r} has no COLMAP reference ({info_path}); run the colmap_reference stage")
    return ColmapReference(pycolmap.Reconstruction(str(model_dir)), json.loads(info_path.read_text(encoding="utf-8")))
