"""SceneManifest round trips and scene-id sanitising."""

from __future__ import annotations

import json
import unicodedata
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import BadInputError, SchemaError
from selfgeom.schemas.manifest import (
    MAX_SCENE_ID_BYTES,
    SceneGT,
    SceneManifest,
    ViewGT,
    ViewRecord,
    sanitize_scene_id,
)


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        ("eth3d/courtyard", "eth3d-courtyard"),
        ("../x", "x"),
        ("a\\b", "a-b"),
        ("  ..hidden", "hidden"),
        ("a/../b", "a-b"),
        ("a..b", "a.b"),
        ("a b?c", "a_b_c"),
        ("_cache", "cache"),
        ("e\u0301cole", "\u00e9cole"),  # NFD input gives the NFC id
        ("हिन्दी", "हिन्दी"),  # vowel signs (combining marks) are kept
        ("fountain-P11", "fountain-P11"),
    ],
)
def test_sanitize_examples(raw: str, expected: str) -> None:
    assert sanitize_scene_id(raw) == expected


@pytest.mark.parametrize("raw", ["", "   ", "///", "..", "../..", "._-", "???"])
def test_sanitize_rejects_empty(raw: str) -> None:
    with pytest.raises(BadInputError, match="empty after sanitising"):
        sanitize_scene_id(raw)


def test_distinct_scripts_do_not_collapse() -> None:
    # Before keeping combining marks, both became "क".
    assert sanitize_scene_id("कि") != sanitize_scene_id("कु")


def test_long_ids_are_cut_with_a_hash_suffix() -> None:
    a, b = "x" * 300 + "a", "x" * 300 + "b"
    sa, sb = sanitize_scene_id(a), sanitize_scene_id(b)
    assert sa != sb
    assert len(sa.encode()) <= MAX_SCENE_ID_BYTES and sanitize_scene_id(sa) == sa
    long_unicode = sanitize_scene_id("é" * 200)
    assert len(long_unicode.encode()) <= MAX_SCENE_ID_BYTES


@settings(max_examples=100, deadline=None)
@given(st.text(max_size=300))
def test_sanitize_properties(raw: str) -> None:
    try:
        sid = sanitize_scene_id(raw)
    except BadInputError:
        return
    assert sid
    assert "/" not in sid and "\\" not in sid and "\x00" not in sid
    assert ".." not in sid
    assert not sid.startswith((".", "_", "-")) and not sid.endswith((".", "_", "-"))
    assert sid == unicodedata.normalize("NFC", sid)
    assert len(sid.encode("utf-8")) <= MAX_SCENE_ID_BYTES
    assert sanitize_scene_id(sid) == sid  # idempotent
    assert not any(ch.isspace() for ch in sid)


def _manifest(**overrides: object) -> SceneManifest:
    pose = ((1.0, 0.0, 0.0, 0.1), (0.0, 1.0, 0.0, 0.2), (0.0, 0.0, 1.0, 0.3), (0.0, 0.0, 0.0, 1.0))
    K = ((500.0, 0.0, 319.5), (0.0, 500.0, 239.5), (0.0, 0.0, 1.0))
    views = (
        ViewRecord(
            name="a.png",
            image_path="images/a.png",
            width=640,
            height=480,
            gt=ViewGT(K=K, cam_from_world=pose, depth_path="depth/a.npy", depth_scale=0.001),
        ),
        ViewRecord(name="b.png", image_path="/abs/b.png", width=640, height=480),
    )
    fields: dict = {
        "scene_id": "eth3d-courtyard",
        "root": "/data/eth3d/courtyard",
        "views": views,
        "gt": SceneGT(geometry_path="scan.ply", geometry_kind="points", eval_preset="eth3d"),
        "dataset": "eth3d",
        "provenance": {"source": "ETH3D", "images": 2, "nested": {"ü": [1, 2]}},
    }
    fields.update(overrides)
    return SceneManifest(**fields)


def test_round_trip_through_json_and_disk(tmp_path: Path) -> None:
    m = _manifest()
    assert SceneManifest.from_json(m.to_json()) == m
    path = tmp_path / "manifest.json"
    m.save(path)
    assert SceneManifest.load(path) == m
    assert path.read_text(encoding="utf-8") == m.to_json()
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"]  # no temporary leftovers
    assert m.view_names == ("a.png", "b.png")
    assert m.has_gt_poses is False
    assert m.resolve("images/a.png") == Path("/data/eth3d/courtyard/images/a.png")
    assert m.resolve("/abs/b.png") == Path("/abs/b.png")


