"""Match stage: keypoints and matches of the selected view pairs, stored as Parquet.

Output: ``<scene>/match/{keypoints,matches}.parquet`` and ``match_status.json`` (per-view and
per-pair status with reasons: a pair without matches is recorded, not raised; and ``selection``:
the pair-selection mode with its reason and counts, and the backend that ran with the reason, e.g.
the SIFT fallback when no LightGlue weights are found). The same ``selection`` goes into the run
record (``StageResult.details``).

Backend: ``MatcherConfig.backend="auto"`` (the default) runs ALIKED + LightGlue when the weights
are found offline, else SIFT (:func:`selfgeom.matching.resolve_matcher`). Pairs: every pair up to
``MatcherConfig.pairs.all_pairs_max_views`` views (the paper), sequential + retrieval pairs above
(:mod:`selfgeom.matching.pairs`).

The key covers the resolved matcher config (backend and features as they run) and the sha256 of
every weight file. Features come from the run's feature cache (``_cache/features``) when
``cache_features`` is on.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from selfgeom import progress
from selfgeom.artifacts.ingest import read_manifest
from selfgeom.matching import create_matcher, resolve_matcher
from selfgeom.matching.base import MatcherConfig, resolve_device
from selfgeom.matching.cache import FeatureCache
from selfgeom.matching.storage import STATUS_FILE, write_scene_matches
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "FEATURE_CACHE_DIR", "SPEC", "match"]

CODE_VERSION = "match-2"
FEATURE_CACHE_DIR = "features"
"""Folder of the feature cache under ``RunLayout.cache_dir``."""


def _stored_selection(out: Path) -> dict[str, Any]:
    path = out / STATUS_FILE
    if not path.is_file():
        return {}
    return dict(json.loads(path.read_text(encoding="utf-8")).get("selection", {}))


def match(config: MatcherConfig, layout: RunLayout, scene: str) -> StageResult:
    """Match the selected view pairs of the ingested ``scene``."""
    manifest = read_manifest(layout, scene)
    concrete, backend_reason = resolve_matcher(config)
    matcher = create_matcher(concrete)
    weight_ids = getattr(matcher, "weight_ids", None)
    # the device type, not its name: "auto" on a CPU-only machine keys like "cpu"
    keyed = {k: v for k, v in concrete.to_dict().items() if k != "cache_features"}
    keyed["device"] = resolve_device(concrete.device).type
    key = make_stage_key(
        "match",
        CODE_VERSION,
        {"matcher": keyed, "weights": weight_ids},
        upstream_keys=SPEC.upstream_keys(layout, scene),
    )

    cache_use: dict[str, int] = {}

    def write(out: Path) -> dict[str, float]:
        if progress.listening_now():
            _report_pairs(matcher, scene, config.batch_size)
        cache = (
            FeatureCache(layout.cache_dir() / FEATURE_CACHE_DIR, matcher.extractor_identity())
            if config.cache_features
            else None
        )
        scene_matches = matcher.match_manifest(manifest, cache=cache)
        selection = {
            "pairs": scene_matches.selection,
            "backend": concrete.backend,
            "features": concrete.features,
            "backend_reason": backend_reason,
        }
        scene_matches = dataclasses.replace(scene_matches, selection=selection)
        write_scene_matches(out, scene_matches, stage_key=key.digest)
        if cache is not None:
            cache_use.update(feature_cache_hits=cache.hits, feature_cache_misses=cache.misses)
        return {}

    result = run_stage(layout, scene, "match", key, write)
    return dataclasses.replace(result, details={"selection": _stored_selection(result.path), **cache_use})


SPEC = StageSpec(
    "match", "matcher", match, MatcherConfig, ("ingest",),
    outputs=("keypoints.parquet", "match_status.json", "matches.parquet"),
)  # fmt: skip


def _report_pairs(matcher: Any, scene: str, batch_size: int) -> None:
    """Make ``matcher`` match pairs in chunks of whole batches and report progress after each chunk.

    Pairs are matched independently and in the same order and batches, so the matches are unchanged.
    """
    inner = matcher.match_features

    def match_features(features: Sequence[Any], pairs: Sequence[tuple[int, int]]) -> list[Any]:
        batch = max(1, batch_size)
        chunk = batch * max(1, len(pairs) // (50 * batch))  # about 50 updates
        out: list[Any] = []
        progress.report("match", 0, len(pairs), scene=scene, info="pairs")
        for start in range(0, len(pairs), chunk):
            out += inner(features, pairs[start : start + chunk])
            progress.report("match", len(out), len(pairs), scene=scene, info="pairs")
        return out

    matcher.match_features = match_features
