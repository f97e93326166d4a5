"""Where the shipped data lives: the sample scene and the sg-tiny weights under the repo's ``data/``.

``SELFGEOM_DATA_DIR`` overrides the location (e.g. for an installed, non-editable package).
"""

from __future__ import annotations

import os
from pathlib import Path

from selfgeom.errors import BadInputError

__all__ = ["data_dir", "sample_scene_dir"]


def data_dir() -> Path:
    """The shipped data directory."""
    env = os.environ.get("SELFGEOM_DATA_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[1] / "data"
    if not path.is_dir():
        raise BadInputError(
            "the shipped data directory is missing", path=path,
            fix="run from a source checkout (make demo) or set SELFGEOM_DATA_DIR to a copy of data/",
        )
    return path


def sample_scene_dir() -> Path:
    """The embedded synthetic sample scene (``data/sample_scene``)."""
    return data_dir() / "sample_scene"