@settings(max_examples=50, deadline=None)
@given(
    names=st.lists(st.text(min_size=1, max_size=12), min_size=1, max_size=5, unique=True),
    sizes=st.tuples(st.integers(1, 10_000), st.integers(1, 10_000)),
    f=st.floats(1.0, 1e4),
    t=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
    scale=st.floats(1e-6, 1e3),
)
def test_round_trip_property(names: list[str], sizes: tuple[int, int], f: float, t: list[float], scale: float) -> None:
    pose = ((1.0, 0.0, 0.0, t[0]), (0.0, 1.0, 0.0, t[1]), (0.0, 0.0, 1.0, t[2]))
    views = tuple(
        ViewRecord(
            name=n,
            image_path=f"img/{i}.png",
            width=sizes[0],
            height=sizes[1],
            gt=ViewGT(K=((f, 0, 1), (0, f, 2), (0, 0, 1)), cam_from_world=pose, depth_scale=scale),
        )
        for i, n in enumerate(names)
    )
    m = SceneManifest(scene_id="s", root="r", views=views)
    again = SceneManifest.from_json(m.to_json())
    assert again == m and again.to_json() == m.to_json()
    assert again.has_gt_poses and again.views[0].gt.cam_from_world[3] == (0.0, 0.0, 0.0, 1.0)


def test_invalid_manifests() -> None:
    with pytest.raises(SchemaError, match="not sanitised"):
        _manifest(scene_id="eth3d/courtyard")
    dup = ViewRecord(name="a.png", image_path="x", width=1, height=1)
    with pytest.raises(BadInputError, match="duplicate view names"):
        _manifest(views=(dup, dup))
    with pytest.raises(SchemaError, match="schema_version"):
        _manifest(schema_version=0)
    with pytest.raises(SchemaError, match="non-positive"):
        ViewRecord(name="a", image_path="x", width=0, height=1)
    with pytest.raises(SchemaError, match="must be ints"):
        ViewRecord(name="a", image_path="x", width=True, height=1)
    with pytest.raises(SchemaError, match="non-empty"):
        ViewRecord(name="", image_path="x", width=1, height=1)
    with pytest.raises(SchemaError, match="3x3"):
        ViewGT(K=((1.0, 0.0), (0.0, 1.0)))
    with pytest.raises(SchemaError, match="non-finite"):
        ViewGT(K=((float("nan"), 0, 0), (0, 1, 0), (0, 0, 1)))
    with pytest.raises(SchemaError, match="last row"):
        ViewGT(cam_from_world=((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 1, 1)))
    with pytest.raises(SchemaError, match="depth_scale"):
        ViewGT(depth_scale=0.0)


def test_malformed_json_gives_schema_errors(tmp_path: Path) -> None:
    good = json.loads(_manifest().to_json())
    with pytest.raises(SchemaError, match="schema_version 0"):
        SceneManifest.from_dict({**good, "schema_version": 0})
    with pytest.raises(SchemaError, match="malformed"):
        SceneManifest.from_dict({k: v for k, v in good.items() if k != "views"})
    with pytest.raises(SchemaError, match="malformed"):
        SceneManifest.from_dict({**good, "surprise": 1})
    bad_view = {**good["views"][0], "width": "wide"}
    with pytest.raises(SchemaError):
        SceneManifest.from_dict({**good, "views": [bad_view]})
    broken = tmp_path / "m.json"
    broken.write_text("{", encoding="utf-8")
    with pytest.raises(SchemaError, match="not valid JSON"):
        SceneManifest.load(broken)
    with pytest.raises(BadInputError, match="cannot read manifest"):
        SceneManifest.load(tmp_path / "absent.json")


def test_relative_root_is_resolved_against_the_manifest_folder(tmp_path: Path) -> None:
    folder = tmp_path / "moved" / "scene"
    folder.mkdir(parents=True)
    _manifest(root=".").save(folder / "manifest.json")
    loaded = SceneManifest.load(folder / "manifest.json")
    assert Path(loaded.root) == folder.resolve()
    assert loaded.resolve("img/a.png") == folder.resolve() / "img" / "a.png"
    absolute = tmp_path / "elsewhere"
    _manifest(root=str(absolute)).save(folder / "abs.json")
    assert Path(SceneManifest.load(folder / "abs.json").root) == absolute
