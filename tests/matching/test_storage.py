"""Match storage: Parquet round trip through selfgeom.schemas.artifacts, filtered pair reads."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from selfgeom.errors import ArtifactError, SchemaError
from selfgeom.matching import MatcherConfig, create_matcher
from selfgeom.matching.storage import (
    KEYPOINTS_FILE,
    MATCHES_FILE,
    STATUS_FILE,
    read_pair,
    read_scene_matches,
    write_scene_matches,
)
from selfgeom.schemas.artifacts import read_table_meta

from .scenes import homography_pair


@pytest.fixture(scope="module")
def scene():
    a, b, _ = homography_pair(120, 160, seed=8)
    blank = np.full_like(a, 60)
    # names deliberately out of sorted order: "zeta" < "alpha" is false, so pair (0, 1) is stored swapped
    return create_matcher(MatcherConfig(backend="sift", max_keypoints=300)).match_images(
        [a, b, blank, a], ["zeta", "alpha", "blank", "mid"], scene="st"
    )


def test_round_trip(scene, tmp_path):
    write_scene_matches(tmp_path, scene, stage_key="k1")
    back = read_scene_matches(tmp_path)
    assert back.scene == "st" and back.view_names == scene.view_names and back.image_hw == scene.image_hw
    assert back.view_status == scene.view_status and back.config == scene.config
    for k in range(4):
        np.testing.assert_array_equal(back.keypoints_px[k], scene.keypoints_px[k])
        np.testing.assert_array_equal(back.keypoint_scores[k], scene.keypoint_scores[k])
        np.testing.assert_array_equal(back.keypoint_scales_px[k], scene.keypoint_scales_px[k])
        np.testing.assert_array_equal(back.keypoint_oris_rad[k], scene.keypoint_oris_rad[k])
    assert len(back.pairs) == 6
    for p, q in zip(scene.pairs, back.pairs, strict=True):
        assert (p.i, p.j, p.status, p.reason) == (q.i, q.j, q.status, q.reason)
        order_p, order_q = np.lexsort((p.idx_j, p.idx_i)), np.lexsort((q.idx_j, q.idx_i))
        np.testing.assert_array_equal(p.idx_i[order_p], q.idx_i[order_q])
        np.testing.assert_array_equal(p.idx_j[order_p], q.idx_j[order_q])
        np.testing.assert_array_equal(p.scores[order_p], q.scores[order_q])
    status = json.loads((tmp_path / STATUS_FILE).read_text())
    assert status["summary"]["views_not_ok"] == {"blank": "no_keypoints"}
    meta = read_table_meta(tmp_path / MATCHES_FILE, "matches")
    assert meta.stage_key == "k1" and meta.pixel_convention == "centre-origin"
    assert meta.num_rows == sum(p.num_matches for p in scene.pairs)


def test_canonical_order_and_coordinates(scene, tmp_path):
    write_scene_matches(tmp_path, scene, stage_key="k")
    t = pq.read_table(tmp_path / MATCHES_FILE).to_pydict()
    assert all(a < b for a, b in zip(t["image0"], t["image1"], strict=True))
    p = scene.pair(0, 1)  # zeta, alpha: stored as image0=alpha
    rows = [k for k, (a, b) in enumerate(zip(t["image0"], t["image1"], strict=True)) if (a, b) == ("alpha", "zeta")]
    assert len(rows) == p.num_matches
    uv_zeta, uv_alpha = scene.uv(p)
    got = {(t["idx1"][k], t["idx0"][k]): (t["x1"][k], t["y1"][k], t["x0"][k], t["y0"][k]) for k in rows}
    for a, b, xz, xa in zip(p.idx_i, p.idx_j, uv_zeta, uv_alpha, strict=True):
        np.testing.assert_allclose(got[(a, b)], [*xz, *xa])


def test_filtered_pair_read_in_either_orientation(scene, tmp_path):
    p = scene.pair(0, 3)
    inl = np.arange(p.num_matches) % 3 != 0
    write_scene_matches(tmp_path, scene, stage_key="k", inliers={(0, 3): inl})
    fwd = read_pair(tmp_path, "zeta", "mid")
    rev = read_pair(tmp_path, "mid", "zeta")
    assert fwd["uv_a"].shape == (p.num_matches, 2)
    np.testing.assert_array_equal(fwd["uv_a"], rev["uv_b"])
    np.testing.assert_array_equal(fwd["idx_a"], rev["idx_b"])
    uv_i, _uv_j = scene.uv(p)
    order = np.argsort(fwd["idx_a"])
    np.testing.assert_array_equal(fwd["uv_a"][order], uv_i[np.argsort(p.idx_i)])
    only = read_pair(tmp_path, "zeta", "mid", inliers_only=True)
    assert only["inlier"].all() and len(only["score"]) == int(inl.sum())
    assert len(read_pair(tmp_path, "zeta", "blank")["score"]) == 0


def test_errors(scene, tmp_path):
    with pytest.raises(ArtifactError):
        read_scene_matches(tmp_path)
    write_scene_matches(tmp_path, scene, stage_key="a")
    other = tmp_path / "other"
    write_scene_matches(other, scene, stage_key="b")
    (tmp_path / KEYPOINTS_FILE).write_bytes((other / KEYPOINTS_FILE).read_bytes())
    with pytest.raises(ArtifactError, match="stage_key"):
        read_scene_matches(tmp_path)
    with pytest.raises(SchemaError):
        write_scene_matches(tmp_path / "x", scene, stage_key="a", inliers={(0, 1): np.ones(3, bool)})


def test_pair_index_column_numbers_the_matched_pairs(scene, tmp_path):
    from selfgeom.schemas.artifacts import read_table

    write_scene_matches(tmp_path, scene, stage_key="k")
    table = read_table(tmp_path / "matches.parquet", "matches")
    pair = table["pair"].to_numpy()
    names = scene.view_names
    for k, p in enumerate(scene.pairs):
        rows = pair == k
        assert int(rows.sum()) == p.num_matches
        if p.num_matches:
            got = {table["image0"][int(i)].as_py() for i in rows.nonzero()[0][:5]} | {
                table["image1"][int(i)].as_py() for i in rows.nonzero()[0][:5]
            }
            assert got == {names[p.i], names[p.j]}
