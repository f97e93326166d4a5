"""The match stage's coverage rule: a view whose pairs all fall under the pair floor keeps its best
pairs (``MatcherConfig.cover_min_matches`` / ``cover_pairs``)."""

from __future__ import annotations

import numpy as np
import pytest

from selfgeom.errors import ConfigError
from selfgeom.matching.base import COVER_MIN_MATCHES_LIGHTGLUE, MatcherConfig, PairMatches, cover_isolated_views


def _pair(i: int, j: int, m: int, floor: int = 15) -> PairMatches:
    idx = np.arange(m, dtype=np.int32)
    status = "ok" if m >= floor else "too_few_matches" if m else "no_matches"
    return PairMatches(i, j, idx, idx.copy(), np.ones(m, np.float32), status, "" if m >= floor else "few")


def _status(pairs: list[PairMatches]) -> dict[tuple[int, int], str]:
    return {(p.i, p.j): p.status for p in pairs}


def test_an_isolated_view_keeps_its_best_pairs_down_to_the_coverage_floor():
    # views 0-1-2 linked; view 3's pairs have 14, 13, 11 and 9 matches, view 4's 9 at most
    pairs = [_pair(0, 1, 80), _pair(1, 2, 60), _pair(0, 2, 40), _pair(0, 3, 13), _pair(1, 3, 14), _pair(2, 3, 11)]
    pairs += [_pair(3, 4, 9), _pair(0, 4, 5)]
    out = cover_isolated_views(pairs, 5, MatcherConfig(cover_min_matches=10, cover_pairs=2))
    st = _status(out)
    assert st[(1, 3)] == st[(0, 3)] == "ok"  # the two best of view 3
    assert st[(2, 3)] == "too_few_matches"  # beyond cover_pairs
    assert st[(3, 4)] == st[(0, 4)] == "too_few_matches"  # view 4: nothing reaches the coverage floor
    rescued = [p for p in out if p.status == "ok" and p.reason]
    assert {(p.i, p.j) for p in rescued} == {(0, 3), (1, 3)}
    assert all(p.reason.startswith("coverage: view 3") for p in rescued)
    # the input is not modified and the matches are the same arrays
    assert _status(pairs)[(1, 3)] == "too_few_matches"
    assert out[4].idx_i is pairs[4].idx_i


def test_views_with_an_ok_pair_and_rescued_pairs_count_for_both_views():
    # view 0 isolated; its best pair (0, 1) links it to view 1, which is then covered too
    pairs = [_pair(0, 1, 12), _pair(1, 2, 11), _pair(2, 3, 50), _pair(0, 2, 10)]
    out = cover_isolated_views(pairs, 4, MatcherConfig(cover_min_matches=10, cover_pairs=1))
    st = _status(out)
    assert st == {(0, 1): "ok", (1, 2): "too_few_matches", (2, 3): "ok", (0, 2): "too_few_matches"}


def test_off_backend_defaults_and_validation():
    pairs = [_pair(0, 1, 80), _pair(0, 2, 12)]
    assert _status(cover_isolated_views(pairs, 3, MatcherConfig(cover_min_matches=0)))[(0, 2)] == "too_few_matches"
    # the default: on for LightGlue (and auto, which resolves to it when its weights are found), off for SIFT
    for backend, status in (("lightglue", "ok"), ("auto", "ok"), ("sift", "too_few_matches")):
        assert _status(cover_isolated_views(pairs, 3, MatcherConfig(backend=backend)))[(0, 2)] == status
    assert MatcherConfig().concrete("lightglue").cover_min_matches == COVER_MIN_MATCHES_LIGHTGLUE
    assert MatcherConfig().concrete("sift").cover_min_matches == 0
    assert MatcherConfig(backend="sift", cover_min_matches=12).concrete().cover_min_matches == 12  # explicit wins
    assert MatcherConfig(min_matches=6).coverage_floor() == 6  # never above the pair floor: a no-op there
    with pytest.raises(ConfigError, match="cover_min_matches"):
        MatcherConfig(cover_min_matches=20)  # above the pair floor
    with pytest.raises(ConfigError, match="cover_pairs"):
        MatcherConfig(cover_pairs=0)


def test_match_images_applies_the_rule_and_storage_keeps_the_reason(tmp_path):
    from selfgeom.matching import create_matcher
    from selfgeom.matching.storage import read_scene_matches, write_scene_matches

    from .scenes import homography_pair, noise_texture

    a, b, _ = homography_pair(120, 160, seed=8)
    other = noise_texture(120, 160, seed=5)
    # a pair floor above every pair's count: only the coverage rule can make pairs usable
    cfg = MatcherConfig(backend="sift", max_keypoints=300, min_matches=400, cover_min_matches=10, cover_pairs=1)
    sm = create_matcher(cfg).match_images([a, b, other], ["a", "b", "other"], scene="cov")
    best = max(sm.pairs, key=lambda p: p.num_matches)
    assert (best.i, best.j) == (0, 1) and best.num_matches >= 50
    # view 2 (unrelated texture) joins only through its own rescued pair, if one reaches the floor
    assert all(p.reason.startswith("coverage: view") for p in sm.usable_pairs())
    others = [p for p in sm.usable_pairs() if (p.i, p.j) != (0, 1)]
    assert len(others) <= cfg.cover_pairs and all(p.reason.startswith("coverage: view 2") for p in others)
    assert best.status == "ok" and best.reason.startswith("coverage: view 0")
    assert {"i": 0, "j": 1, "reason": best.reason} in sm.summary()["pairs_covered"]
    write_scene_matches(tmp_path, sm, stage_key="k")
    back = read_scene_matches(tmp_path)
    assert [(p.status, p.reason) for p in back.pairs] == [(p.status, p.reason) for p in sm.pairs]
    off = create_matcher(cfg.replace(cover_min_matches=0, min_pairs=0)).match_images([a, b], ["a", "b"], scene="cov")
    assert off.usable_pairs() == []
