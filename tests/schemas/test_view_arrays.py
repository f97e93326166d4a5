"""Zarr v3 per-view arrays: layout, validation on open, explicit completeness via the done mask."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr

from selfgeom.errors import ArtifactError, SchemaError
from selfgeom.schemas import artifacts as A

NAMES = ["v0.png", "v1.png", "v2.png", "v3.png"]
H, W = 6, 8
KEY = "cd" * 32


def view_data(i: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    depth = rng.uniform(1.0, 5.0, (H, W))
    depth[0, 0] = np.nan
    K = np.array([[10.0 + i, 0, (W - 1) / 2], [0, 10.0 + i, (H - 1) / 2], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [i, -i, 2 * i]
    return {"depth": depth, "conf": rng.random((H, W)), "K": K, "cam_from_world": pose}


def make(tmp_path: Path, n_done: int = len(NAMES), **kw: Any) -> A.ViewArrays:
    va = A.create_view_arrays(
        tmp_path / "pred.zarr",
        A.PREDICTIONS,
        len(NAMES),
        H,
        W,
        image_names=NAMES,
        stage_key=KEY,
        extra_attrs={"model": "vggt"},
        **kw,
    )
    for i in range(n_done):
        A.write_view(va, i, **view_data(i))
    return va


def chunk_file(root: Path, array: str, view: int, ndim: int) -> Path:
    """Zarr v3 default chunk key encoding with '/' separator: <array>/c/<view>/0/..."""
    return root / array / "c" / str(view) / Path(*(["0"] * (ndim - 1)))


def test_layout_on_disk(tmp_path: Path) -> None:
    make(tmp_path)
    g = zarr.open_group(tmp_path / "pred.zarr", mode="r")
    depth = g["depth"]
    assert depth.shape == (4, H, W) and depth.chunks == (1, H, W) and str(depth.dtype) == "float32"
    assert depth.metadata.dimension_names == ("view", "y", "x")
    assert np.isnan(depth.fill_value)
    (blosc,) = depth.compressors
    assert (blosc.cname.value, blosc.shuffle.value, blosc.clevel) == ("zstd", "shuffle", 5)
    assert g["K"].shape == (4, 3, 3) and g["cam_from_world"].chunks == (1, 4, 4)
    assert g["done"].shape == (4,) and g["done"].chunks == (1,)
    attrs = dict(g.attrs)
    assert attrs["schema_version"] == 1 and attrs["kind"] == "view_predictions"
    assert attrs["image_names"] == NAMES and attrs["stage_key"] == KEY
    assert attrs["units"]["depth"] == "scene" and attrs["units"]["K"] == "px"
    assert "z-depth" in attrs["convention"] and attrs["extra"] == {"model": "vggt"}
    assert chunk_file(tmp_path / "pred.zarr", "depth", 2, 3).is_file()


def test_values_round_trip(tmp_path: Path) -> None:
    make(tmp_path)
    va = A.open_view_arrays(tmp_path / "pred.zarr")
    assert va.is_complete() and va.missing() == [] and va.n_views == 4 and (va.height, va.width) == (H, W)
    for i, name in enumerate(NAMES):
        want = view_data(i)
        got = va.read_view(name)
        np.testing.assert_array_equal(got["depth"], want["depth"].astype(np.float32))
        np.testing.assert_array_equal(got["K"], want["K"])
        np.testing.assert_array_equal(va["cam_from_world"][i], want["cam_from_world"])
    assert va.index("v2.png") == 2
    with pytest.raises(ArtifactError):
        va.index("nope.png")
    with pytest.raises(ArtifactError):
        va.index(4)


def test_incomplete_group_is_refused_and_lists_missing_views(tmp_path: Path) -> None:
    make(tmp_path, n_done=2)
    with pytest.raises(ArtifactError, match=r"2 of 4 views are not written \('v2.png', 'v3.png'\)"):
        A.open_view_arrays(tmp_path / "pred.zarr")
    va = A.open_view_arrays(tmp_path / "pred.zarr", require_complete=False)
    assert va.missing() == ["v2.png", "v3.png"]
    np.testing.assert_array_equal(va.done_mask(), [True, True, False, False])
    with pytest.raises(ArtifactError, match="has not been written"):
        va.read_view(3)


def test_a_lost_chunk_reads_as_fill_but_completeness_catches_it(tmp_path: Path) -> None:
    make(tmp_path)
    root = tmp_path / "pred.zarr"
    # What a crash during view 1's write leaves: neither its data chunk nor its done flag.
    chunk_file(root, "depth", 1, 3).unlink()
    chunk_file(root, "done", 1, 1).unlink()
    raw = zarr.open_group(root, mode="r")
    assert np.isnan(raw["depth"][1]).all()  # silently the fill value
    with pytest.raises(ArtifactError, match=r"1 of 4 views are not written \('v1.png'\)"):
        A.open_view_arrays(root)


def test_float16_confidence_option(tmp_path: Path) -> None:
    make(tmp_path, dtypes={"conf": "float16"})
    va = A.open_view_arrays(tmp_path / "pred.zarr")
    assert va["conf"].dtype == np.float16
    np.testing.assert_allclose(va.read_view(0)["conf"], view_data(0)["conf"], atol=1e-3)
    with pytest.raises(SchemaError, match="not allowed"):
        make(tmp_path, dtypes={"depth": "float16"}, exists="overwrite")


def test_write_view_checks(tmp_path: Path) -> None:
    va = make(tmp_path, n_done=0)
    good = view_data(0)
    with pytest.raises(SchemaError, match=r"missing \['conf'\]"):
        A.write_view(va, 0, **{k: v for k, v in good.items() if k != "conf"})
    with pytest.raises(SchemaError, match=r"unexpected \['normals'\]"):
        A.write_view(va, 0, **good, normals=np.zeros((H, W)))
    with pytest.raises(SchemaError, match="shape"):
        A.write_view(va, 0, **{**good, "depth": np.zeros((W, H))})
    with pytest.raises(SchemaError, match="does not cast"):
        A.write_view(va, 0, **{**good, "depth": np.zeros((H, W), dtype=np.complex64)})
    with pytest.raises(ArtifactError):
        A.write_view(va, 7, **good)
    assert not va.done_mask().any()  # refused writes set nothing
    A.write_view(va, "v3.png", **good)
    np.testing.assert_array_equal(va.done_mask(), [False, False, False, True])

    imgs = A.create_view_arrays(tmp_path / "img.zarr", A.IMAGES, 1, H, W, image_names=["a"], stage_key=KEY)
    with pytest.raises(SchemaError, match="does not cast"):
        A.write_view(imgs, 0, image=np.zeros((H, W, 3), dtype=np.float32))
    A.write_view(imgs, 0, image=np.full((H, W, 3), 7, dtype=np.uint8))
    assert A.open_view_arrays(tmp_path / "img.zarr").read_view("a")["image"].sum() == 7 * H * W * 3


class _FailingGroup:
    """Delegates to a zarr group but makes writes into one array fail, like a crash mid-view."""

    def __init__(self, group: Any, fail_on: str) -> None:
        self._group, self._fail_on = group, fail_on

    def __getitem__(self, name: str) -> Any:
        arr = self._group[name]
        if name != self._fail_on:
            return arr

        class Boom:
            shape, dtype = arr.shape, arr.dtype

            def __setitem__(self, key: Any, value: Any) -> None:
                raise OSError("disk full")

        return Boom()


def test_rewrite_clears_done_first(tmp_path: Path) -> None:
    va = make(tmp_path)
    va.group = _FailingGroup(va.group, fail_on="K")
    with pytest.raises(OSError, match="disk full"):
        A.write_view(va, 2, **view_data(9))
    reopened = A.open_view_arrays(tmp_path / "pred.zarr", require_complete=False)
    assert reopened.missing() == ["v2.png"]  # the half-rewritten view is not taken as complete


def _edit_attrs(root: Path, **changes: Any) -> None:
    meta_path = root / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"].update(changes)
    meta_path.write_text(json.dumps(meta))


def test_open_validates_schema(tmp_path: Path) -> None:
    root = tmp_path / "pred.zarr"
    with pytest.raises(ArtifactError, match="do not exist"):
        A.open_view_arrays(root)
    make(tmp_path)
    with pytest.raises(SchemaError, match="expected view_images"):
        A.open_view_arrays(root, spec=A.IMAGES)

    _edit_attrs(root, schema_version=0)
    with pytest.raises(SchemaError, match="schema_version 0.*reads version 1.*re-run the stage"):
        A.open_view_arrays(root)
    _edit_attrs(root, schema_version=1, kind="mystery")
    with pytest.raises(SchemaError, match="kind 'mystery'"):
        A.open_view_arrays(root)
    _edit_attrs(root, kind="view_predictions")
    assert A.open_view_arrays(root).is_complete()

    g = zarr.open_group(root, mode="r+")
    g.create_array("K", shape=(4, 3, 3), chunks=(1, 3, 3), dtype="float32", overwrite=True)
    with pytest.raises(SchemaError, match="array 'K' has dtype float32"):
        A.open_view_arrays(root)
    g.create_array("K", shape=(4, 3, 3), chunks=(4, 3, 3), dtype="float64", overwrite=True)
    with pytest.raises(SchemaError, match="array 'K' has shape"):
        A.open_view_arrays(root)
    del g["K"]
    with pytest.raises(SchemaError, match=r"lacks arrays \['K'\]"):
        A.open_view_arrays(root)


def test_create_refuses_existing_and_checks_arguments(tmp_path: Path) -> None:
    make(tmp_path)
    with pytest.raises(ArtifactError, match="already exists"):
        make(tmp_path)
    fresh = make(tmp_path, n_done=0, exists="overwrite")
    assert not fresh.done_mask().any()
    with pytest.raises(SchemaError, match="distinct image_names"):
        A.create_view_arrays(tmp_path / "x.zarr", A.PREDICTIONS, 2, H, W, image_names=["a", "a"], stage_key=KEY)
    with pytest.raises(SchemaError, match="JSON-ready"):
        A.create_view_arrays(
            tmp_path / "y.zarr",
            A.PREDICTIONS,
            1,
            H,
            W,
            image_names=["a"],
            stage_key=KEY,
            extra_attrs={"bad": float("nan")},
        )


def test_resume_keeps_progress_only_for_identical_arguments(tmp_path: Path) -> None:
    make(tmp_path, n_done=2)
    root = tmp_path / "pred.zarr"
    args = {"image_names": NAMES, "stage_key": KEY, "extra_attrs": {"model": "vggt"}}
    va = A.create_view_arrays(root, A.PREDICTIONS, len(NAMES), H, W, exists="resume", **args)
    assert va.missing() == ["v2.png", "v3.png"]
    for i in (2, 3):
        A.write_view(va, i, **view_data(i))
    assert A.open_view_arrays(root).is_complete()
    # Another key (or size, names, dtypes) starts afresh.
    other = A.create_view_arrays(
        root, A.PREDICTIONS, len(NAMES), H, W, exists="resume", **{**args, "stage_key": "ef" * 32}
    )
    assert other.missing() == NAMES and other.stage_key == "ef" * 32
    # A group killed before its attrs were written is recreated.
    (root / "zarr.json").write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}))
    again = A.create_view_arrays(root, A.PREDICTIONS, len(NAMES), H, W, exists="resume", **args)
    assert again.missing() == NAMES
