"""Multi-view feature tracks from pairwise matches (the input of a COLMAP model with real tracks).

Nodes are ``(view, keypoint index)``; every kept match joins its two nodes. The connected
components (union-find, computed with :func:`scipy.sparse.csgraph.connected_components`) are the
tracks. A track that holds two different keypoints of one view is inconsistent (some match in it
is wrong, and nothing says which) and is dropped whole; so is a track seen in fewer than
``min_track_length`` views. Pure numpy; the output order is canonical (tracks sorted by their
smallest ``(view, keypoint)`` node, observations by view), so equal inputs give equal tracks.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from selfgeom.errors import BadInputError, ShapeError

logger = logging.getLogger(__name__)

__all__ = ["PairKeypointMatches", "Tracks", "build_tracks"]


@dataclasses.dataclass(frozen=True)
class PairKeypointMatches:
    """Kept matches of views ``i != j``: keypoint indices ``idx_i``, ``idx_j`` ``(M,)``."""

    i: int
    j: int
    idx_i: np.ndarray
    idx_j: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Tracks:
    """Tracks in CSR form: track ``t`` observes keypoints ``keypoint[offsets[t]:offsets[t+1]]``
    of views ``view[...]`` (one observation per view, views ascending).

    ``num_inconsistent``: components dropped for two keypoints in one view; ``num_short``:
    components dropped for spanning fewer than ``min_track_length`` views.
    """

    view: np.ndarray
    keypoint: np.ndarray
    offsets: np.ndarray
    num_inconsistent: int
    num_short: int

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def lengths(self) -> np.ndarray:
        """Views per track, ``(T,)``."""
        return np.diff(self.offsets)

    def track(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """``(views, keypoints)`` of track ``t``."""
        a, b = int(self.offsets[t]), int(self.offsets[t + 1])
        return self.view[a:b], self.keypoint[a:b]


def _check_pair(p: PairKeypointMatches, num_keypoints: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    n = len(num_keypoints)
    if not (0 <= p.i < n and 0 <= p.j < n) or p.i == p.j:
        raise BadInputError(f"pair ({p.i}, {p.j}) must name two different views in [0, {n})")
    a = np.asarray(p.idx_i, dtype=np.int64).reshape(-1)
    b = np.asarray(p.idx_j, dtype=np.int64).reshape(-1)
    if a.shape != b.shape:
        raise ShapeError(f"pair ({p.i}, {p.j}): idx_i {a.shape} and idx_j {b.shape} differ")
    for view, idx in ((p.i, a), (p.j, b)):
        if len(idx) and (idx.min() < 0 or idx.max() >= num_keypoints[view]):
            raise BadInputError(
                f"pair ({p.i}, {p.j}): keypoint index out of range [0, {num_keypoints[view]}) for view {view}"
            )
    return a, b


def build_tracks(
    pairs: Sequence[PairKeypointMatches], num_keypoints: Sequence[int], *, min_track_length: int = 2
) -> Tracks:
    """Tracks of the kept matches ``pairs`` over views with ``num_keypoints[v]`` keypoints each."""
    if min_track_length < 2:
        raise BadInputError(f"min_track_length must be >= 2, got {min_track_length}")
    base = np.concatenate([[0], np.cumsum(np.asarray(num_keypoints, dtype=np.int64))])
    src, dst = [], []
    for p in pairs:
        a, b = _check_pair(p, num_keypoints)
        src.append(base[p.i] + a)
        dst.append(base[p.j] + b)
    empty = np.zeros(0, np.int64)
    if not src or sum(len(s) for s in src) == 0:
        return Tracks(empty.astype(np.int32), empty, np.zeros(1, np.int64), 0, 0)
    u, w = np.concatenate(src), np.concatenate(dst)
    nodes = np.unique(np.concatenate([u, w]))  # only matched keypoints become nodes
    ui, wi = np.searchsorted(nodes, u), np.searchsorted(nodes, w)
    graph = coo_matrix((np.ones(len(ui), np.int8), (ui, wi)), shape=(len(nodes), len(nodes)))
    num_components, label = connected_components(graph, directed=False)
    view = (np.searchsorted(base, nodes, side="right") - 1).astype(np.int64)
    keypoint = nodes - base[view]

    # Components are identified by their smallest node; nodes sorted by (component, view, keypoint).
    first = np.full(num_components, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(first, label, nodes)
    comp = first[label]
    order = np.lexsort((keypoint, view, comp))
    comp, view, keypoint = comp[order], view[order], keypoint[order]
    new_comp = np.r_[True, comp[1:] != comp[:-1]]
    starts = np.flatnonzero(new_comp)
    num_views = np.diff(np.r_[starts, len(comp)])
    comp_index = np.cumsum(new_comp) - 1
    bad_component = np.zeros(len(starts), bool)
    bad_component[comp_index[np.flatnonzero(~new_comp & np.r_[False, view[1:] == view[:-1]])]] = True
    short = ~bad_component & (num_views < min_track_length)
    keep = ~bad_component & ~short
    node_keep = keep[comp_index]
    offsets = np.concatenate([[0], np.cumsum(num_views[keep])]).astype(np.int64)
    tracks = Tracks(
        view=view[node_keep].astype(np.int32),
        keypoint=keypoint[node_keep].astype(np.int64),
        offsets=offsets,
        num_inconsistent=int(bad_component.sum()),
        num_short=int(short.sum()),
    )
    logger.debug(
        "%d tracks (mean length %.2f); dropped %d inconsistent, %d short",
        len(tracks),
        float(tracks.lengths.mean()) if len(tracks) else 0.0,
        tracks.num_inconsistent,
        tracks.num_short,
    )
    return tracks
