"""Tracks from pairwise matches on hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import BadInputError, ShapeError
from selfgeom.export.tracks import PairKeypointMatches, build_tracks


def _pm(i: int, j: int, pairs: list[tuple[int, int]]) -> PairKeypointMatches:
    a = np.array([p[0] for p in pairs], np.int32)
    b = np.array([p[1] for p in pairs], np.int32)
    return PairKeypointMatches(i, j, a, b)


def _as_sets(tracks) -> list[list[tuple[int, int]]]:
    return [list(zip(*(x.tolist() for x in tracks.track(t)), strict=True)) for t in range(len(tracks))]


def test_chain_merges_and_is_ordered() -> None:
    # view0 kp3 - view1 kp0 - view2 kp5 (a chain over two pairs), and view0 kp1 - view2 kp2.
    pairs = [_pm(0, 1, [(3, 0)]), _pm(1, 2, [(0, 5)]), _pm(0, 2, [(1, 2)])]
    tracks = build_tracks(pairs, [4, 2, 6])
    assert _as_sets(tracks) == [[(0, 1), (2, 2)], [(0, 3), (1, 0), (2, 5)]]
    assert tracks.lengths.tolist() == [2, 3]
    assert tracks.num_inconsistent == 0 and tracks.num_short == 0


def test_inconsistent_track_is_dropped_whole() -> None:
    # view0 kp0 ~ view1 kp0 ~ view2 kp0 ~ view0 kp1: two keypoints of view 0 in one track.
    pairs = [_pm(0, 1, [(0, 0), (2, 1)]), _pm(1, 2, [(0, 0)]), _pm(0, 2, [(1, 0)])]
    tracks = build_tracks(pairs, [3, 2, 1])
    assert _as_sets(tracks) == [[(0, 2), (1, 1)]]
    assert tracks.num_inconsistent == 1


def test_min_track_length_and_order_independence() -> None:
    pairs = [_pm(0, 1, [(0, 0), (1, 1)]), _pm(1, 2, [(0, 0)]), _pm(2, 3, [(0, 0)])]
    long_only = build_tracks(pairs, [2, 2, 1, 1], min_track_length=3)
    assert _as_sets(long_only) == [[(0, 0), (1, 0), (2, 0), (3, 0)]]
    assert long_only.num_short == 1
    shuffled = build_tracks(pairs[::-1], [2, 2, 1, 1], min_track_length=3)
    assert _as_sets(shuffled) == _as_sets(long_only)


def test_duplicate_match_and_reversed_pair() -> None:
    # The same correspondence listed twice and once as (j, i) is one track of two views.
    pairs = [_pm(0, 1, [(2, 1), (2, 1)]), _pm(1, 0, [(1, 2)])]
    assert _as_sets(build_tracks(pairs, [3, 2])) == [[(0, 2), (1, 1)]]


def test_empty_and_bad_inputs() -> None:
    assert len(build_tracks([], [5, 5])) == 0
    assert len(build_tracks([_pm(0, 1, [])], [5, 5])) == 0
    with pytest.raises(BadInputError):
        build_tracks([_pm(0, 1, [(5, 0)])], [5, 5])
    with pytest.raises(BadInputError):
        build_tracks([_pm(0, 0, [(1, 0)])], [5, 5])
    with pytest.raises(ShapeError):
        build_tracks([PairKeypointMatches(0, 1, np.zeros(2, int), np.zeros(3, int))], [5, 5])
    with pytest.raises(BadInputError):
        build_tracks([], [5, 5], min_track_length=1)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_random_graph_properties(seed: int) -> None:
    """Every track: one keypoint per view, views ascending, every edge inside one kept track joins it."""
    rng = np.random.default_rng(seed)
    n_views, n_kp = int(rng.integers(2, 6)), [int(k) for k in rng.integers(1, 12, 6)]
    pairs = []
    for i in range(n_views):
        for j in range(i + 1, n_views):
            m = int(rng.integers(0, 8))
            pairs.append(PairKeypointMatches(i, j, rng.integers(0, n_kp[i], m), rng.integers(0, n_kp[j], m)))
    tracks = build_tracks(pairs, n_kp[:n_views])
    node_track: dict[tuple[int, int], int] = {}
    for t in range(len(tracks)):
        views, kps = tracks.track(t)
        assert len(views) >= 2 and np.all(np.diff(views) > 0)
        for v, k in zip(views.tolist(), kps.tolist(), strict=True):
            assert (v, k) not in node_track
            node_track[(v, k)] = t
    for p in pairs:
        for a, b in zip(p.idx_i.tolist(), p.idx_j.tolist(), strict=True):
            ta, tb = node_track.get((p.i, a)), node_track.get((p.j, b))
            assert ta == tb  # both in the same track, or both dropped
    again = build_tracks(list(reversed(pairs)), n_kp[:n_views])
    assert _as_sets(again) == _as_sets(tracks)
