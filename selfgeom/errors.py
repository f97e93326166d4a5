"""Domain errors. Every error a user can trigger derives from :class:`SelfGeomError`.

Errors that concern one scene or file carry ``scene`` / ``path`` and a ``fix`` hint so that a
batch run can record them per scene and carry on.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "ArtifactError",
    "BadInputError",
    "ConfigError",
    "GeometryError",
    "LockedError",
    "SchemaError",
    "SelfGeomError",
    "ShapeError",
]


class SelfGeomError(Exception):
    """Base class of all selfgeom errors."""


class BadInputError(SelfGeomError, ValueError):
    """Input data is missing, unreadable or inconsistent. Not retried by the pipeline."""

    def __init__(
        self,
        message: str,
        *,
        scene: str | None = None,
        path: str | Path | None = None,
        fix: str | None = None,
    ) -> None:
        self.scene = scene
        self.path = None if path is None else str(path)
        self.fix = fix
        parts = []
        if scene is not None:
            parts.append(f"scene {scene!r}")
        if self.path is not None:
            parts.append(f"file {self.path}")
        where = f"[{', '.join(parts)}] " if parts else ""
        hint = f" Fix: {fix}" if fix else ""
        super().__init__(f"{where}{message}{hint}")


class ConfigError(SelfGeomError, ValueError):
    """A configuration has unknown keys, wrong types or invalid values."""


class SchemaError(SelfGeomError, ValueError):
    """An artifact on disk has a wrong or outdated schema."""


class GeometryError(SelfGeomError, ValueError):
    """A geometric computation is degenerate (e.g. collinear camera centres)."""


class ShapeError(GeometryError):
    """A tensor argument has the wrong shape or dtype."""


class ArtifactError(SelfGeomError):
    """An artifact is missing, partial or was produced under a different key."""


class LockedError(SelfGeomError):
    """Another run holds the lock of a scene."""
