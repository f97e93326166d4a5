"""The objective registry: each TTA objective by its ``TTAConfig.objective`` name.

:func:`selfgeom.tta.loop.run_tta` builds its default objective here. The method's modules depend
one way: the peers (:mod:`selfgeom.tta.peers`) on :mod:`selfgeom.tta.objectives`, this registry on
both, the loop on the registry.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from selfgeom.errors import ConfigError
from selfgeom.tta.config import ObjectiveName, TTAConfig
from selfgeom.tta.objectives import Objective, SelfGeometry
from selfgeom.tta.peers.free_geometry.objective import FreeGeometry
from selfgeom.tta.peers.tco.objective import TCO

__all__ = ["OBJECTIVES", "make_objective"]

OBJECTIVES: Mapping[ObjectiveName, Callable[[TTAConfig], Objective]] = {
    "self-geometry": SelfGeometry,
    "free-geometry": lambda config: FreeGeometry(config, config.free_geometry),
    "tco": lambda config: TCO(config, config.tco),
}


def make_objective(config: TTAConfig) -> Objective:
    """The objective named by ``config.objective``."""
    if config.objective not in OBJECTIVES:
        raise ConfigError(f"unknown TTA objective {config.objective!r}; objectives are {sorted(OBJECTIVES)}")
    return OBJECTIVES[config.objective](config)
