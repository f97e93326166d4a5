"""selfgeom.matching: feature matching, pair selection, pseudo-correspondence filtering, quality.

Pixel convention: every ``*_px`` coordinate is centre-origin in pixels of the original image (the
centre of the top-left pixel is ``(0, 0)``, OpenCV).

Import the submodules directly (``selfgeom.matching.sift``, ``.lightglue``, ``.pairs``,
``.filtering``, ``.quality``, ``.storage``); :func:`create_matcher` picks the backend of a config.
The LightGlue backend imports kornia only when it is built.
"""

from __future__ import annotations

from selfgeom.matching.base import Matcher, MatcherConfig, SceneMatches, TooFewMatchesError

__all__ = ["Matcher", "MatcherConfig", "SceneMatches", "TooFewMatchesError", "create_matcher"]


def create_matcher(config: MatcherConfig) -> Matcher:
    """The matcher of ``config.backend`` (LightGlue loads its weights offline, see its module)."""
    if config.backend == "sift":
        from selfgeom.matching.sift import SiftMatcher

        return SiftMatcher(config)
    from selfgeom.matching.lightglue import LightGlueMatcher

    return LightGlueMatcher(config)
