"""selfgeom.matching: feature matching, pair selection, pseudo-correspondence filtering, quality.

Pixel convention: every ``*_px`` coordinate is centre-origin in pixels of the original image (the
centre of the top-left pixel is ``(0, 0)``, OpenCV).

Import the submodules directly (``selfgeom.matching.sift``, ``.lightglue``, ``.weights``,
``.pairs``, ``.filtering``, ``.quality``, ``.storage``, ``.cache``); :func:`create_matcher` builds
the backend of a config, resolving ``backend="auto"`` with :func:`resolve_matcher`. The LightGlue
backend imports kornia only when it is built.
"""

from __future__ import annotations

import logging

from selfgeom.errors import BadInputError
from selfgeom.matching.base import Matcher, MatcherConfig, SceneMatches, TooFewMatchesError

__all__ = ["Matcher", "MatcherConfig", "SceneMatches", "TooFewMatchesError", "create_matcher", "resolve_matcher"]

logger = logging.getLogger(__name__)


def resolve_matcher(config: MatcherConfig) -> tuple[MatcherConfig, str]:
    """The concrete config ``config`` runs with, and why.

    ``backend="auto"`` becomes ``lightglue`` (``auto`` features: ALIKED) when that backend's weights
    are found offline, else ``sift``; the fallback is logged as a warning with the reason (the
    missing files and the directories searched). Other backends are returned as configured.
    """
    if config.backend != "auto":
        return config.concrete(), "configured"
    lightglue = config.concrete("lightglue")
    from selfgeom.matching.weights import find_weight_files

    try:
        find_weight_files(lightglue.features, lightglue.weights_dir, lightglue.aliked_model)
    except BadInputError as exc:
        reason = f"SIFT fallback: {exc}"
        logger.warning("matcher backend 'auto': %s", reason)
        return config.concrete("sift"), reason
    return lightglue, f"LightGlue/{lightglue.features} weights found"


def create_matcher(config: MatcherConfig) -> Matcher:
    """The matcher of ``config.backend`` (``auto``: see :func:`resolve_matcher`)."""
    concrete, _ = resolve_matcher(config)
    if concrete.backend == "sift":
        from selfgeom.matching.sift import SiftMatcher

        return SiftMatcher(concrete)
    from selfgeom.matching.lightglue import LightGlueMatcher

    return LightGlueMatcher(concrete)
