"""The ingest stage's frozen scene manifest."""

from __future__ import annotations

from selfgeom.pipeline.layout import RunLayout
from selfgeom.schemas.manifest import SceneManifest

__all__ = ["read_manifest"]


def read_manifest(layout: RunLayout, scene: str) -> SceneManifest:
    """The manifest the ingest stage stored for ``scene``."""
    return SceneManifest.load(layout.manifest(scene))
