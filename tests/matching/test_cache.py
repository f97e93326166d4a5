"""The per-view feature cache: a round trip, keys by content and extractor, unreadable files are misses."""

from __future__ import annotations

import numpy as np
import torch

from selfgeom.matching.base import MatcherConfig
from selfgeom.matching.cache import FeatureCache
from selfgeom.matching.sift import SiftMatcher

from .scenes import homography_pair


def test_round_trip_and_reuse(tmp_path):
    a, b, _ = homography_pair(120, 160, seed=5)
    matcher = SiftMatcher(MatcherConfig(backend="sift", max_keypoints=200))
    cache = FeatureCache(tmp_path, matcher.extractor_identity())
    first = matcher.extract([a, b], cache)
    assert (cache.hits, cache.misses) == (0, 2) and len(list(tmp_path.rglob("*.safetensors"))) == 2
    again = matcher.extract([b, a], cache)
    assert (cache.hits, cache.misses) == (2, 2)
    for x, y in ((first[0], again[1]), (first[1], again[0])):
        np.testing.assert_array_equal(x.keypoints_px, y.keypoints_px)
        np.testing.assert_array_equal(x.scales_px, y.scales_px)
        torch.testing.assert_close(x.descriptors, y.descriptors, rtol=0, atol=0)
        assert x.image_hw == y.image_hw and y.net == {}


def test_another_extractor_or_image_misses_and_a_broken_file_is_recomputed(tmp_path, caplog):
    a, _, _ = homography_pair(120, 160, seed=6)
    a = np.repeat(a[..., None], 3, axis=2) if a.ndim == 2 else a  # the checked RGB image is what is keyed
    small = SiftMatcher(MatcherConfig(backend="sift", max_keypoints=50))
    large = SiftMatcher(MatcherConfig(backend="sift", max_keypoints=100))
    c_small = FeatureCache(tmp_path, small.extractor_identity())
    c_large = FeatureCache(tmp_path, large.extractor_identity())
    assert c_small.path(a) != c_large.path(a) and c_small.path(a) != c_small.path(a[::-1].copy())
    small.extract([a], c_small)
    assert large.extract([a], c_large)[0].num_keypoints == 100 and c_large.misses == 1
    c_small.path(a).write_bytes(b"not a safetensors file")
    with caplog.at_level("WARNING", logger="selfgeom.matching.cache"):
        feats = small.extract([a], c_small)
    assert feats[0].num_keypoints == 50 and any("ignoring" in r.getMessage() for r in caplog.records)
    assert c_small.get(a, torch.device("cpu")) is not None  # rewritten
