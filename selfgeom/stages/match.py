"""Match stage: keypoints and matches of every selected view pair, stored as Parquet.

Output: ``<scene>/match/{keypoints,matches}.parquet`` and ``match_status.json`` (per-view and
per-pair status with reasons: a pair without matches is recorded, not raised). Pairs: all pairs,
as the paper does. The key covers the matcher config and, for LightGlue, its weight files.
"""

from __future__ import annotations

import logging
from pathlib import Path

from selfgeom.matching import create_matcher
from selfgeom.matching.base import MatcherConfig, SceneMatches, resolve_device
from selfgeom.matching.storage import read_scene_matches, write_scene_matches
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage, upstream_key
from selfgeom.stages.ingest import read_manifest

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "match", "read_matches"]

CODE_VERSION = "match-1"


def match(config: MatcherConfig, layout: RunLayout, scene: str) -> StageResult:
    """Match all view pairs of the ingested ``scene``."""
    manifest = read_manifest(layout, scene)
    matcher = create_matcher(config)
    weight_ids = getattr(matcher, "weight_ids", None)
    # the device type, not its name: "auto" on a CPU-only machine keys like "cpu"
    matcher_key = {**config.to_dict(), "device": resolve_device(config.device).type}
    key = make_stage_key(
        "match", CODE_VERSION, {"matcher": matcher_key, "weights": weight_ids},
        upstream_keys=[upstream_key(layout, scene, "ingest")],
    )

    def write(out: Path) -> dict[str, float]:
        scene_matches = matcher.match_manifest(manifest)
        write_scene_matches(out, scene_matches, stage_key=key.digest)
        return {}

    return run_stage(layout, scene, "match", key, write)


def read_matches(layout: RunLayout, scene: str) -> SceneMatches:
    """The :class:`~selfgeom.matching.base.SceneMatches` the match stage stored."""
    return read_scene_matches(layout.stage_dir(scene, "match"))
