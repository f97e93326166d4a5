"""Domain errors. Every error a user can trigger derives from :class:`SelfGeomError`.

Errors that concern one scene or file carry ``scene`` / ``path`` and a ``fix`` hint so that a
batch run can record them per scene and carry on. Their text is one paragraph:
``[scene 'x', file /path] what went wrong. Fix: what to do.``
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = [
    "ArtifactError",
    "BadInputError",
    "ConfigError",
    "DiskFullError",
    "GeometryError",
    "LocatedError",
    "LockedError",
    "MissingUpstreamError",
    "PrefectStartupError",
    "SchemaError",
    "SelfGeomError",
    "ShapeError",
    "WorkDirNotWritableError",
]


def _rebuild(cls: type[SelfGeomError], args: tuple[Any, ...], state: dict[str, Any]) -> SelfGeomError:
    err = cls.__new__(cls, *args)
    err.args = args
    err.__dict__.update(state)
    return err


class SelfGeomError(Exception):
    """Base class of all selfgeom errors."""

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickle with the attributes (scene, path, fix ...), whatever the subclass's ``__init__`` takes."""
        return _rebuild, (type(self), self.args, dict(self.__dict__))


class LocatedError(SelfGeomError):
    """An error about one scene and/or file, with the fix (``scene``, ``path``, ``fix`` attributes)."""

    def __init__(
        self,
        message: str,
        *,
        scene: str | None = None,
        path: str | Path | None = None,
        fix: str | None = None,
    ) -> None:
        self.message = message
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


class BadInputError(LocatedError, ValueError):
    """Input data is missing, unreadable or inconsistent. Not retried by the pipeline."""


class WorkDirNotWritableError(LocatedError):
    """The work directory (or a file in it) cannot be written: a read-only file system or no permission."""


class DiskFullError(LocatedError):
    """Writing an artifact ran out of disk space or quota. Published outputs are kept; rerun after freeing space."""


class PrefectStartupError(SelfGeomError):
    """No Prefect API server could be reached or started within the retry budget."""

    def __init__(self, message: str, *, fix: str) -> None:
        self.message = message
        self.fix = fix
        super().__init__(f"{message} Fix: {fix}")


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


class MissingUpstreamError(ArtifactError):
    """A stage's input stage has no complete output. The runners record the stage as blocked by it."""

    def __init__(self, scene: str, stage: str) -> None:
        self.scene = scene
        self.stage = stage
        self.fix = f"run (or fix) stage {stage!r} first"
        super().__init__(f"scene {scene!r}: stage {stage!r} has no complete output; run it first")


class LockedError(SelfGeomError):
    """Another run holds the lock of a scene."""
