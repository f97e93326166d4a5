"""The export stage's directory (``layout.export_dir(scene)``, COLMAP's own layout): the refined
model, the model as predicted, the fused point cloud, copies of the predictions and the LoRA, and
``export.json`` (the summary)."""

from __future__ import annotations

import json
from pathlib import Path

import pycolmap

from selfgeom.errors import ArtifactError
from selfgeom.pipeline.layout import RunLayout

__all__ = ["EXPORT_FILES", "model_dir", "read_export_info", "read_exported_model"]

EXPORT_FILES = {
    "model": "sparse/0",
    "predicted": "predicted",
    "ply": "points.ply",
    "predictions": "predictions.zarr",
    "lora": "lora",
    "info": "export.json",
}
"""Names inside ``layout.export_dir(scene)``."""


def model_dir(layout: RunLayout, scene: str) -> Path:
    """The exported COLMAP model of ``scene`` (``pycolmap.Reconstruction(model_dir(...))`` opens it)."""
    return layout.export_dir(scene) / EXPORT_FILES["model"]


def read_export_info(layout: RunLayout, scene: str) -> dict[str, object]:
    """``export.json`` of the scene's export stage."""
    path = layout.export_dir(scene) / EXPORT_FILES["info"]
    if not path.is_file():
        raise ArtifactError(f"{path} does not exist; run the export stage of scene {scene!r}")
    return json.loads(path.read_text(encoding="utf-8"))


def read_exported_model(layout: RunLayout, scene: str) -> pycolmap.Reconstruction:
    """The exported COLMAP model of ``scene``."""
    path = model_dir(layout, scene)
    if not layout.marker(scene, "export").is_file() or not (path / "cameras.bin").is_file():
        raise ArtifactError(f"scene {scene!r} has no exported COLMAP model ({path}); run the export stage")
    return pycolmap.Reconstruction(str(path))
