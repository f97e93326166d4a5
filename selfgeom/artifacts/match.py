"""The match stage's keypoints and matches (:mod:`selfgeom.matching.storage` reads and writes them)."""

from __future__ import annotations

from selfgeom.matching.base import SceneMatches
from selfgeom.matching.storage import read_scene_matches
from selfgeom.pipeline.layout import RunLayout

__all__ = ["read_matches"]


def read_matches(layout: RunLayout, scene: str) -> SceneMatches:
    """The :class:`~selfgeom.matching.base.SceneMatches` the match stage stored."""
    return read_scene_matches(layout.stage_dir(scene, "match"))
