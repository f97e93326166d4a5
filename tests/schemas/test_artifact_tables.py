"""Parquet artifact tables: schema conformance, versioned validation on read, filtered pair reads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from selfgeom.errors import ArtifactError, SchemaError
from selfgeom.schemas import artifacts as A

KEY = "ab" * 32
CONFIG = '{"matcher": "lightglue", "max_keypoints": 2048}'


def make_matches(
    seed: int = 0, pairs: tuple[tuple[str, str], ...] = (("a", "b"), ("a", "c"), ("b", "c")), n: int = 300
) -> pa.Table:
    """A plain (undictionaried, float64) matches table, as a matcher would build it."""
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in A.MATCHES_SCHEMA.names}
    for p, (i0, i1) in enumerate(pairs):
        m = n + 17 * p
        cols["scene"] += ["s1"] * m
        cols["pair"] += [p] * m
        cols["image0"] += [i0] * m
        cols["image1"] += [i1] * m
        cols["idx0"] += list(rng.permutation(m))
        cols["idx1"] += list(rng.permutation(m))
        for c in ("x0", "y0", "x1", "y1"):
            cols[c] += list(rng.uniform(-0.5, 639.5, m))
        cols["score"] += list(rng.random(m))
        cols["inlier"] += list(rng.random(m) > 0.4)
    return pa.table({k: cols[k] for k in reversed(A.MATCHES_SCHEMA.names)})  # column order is free


def test_write_read_round_trip_and_metadata(tmp_path: Path) -> None:
    raw = make_matches()
    path = A.write_table(tmp_path / "m.parquet", raw, kind="matches", stage_key=KEY, config_json=CONFIG)
    table = A.read_table(path, "matches")
    assert table.schema.remove_metadata().equals(A.MATCHES_SCHEMA)
    assert table.num_rows == raw.num_rows
    np.testing.assert_array_equal(table["x0"].to_numpy(), np.asarray(raw["x0"].to_numpy(), dtype=np.float32))
    assert table["image1"].to_pylist() == raw["image1"].to_pylist()
    meta = A.read_table_meta(path, "matches")
    assert (meta.kind, meta.schema_version, meta.stage_key, meta.num_rows) == ("matches", 2, KEY, raw.num_rows)
    assert meta.pixel_convention == A.PIXEL_CONVENTION
    assert meta.config_json == '{"matcher":"lightglue","max_keypoints":2048}'  # canonicalised
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.parquet"]  # no temporary leftovers


def test_writes_are_deterministic(tmp_path: Path) -> None:
    for name in ("one.parquet", "two.parquet"):
        A.write_table(tmp_path / name, make_matches(3), kind="matches", stage_key=KEY, config_json=CONFIG)
    assert (tmp_path / "one.parquet").read_bytes() == (tmp_path / "two.parquet").read_bytes()


def test_filtered_read_of_one_pair(tmp_path: Path) -> None:
    raw = make_matches(1)
    path = A.write_table(tmp_path / "m.parquet", raw, kind="matches", stage_key=KEY, config_json=CONFIG)
    i0 = np.asarray(raw["image0"].to_pylist())
    i1 = np.asarray(raw["image1"].to_pylist())
    inl = raw["inlier"].to_numpy(zero_copy_only=False)
    mask = (i0 == "a") & (i1 == "c") & inl
    got = A.read_table(
        path,
        "matches",
        columns=["idx0", "idx1", "score"],
        filters=[("image0", "==", "a"), ("image1", "==", "c"), ("inlier", "==", True)],
    )
    assert got.column_names == ["idx0", "idx1", "score"] and got.schema.field("idx0").type == pa.int32()
    np.testing.assert_array_equal(got["idx0"].to_numpy(), raw["idx0"].to_numpy()[mask])
    np.testing.assert_array_equal(got["idx1"].to_numpy(), raw["idx1"].to_numpy()[mask])
    again = A.read_pair_matches(path, "a", "c", columns=["idx0", "idx1", "score"], inliers_only=True)
    assert again.equals(got)
    everything = A.read_pair_matches(path, "a", "c")
    assert everything.num_rows == int(((i0 == "a") & (i1 == "c")).sum())
    with pytest.raises(SchemaError, match="canonical order"):
        A.read_pair_matches(path, "c", "a")
    with pytest.raises(SchemaError, match=r"no columns \['idx2'\]"):
        A.read_table(path, "matches", columns=["idx2"])
    with pytest.raises(SchemaError, match="invalid read"):
        A.read_table(path, "matches", filters=[("nope", "==", 1)])


def test_pair_key() -> None:
    assert A.pair_key("b", "a") == ("a", "b") and A.pair_key("a", "b") == ("a", "b")
    with pytest.raises(SchemaError):
        A.pair_key("a", "a")


@pytest.mark.parametrize(
    ("mutate", "fragment"),
    [
        (lambda t: t.drop_columns(["score"]), r"missing columns \['score'\]"),
        (lambda t: t.append_column("extra", pa.array(np.zeros(len(t)))), r"unexpected columns \['extra'\]"),
        (lambda t: t.set_column(t.schema.get_field_index("x0"), "x0", pa.array([None] * len(t), pa.float64())), "null"),
        (
            lambda t: t.set_column(t.schema.get_field_index("image0"), "image0", pa.array(["z"] * len(t))),
            "image0 < image1",
        ),
        (lambda t: t.set_column(t.schema.get_field_index("image1"), "image1", t["image0"]), "image0 < image1"),
        (lambda t: t.set_column(t.schema.get_field_index("y1"), "y1", pa.array(np.full(len(t), np.nan))), "non-finite"),
        (lambda t: t.set_column(t.schema.get_field_index("idx1"), "idx1", pa.array(np.full(len(t), -1))), "negative"),
        (
            lambda t: t.set_column(t.schema.get_field_index("idx0"), "idx0", pa.array(np.full(len(t), 2**40))),
            "does not cast",
        ),
    ],
)
def test_bad_tables_are_refused_and_the_old_file_survives(tmp_path: Path, mutate, fragment: str) -> None:
    path = A.write_table(tmp_path / "m.parquet", make_matches(), kind="matches", stage_key=KEY, config_json=CONFIG)
    before = path.read_bytes()
    with pytest.raises(SchemaError, match=fragment):
        A.write_table(path, mutate(make_matches(5)), kind="matches", stage_key=KEY, config_json=CONFIG)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.parquet"]


def test_bad_write_arguments(tmp_path: Path) -> None:
    with pytest.raises(SchemaError, match="config_json"):
        A.write_table(tmp_path / "m.parquet", make_matches(), kind="matches", stage_key=KEY, config_json="{")
    with pytest.raises(SchemaError, match="stage_key"):
        A.write_table(tmp_path / "m.parquet", make_matches(), kind="matches", stage_key="", config_json=CONFIG)
    with pytest.raises(SchemaError, match="unknown table kind"):
        A.write_table(tmp_path / "m.parquet", make_matches(), kind="tracks", stage_key=KEY, config_json=CONFIG)  # type: ignore[arg-type]


def _write_raw(path: Path, table: pa.Table, **meta: str) -> Path:
    pq.write_table(table.replace_schema_metadata(meta), path)
    return path


def test_old_or_wrong_schema_is_refused_with_a_clear_message(tmp_path: Path) -> None:
    good = A.conform_table(make_matches(), "matches")
    base = {
        "kind": "matches",
        "schema_version": "2",
        "stage_key": KEY,
        "config": "{}",
        "pixel_convention": A.PIXEL_CONVENTION,
    }

    old = _write_raw(tmp_path / "old.parquet", good, **{**base, "schema_version": "0"})
    with pytest.raises(SchemaError) as exc:
        A.read_table(old, "matches")
    msg = str(exc.value)
    assert str(old) in msg and "schema_version 0" in msg and "version 2" in msg and "re-run the stage" in msg

    retyped = good.set_column(good.schema.get_field_index("score"), "score", pc_cast(good["score"], pa.float16()))
    wrong = _write_raw(tmp_path / "wrong.parquet", retyped, **base)
    with pytest.raises(SchemaError, match=r"wrong types \['score: halffloat.* != float'\]"):
        A.read_table(wrong, "matches")

    dropped = _write_raw(tmp_path / "dropped.parquet", good.drop_columns(["inlier"]), **base)
    with pytest.raises(SchemaError, match=r"missing columns \['inlier'\]"):
        A.read_table(dropped, "matches")

    kp_like = _write_raw(tmp_path / "kind.parquet", good, **{**base, "kind": "keypoints"})
    with pytest.raises(SchemaError, match="expected a 'matches' table, found kind 'keypoints'"):
        A.read_table(kp_like, "matches")

    no_meta = _write_raw(tmp_path / "nometa.parquet", good)
    with pytest.raises(SchemaError, match="found kind None"):
        A.read_table(no_meta, "matches")

    other_px = _write_raw(tmp_path / "px.parquet", good, **{**base, "pixel_convention": "corner-origin"})
    with pytest.raises(SchemaError, match="pixel_convention 'corner-origin'"):
        A.read_table(other_px, "matches")

    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    with pytest.raises(SchemaError, match="not a readable Parquet file"):
        A.read_table(junk, "matches")
    with pytest.raises(ArtifactError, match="does not exist"):
        A.read_table(tmp_path / "absent.parquet", "matches")


def pc_cast(arr: pa.ChunkedArray, typ: pa.DataType) -> pa.ChunkedArray:
    import pyarrow.compute as pc

    return pc.cast(arr, typ)


def test_pair_summary_matches_numpy(tmp_path: Path) -> None:
    raw = make_matches(2)
    summary = A.pair_summary(raw)
    assert summary.schema.equals(A.PAIR_SUMMARY_SCHEMA)
    pairs = list(zip(summary["image0"].to_pylist(), summary["image1"].to_pylist(), strict=True))
    assert pairs == sorted(pairs) == [("a", "b"), ("a", "c"), ("b", "c")]
    i0 = np.asarray(raw["image0"].to_pylist())
    i1 = np.asarray(raw["image1"].to_pylist())
    inl = raw["inlier"].to_numpy(zero_copy_only=False)
    score = raw["score"].to_numpy().astype(np.float32)
    for row, (a, b) in enumerate(pairs):
        m = (i0 == a) & (i1 == b)
        assert summary["n_matches"][row].as_py() == m.sum()
        assert summary["n_inliers"][row].as_py() == (m & inl).sum()
        assert summary["inlier_ratio"][row].as_py() == pytest.approx((m & inl).sum() / m.sum(), rel=1e-6)
        assert summary["score_mean"][row].as_py() == pytest.approx(float(score[m].mean()), rel=1e-5)
    path = A.write_table(tmp_path / "pairs.parquet", summary, kind="pair_summary", stage_key=KEY, config_json="{}")
    assert A.read_table(path, "pair_summary").equals(A.read_table(path, "pair_summary"))
    assert A.read_table_meta(path, "pair_summary").pixel_convention is None


def test_keypoints_and_metrics_tables(tmp_path: Path) -> None:
    kp = pa.table(
        {
            "scene": ["s"] * 3,
            "image": ["a", "a", "b"],
            "idx": [0, 1, 0],
            "x": [1.0, 2.0, 3.0],
            "y": [0.0, 0.5, 1.0],
            "scale_px": [np.nan, 2.0, 1.0],
            "orientation_rad": [np.nan] * 3,
            "score": [0.9, 0.8, 0.7],
        }
    )
    p = A.write_table(tmp_path / "kp.parquet", kp, kind="keypoints", stage_key=KEY, config_json="{}")
    got = A.read_table(p, "keypoints", filters=[("image", "==", "a")])
    assert got["idx"].to_pylist() == [0, 1]
    with pytest.raises(SchemaError, match="expected a 'metrics' table"):
        A.read_table(p, "metrics")
    metrics = pa.table(
        {
            "dataset": ["eth3d"] * 2,
            "scene": ["courtyard"] * 2,
            "method": ["vggt", "vggt+tta"],
            "mode": ["pose"] * 2,
            "metric": ["auc30"] * 2,
            "value": [0.61, 0.72],
        }
    )
    p = A.write_table(tmp_path / "metrics.parquet", metrics, kind="metrics", stage_key=KEY, config_json="{}")
    got = A.read_table(p, "metrics", filters=[("method", "==", "vggt+tta")])
    assert got["value"].to_pylist() == [0.72]
    assert json.loads(A.read_table_meta(p, "metrics").config_json) == {}
