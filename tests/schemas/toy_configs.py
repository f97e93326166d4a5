"""A small nested StageConfig for the config-schema and CLI tests."""

from __future__ import annotations

import dataclasses

from selfgeom.schemas.config import StageConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class Inner(StageConfig):
    lr: float = 1e-3
    steps: int = 10
