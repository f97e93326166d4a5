"""Scenes: the synthetic generator and loaders that turn datasets into :class:`SceneManifest` s.

Exports resolve lazily so that importing this package does not import torch, cv2 or pycolmap.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["DatasetConfig", "load_scene", "list_scenes", "load_from_config", "scene_names"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        return getattr(importlib.import_module("selfgeom.datasets.registry"), name)
    raise AttributeError(f"module 'selfgeom.datasets' has no attribute {name!r}")
