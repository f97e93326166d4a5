"""Scenes: the synthetic generator and loaders that turn datasets into :class:`SceneManifest` s.

Exports resolve lazily so that importing this package does not import torch, cv2 or pycolmap.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DatasetConfig": "selfgeom.datasets.registry",
    "load_scene": "selfgeom.datasets.registry",
    "list_scenes": "selfgeom.datasets.registry",
    "load_from_config": "selfgeom.datasets.registry",
    "scene_names": "selfgeom.datasets.registry",
    "SyntheticSceneConfig": "selfgeom.datasets.synthetic",
    "generate_scene": "selfgeom.datasets.synthetic",
    "load_or_generate": "selfgeom.datasets.synthetic",
    "generate_sample": "selfgeom.datasets.synthetic",
    "gt_correspondences": "selfgeom.datasets.synthetic",
}

__all__ = [
    "DatasetConfig",
    "SyntheticSceneConfig",
    "generate_sample",
    "generate_scene",
    "gt_correspondences",
    "list_scenes",
    "load_from_config",
    "load_or_generate",
    "load_scene",
    "scene_names",
]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'selfgeom.datasets' has no attribute {name!r}")
