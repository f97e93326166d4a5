"""Every on-disk artifact schema of selfgeom, versioned, with validating readers and atomic writers.

Tables (Parquet, zstd): ``matches``, ``keypoints``, ``metrics``, ``pair_summary``, ``filtered_matches``,
``filter_pairs``, ``adapt_history``. Each file's schema
metadata carries ``kind``, ``schema_version``, ``pixel_convention``, ``stage_key`` and ``config``
(the canonical JSON of the config that produced it). :func:`read_table` refuses a file whose
columns, types or version differ from the current :data:`TABLES` entry.

Dense per-view arrays (Zarr v3): one group per artifact, arrays ``(N, *tail)`` with one chunk per
view, blosc-zstd + byte shuffle, ``dimension_names``, and a ``done`` bool array ``(N,)`` (one chunk
per view, so writers of different views never rewrite the same file). A missing chunk reads back
as the fill value, so completeness is explicit: :func:`write_view` sets ``done[i]`` only after the
view's data, and :func:`open_view_arrays` refuses incomplete groups unless asked not to.

Pixel convention: ``x*``/``y*`` columns and ``K`` are centre-origin pixels (the centre of the
top-left pixel is (0, 0), OpenCV). Table coordinates are in pixels of the *original* image; ``K``
in view arrays is at the array resolution ``(height, width)``. Match pairs are stored once, in
canonical order ``image0 < image1`` (view names compared as strings, see :func:`pair_key`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from selfgeom.errors import ArtifactError, SchemaError

__all__ = [
    "CAM_FROM_WORLD",
    "CONF",
    "DEPTH",
    "FILTERED_MATCHES_SCHEMA",
    "FILTER_PAIRS_SCHEMA",
    "HISTORY_SCHEMA",
    "IMAGE",
    "IMAGES",
    "INTRINSICS",
    "KEYPOINTS_SCHEMA",
    "MATCHES_SCHEMA",
    "METRICS_SCHEMA",
    "PAIR_SUMMARY_SCHEMA",
    "PIXEL_CONVENTION",
    "PREDICTIONS",
    "TABLES",
    "VIEW_ARRAY_SPECS",
    "ArraySpec",
    "TableKind",
    "TableMeta",
    "TableSpec",
    "ViewArrays",
    "ViewArraysSpec",
    "atomic_write_bytes",
    "conform_table",
    "create_view_arrays",
    "fsync_dir",
    "fsync_file",
    "fsync_tree",
    "open_view_arrays",
    "pair_key",
    "pair_summary",
    "read_pair_matches",
    "read_table",
    "read_table_meta",
    "write_table",
    "write_view",
]

logger = logging.getLogger(__name__)

PIXEL_CONVENTION = "centre-origin"
"""Stored in metadata: pixel (0, 0) is the centre of the top-left pixel (OpenCV, not COLMAP)."""

_FIX = "Fix: re-run the stage that wrote it (delete its stage directory or run with overwrite)."

# --------------------------------------------------------------------------------------------
# Durable file writes
# --------------------------------------------------------------------------------------------


def fsync_file(path: Path) -> None:
    """Flush one file's data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Flush a directory's entries (renames, creations) to disk."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every file and directory below ``root`` (deepest first), then ``root`` itself."""
    for dirpath, _dirnames, filenames in os.walk(root, topdown=False):
        for name in filenames:
            fsync_file(Path(dirpath) / name)
        fsync_dir(Path(dirpath))


def _tmp_sibling(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:12]}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temporary sibling, fsync, ``os.replace``, fsync dir."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


# --------------------------------------------------------------------------------------------
# Parquet tables
# --------------------------------------------------------------------------------------------

TableKind = Literal[
    "matches", "keypoints", "metrics", "pair_summary", "filtered_matches", "filter_pairs", "adapt_history"
]

_SCENE = pa.dictionary(pa.int16(), pa.string())
_IMAGE = pa.dictionary(pa.int32(), pa.string())


def _f(name: str, typ: pa.DataType) -> pa.Field:
    return pa.field(name, typ, nullable=False)


MATCHES_SCHEMA = pa.schema(
    [
        _f("scene", _SCENE),
        _f("pair", pa.int32()),
        _f("image0", _IMAGE),
        _f("image1", _IMAGE),
        _f("idx0", pa.int32()),
        _f("idx1", pa.int32()),
        _f("x0", pa.float32()),
        _f("y0", pa.float32()),
        _f("x1", pa.float32()),
        _f("y1", pa.float32()),
        _f("score", pa.float32()),
        _f("inlier", pa.bool_()),
    ]
)
"""One row per tentative match. ``pair`` numbers the scene's view pairs (i<j in view order, as
matched); ``idx*`` index the keypoints of ``image*``; ``x*``/``y*`` are
centre-origin pixels of the original image; ``inlier`` is True until the filter stage decides."""

KEYPOINTS_SCHEMA = pa.schema(
    [
        _f("scene", _SCENE),
        _f("image", _IMAGE),
        _f("idx", pa.int32()),
        _f("x", pa.float32()),
        _f("y", pa.float32()),
        _f("scale_px", pa.float32()),
        _f("orientation_rad", pa.float32()),
        _f("score", pa.float32()),
    ]
)
"""One row per keypoint; ``idx`` is unique per image. ``scale_px``/``orientation_rad`` are NaN
for detectors that have none."""

METRICS_SCHEMA = pa.schema(
    [
        _f("dataset", pa.string()),
        _f("scene", pa.string()),
        _f("method", pa.string()),
        _f("mode", pa.string()),
        _f("metric", pa.string()),
        _f("value", pa.float64()),
    ]
)
"""Long format: one row per (dataset, scene, method, mode, metric); metric names carry units
(``auc30``, ``rra_deg``, ``fscore``, ``abs_rel``)."""

PAIR_SUMMARY_SCHEMA = pa.schema(
    [
        _f("scene", _SCENE),
        _f("image0", _IMAGE),
        _f("image1", _IMAGE),
        _f("n_matches", pa.int32()),
        _f("n_inliers", pa.int32()),
        _f("inlier_ratio", pa.float32()),
        _f("score_mean", pa.float32()),
    ]
)
"""One row per image pair of a matches table (see :func:`pair_summary`), sorted by pair."""

FILTERED_MATCHES_SCHEMA = pa.schema(
    [
        _f("scene", _SCENE),
        _f("pair", pa.int32()),
        _f("i", pa.int32()),
        _f("j", pa.int32()),
        _f("idx_i", pa.int32()),
        _f("idx_j", pa.int32()),
        _f("uv_i_x", pa.float32()),
        _f("uv_i_y", pa.float32()),
        _f("uv_j_x", pa.float32()),
        _f("uv_j_y", pa.float32()),
        _f("score", pa.float32()),
        _f("ec_px", pa.float32()),
        _f("mvc_px", pa.float32()),
        _f("verified", pa.bool_()),
        _f("after_ec", pa.bool_()),
        _f("after_mvc", pa.bool_()),
        _f("keep", pa.bool_()),
    ]
)
"""The filter stage's verdict on every match of the pairs the match stage found usable. ``pair``
is the matches table's pair index; ``i < j`` are view indices (scene order, as matched; not the
canonical name order of ``matches``), ``idx_*`` keypoint indices, ``uv_*`` centre-origin pixels of
the original image; ``ec_px`` (``sqrt`` Sampson) and ``mvc_px`` (``j`` reprojected into ``i``) are
residuals under the baseline (``inf`` where undefined); ``verified`` fits the pair's model-free
robust fundamental matrix (True everywhere with verification off), ``after_ec`` passed the EC
filter, ``after_mvc`` passed both, ``keep`` is verified, passed both and belongs to a usable pair."""

FILTER_PAIRS_SCHEMA = pa.schema(
    [
        _f("scene", _SCENE),
        _f("pair", pa.int32()),
        _f("i", pa.int32()),
        _f("j", pa.int32()),
        _f("image_i", _IMAGE),
        _f("image_j", _IMAGE),
        _f("n_raw", pa.int32()),
        _f("n_verified", pa.int32()),
        _f("n_after_ec", pa.int32()),
        _f("n_after_mvc", pa.int32()),
        _f("ec_threshold_px", pa.float32()),
        _f("mvc_threshold_px", pa.float32()),
        _f("usable", pa.bool_()),
        _f("reason", pa.string()),
    ]
)
"""One row per pair of a ``filtered_matches`` table: match counts before and after each filter,
the thresholds used (NaN for a filter that is off), whether the pair is usable for TTA and why
not (``reason`` empty when usable)."""


_F64 = pa.float64()
HISTORY_SCHEMA = pa.schema(
    [
        ("iteration", pa.int32()), ("lr", _F64), ("target_view", pa.int32()), ("views", pa.string()),
        ("n_matches", pa.int32()),
        ("loss_mvc", _F64), ("loss_ec", _F64), ("loss_pc", _F64), ("loss_eds", _F64), ("loss_bdc", _F64),
        ("raw_mvc_px", _F64), ("raw_ec_px", _F64),
        ("w_mvc", _F64), ("w_ec", _F64), ("w_pc", _F64), ("w_eds", _F64), ("w_bdc", _F64),
        ("delta_mvc", _F64), ("delta_ec", _F64), ("delta_bdc", _F64),
        ("grad_cos", _F64), ("grad_norm", _F64), ("metric", _F64), ("select_metric", _F64), ("is_best", pa.bool_()),
        ("skipped", pa.string()), ("time_s", _F64), ("terms", pa.string()),
    ]
)  # fmt: skip
"""The adapt stage's history (``adapt_history``): one row per TTA iteration, NaN for a term that is
off, every column nullable. ``terms``: JSON of a peer objective's own loss terms (null for
Self-Geometry)."""


@dataclasses.dataclass(frozen=True)
class TableSpec:
    """The current schema of one table kind."""

    kind: TableKind
    schema_version: int
    schema: pa.Schema
    pixel_convention: str | None


TABLES: Mapping[TableKind, TableSpec] = {
    "matches": TableSpec("matches", 2, MATCHES_SCHEMA, PIXEL_CONVENTION),
    "keypoints": TableSpec("keypoints", 1, KEYPOINTS_SCHEMA, PIXEL_CONVENTION),
    "metrics": TableSpec("metrics", 1, METRICS_SCHEMA, None),
    "pair_summary": TableSpec("pair_summary", 1, PAIR_SUMMARY_SCHEMA, None),
    "filtered_matches": TableSpec("filtered_matches", 2, FILTERED_MATCHES_SCHEMA, PIXEL_CONVENTION),
    "filter_pairs": TableSpec("filter_pairs", 2, FILTER_PAIRS_SCHEMA, None),
    "adapt_history": TableSpec("adapt_history", 2, HISTORY_SCHEMA, None),
}


@dataclasses.dataclass(frozen=True)
class TableMeta:
    """What a table file says about itself (from its Parquet footer)."""

    path: Path
    kind: TableKind
    schema_version: int
    stage_key: str
    config_json: str
    pixel_convention: str | None
    num_rows: int


def _spec(kind: str) -> TableSpec:
    if kind not in TABLES:
        raise SchemaError(f"unknown table kind {kind!r}; known kinds are {list(get_args(TableKind))}")
    return TABLES[kind]  # type: ignore[index]


def pair_key(name_a: str, name_b: str) -> tuple[str, str]:
    """The canonical ``(image0, image1)`` of an unordered pair: the two names sorted."""
    if name_a == name_b:
        raise SchemaError(f"a pair needs two different images, got {name_a!r} twice")
    return (name_a, name_b) if name_a < name_b else (name_b, name_a)


def _diff_schema(found: pa.Schema, expected: pa.Schema) -> str:
    names_found = found.names
    missing = [n for n in expected.names if n not in names_found]
    extra = [n for n in names_found if n not in expected.names]
    wrong = [
        f"{f.name}: {found.field(f.name).type}{'' if found.field(f.name).nullable == f.nullable else ' (nullability)'}"
        f" != {f.type}"
        for f in expected
        if f.name in names_found and not found.field(f.name).equals(f)
    ]
    parts = []
    if missing:
        parts.append(f"missing columns {missing}")
    if extra:
        parts.append(f"unexpected columns {extra}")
    if wrong:
        parts.append(f"wrong types {wrong}")
    if not parts and names_found != expected.names:
        parts.append(f"column order {names_found} != {expected.names}")
    return "; ".join(parts)


def conform_table(table: pa.Table, kind: TableKind) -> pa.Table:
    """``table`` with exactly the columns of ``kind``, cast to its types, checked for content rules.

    Columns are matched by name (order free); plain strings become dictionaries, float64 becomes
    float32 where the schema says so. Raises :class:`SchemaError` on missing/extra columns, nulls,
    failed casts, non-finite match coordinates, non-canonical or self pairs, negative indices.
    """
    spec = _spec(kind)
    names = set(table.column_names)
    missing = [n for n in spec.schema.names if n not in names]
    extra = sorted(names - set(spec.schema.names))
    if missing or extra:
        raise SchemaError(f"{kind} table: missing columns {missing}, unexpected columns {extra}")
    try:
        out = table.select(spec.schema.names).cast(spec.schema)
    except (pa.ArrowException, ValueError, TypeError) as exc:  # pyarrow raises ValueError for nulls
        raise SchemaError(f"{kind} table does not cast to its schema: {exc}") from exc
    paired = kind in ("matches", "pair_summary")
    if paired and len(out) and not pc.all(pc.less(out["image0"], out["image1"])).as_py():
        raise SchemaError(f"{kind} table: every row needs image0 < image1 (use pair_key); found other rows")
    if kind == "matches":
        for col in ("x0", "y0", "x1", "y1"):
            if len(out) and not pc.all(pc.is_finite(out[col])).as_py():
                raise SchemaError(f"matches table: column {col} has non-finite values")
        for col in ("idx0", "idx1"):
            if len(out) and pc.min(out[col]).as_py() < 0:
                raise SchemaError(f"matches table: column {col} has negative indices")
    if kind in ("filtered_matches", "filter_pairs") and len(out) and not pc.all(pc.less(out["i"], out["j"])).as_py():
        raise SchemaError(f"{kind} table: every row needs view indices i < j")
    if kind == "filtered_matches":
        for col in ("uv_i_x", "uv_i_y", "uv_j_x", "uv_j_y"):
            if len(out) and not pc.all(pc.is_finite(out[col])).as_py():
                raise SchemaError(f"filtered_matches table: column {col} has non-finite values")
    if kind == "keypoints" and len(out) and pc.min(out["idx"]).as_py() < 0:
        raise SchemaError("keypoints table: column idx has negative indices")
    return out


def write_table(path: str | Path, table: pa.Table, *, kind: TableKind, stage_key: str, config_json: str) -> Path:
    """Validate ``table`` (:func:`conform_table`) and write it atomically as zstd Parquet.

    ``config_json`` is the JSON of the producing config; it is stored canonicalised.
    """
    from selfgeom.schemas.config import canonical_json

    path = Path(path)
    spec = _spec(kind)
    if not isinstance(stage_key, str) or not stage_key:
        raise SchemaError(f"write_table({path}): stage_key must be a non-empty string")
    try:
        config = canonical_json(json.loads(config_json))
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"write_table({path}): config_json is not valid JSON: {exc}") from exc
    out = conform_table(table, kind)
    meta = {
        "kind": kind,
        "schema_version": str(spec.schema_version),
        "stage_key": stage_key,
        "config": config,
    }
    if spec.pixel_convention is not None:
        meta["pixel_convention"] = spec.pixel_convention
    out = out.replace_schema_metadata(meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path)
    try:
        pq.write_table(out, tmp, compression="zstd", row_group_size=64_000)
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def read_table_meta(path: str | Path, kind: TableKind) -> TableMeta:
    """Validate the footer of a table file against the current schema of ``kind``; no data read."""
    path = Path(path)
    spec = _spec(kind)
    if not path.is_file():
        raise ArtifactError(f"{kind} table {path} does not exist. {_FIX}")
    try:
        with pq.ParquetFile(path) as pf:
            schema, num_rows = pf.schema_arrow, pf.metadata.num_rows
    except (pa.ArrowException, OSError) as exc:
        raise SchemaError(f"{path} is not a readable Parquet file ({exc}). {_FIX}") from exc
    meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    found_kind = meta.get("kind")
    if found_kind != kind:
        raise SchemaError(f"{path}: expected a {kind!r} table, found kind {found_kind!r}. {_FIX}")
    found_version = meta.get("schema_version")
    if found_version != str(spec.schema_version):
        raise SchemaError(
            f"{path}: {kind} table has schema_version {found_version}, this selfgeom reads "
            f"version {spec.schema_version}. {_FIX}"
        )
    if not schema.remove_metadata().equals(spec.schema):
        raise SchemaError(
            f"{path}: {kind} table schema differs from version {spec.schema_version}: "
            f"{_diff_schema(schema, spec.schema)}. {_FIX}"
        )
    if meta.get("pixel_convention") != spec.pixel_convention:
        raise SchemaError(
            f"{path}: pixel_convention {meta.get('pixel_convention')!r}, expected {spec.pixel_convention!r}. {_FIX}"
        )
    if "stage_key" not in meta or "config" not in meta:
        raise SchemaError(f"{path}: metadata lacks stage_key/config. {_FIX}")
    return TableMeta(
        path=path,
        kind=kind,
        schema_version=spec.schema_version,
        stage_key=meta["stage_key"],
        config_json=meta["config"],
        pixel_convention=spec.pixel_convention,
        num_rows=num_rows,
    )


def read_table(
    path: str | Path,
    kind: TableKind,
    columns: Sequence[str] | None = None,
    filters: Any = None,
) -> pa.Table:
    """Read a validated table; ``columns`` and ``filters`` are those of ``pyarrow.parquet.read_table``.

    Example, the inliers of one pair: ``filters=[("image0", "==", a), ("image1", "==", b),
    ("inlier", "==", True)]`` (row groups are skipped by their statistics).
    """
    meta = read_table_meta(path, kind)
    if columns is not None:
        unknown = [c for c in columns if c not in TABLES[kind].schema.names]
        if unknown:
            raise SchemaError(
                f"{meta.path}: no columns {unknown} in a {kind} table; columns are {TABLES[kind].schema.names}"
            )
    try:
        return pq.read_table(meta.path, columns=None if columns is None else list(columns), filters=filters)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError, TypeError, ValueError) as exc:
        raise SchemaError(f"{meta.path}: invalid read of {kind} table (filters={filters!r}): {exc}") from exc


def read_pair_matches(
    path: str | Path,
    image0: str,
    image1: str,
    *,
    columns: Sequence[str] | None = None,
    inliers_only: bool = False,
) -> pa.Table:
    """The matches of one pair, which must be given in canonical order (see :func:`pair_key`)."""
    if pair_key(image0, image1) != (image0, image1):
        raise SchemaError(f"pair ({image0!r}, {image1!r}) is not in canonical order; use pair_key()")
    filters: list[tuple[str, str, Any]] = [("image0", "==", image0), ("image1", "==", image1)]
    if inliers_only:
        filters.append(("inlier", "==", True))
    return read_table(path, "matches", columns=columns, filters=filters)


def pair_summary(matches: pa.Table) -> pa.Table:
    """Per-pair counts of a matches table (rows sorted by ``(scene, image0, image1)``)."""
    matches = conform_table(matches, "matches")
    keys = ["scene", "image0", "image1"]
    g = matches.group_by(keys).aggregate([("inlier", "count"), ("inlier", "sum"), ("score", "mean")])
    n = pc.cast(g["inlier_count"], pa.int32())
    k = pc.cast(g["inlier_sum"], pa.int32())
    out = pa.table(
        {
            **{c: g[c] for c in keys},
            "n_matches": n,
            "n_inliers": k,
            "inlier_ratio": pc.cast(pc.divide(pc.cast(k, pa.float64()), pc.cast(n, pa.float64())), pa.float32()),
            "score_mean": pc.cast(g["score_mean"], pa.float32()),
        }
    )
    order = pc.sort_indices(
        pa.table({c: pc.cast(out[c], pa.string()) for c in keys}), sort_keys=[(c, "ascending") for c in keys]
    )
    return conform_table(out.take(order), "pair_summary")


# --------------------------------------------------------------------------------------------
# Zarr v3 dense per-view arrays
# --------------------------------------------------------------------------------------------

_DONE = "done"
_TAIL_HW = ("H", "W")


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """One per-view array: shape ``(N, *tail)`` where ``"H"``/``"W"`` in ``tail`` are the group's size.

    ``dtypes`` are the allowed dtypes, the first is the default.
    """

    name: str
    dtypes: tuple[str, ...]
    tail: tuple[int | str, ...]
    dims: tuple[str, ...]
    fill_value: float | int
    units: str

    def __post_init__(self) -> None:
        if self.name == _DONE or not self.name.isidentifier():
            raise SchemaError(f"invalid view array name {self.name!r}")
        if len(self.dims) != len(self.tail) + 1 or self.dims[0] != "view":
            raise SchemaError(f"array {self.name!r}: dims {self.dims} must be ('view', one per tail axis)")

    def shape(self, n_views: int, height: int, width: int) -> tuple[int, ...]:
        sizes = {"H": height, "W": width}
        return (n_views, *(sizes[t] if isinstance(t, str) else t for t in self.tail))


@dataclasses.dataclass(frozen=True)
class ViewArraysSpec:
    """The arrays of one kind of per-view Zarr group."""

    kind: str
    schema_version: int
    arrays: tuple[ArraySpec, ...]
    convention: str

    def array(self, name: str) -> ArraySpec:
        for a in self.arrays:
            if a.name == name:
                return a
        raise SchemaError(f"{self.kind}: no array {name!r}; arrays are {[a.name for a in self.arrays]}")


DEPTH = ArraySpec(
    name="depth", dtypes=("float32",), tail=_TAIL_HW, dims=("view", "y", "x"), fill_value=math.nan, units="scene"
)
"""z-depth along the camera's +z axis, NaN where invalid, in scene units (metres for metric data)."""
CONF = ArraySpec(
    name="conf", dtypes=("float32", "float16"), tail=_TAIL_HW, dims=("view", "y", "x"), fill_value=0.0, units="1"
)
"""Per-pixel confidence of a model (larger is more confident); float16 halves the size."""
IMAGE = ArraySpec(
    name="image", dtypes=("uint8",), tail=(*_TAIL_HW, 3), dims=("view", "y", "x", "rgb"), fill_value=0, units="rgb8"
)
INTRINSICS = ArraySpec(
    name="K", dtypes=("float64",), tail=(3, 3), dims=("view", "row", "col"), fill_value=math.nan, units="px"
)
"""Pinhole intrinsics at the array resolution, centre-origin pixels."""
CAM_FROM_WORLD = ArraySpec(
    name="cam_from_world",
    dtypes=("float64",),
    tail=(4, 4),
    dims=("view", "row", "col"),
    fill_value=math.nan,
    units="scene",
)
"""4x4 world-to-camera transform, OpenCV axes (x right, y down, z forward); translation in scene units."""

_CAMERA_CONVENTION = (
    "depth: z-depth, OpenCV camera (x right, y down, z forward); K: centre-origin pixels at the array "
    "resolution (pixel (0,0) is the centre of the top-left pixel); cam_from_world: 4x4 world-to-camera"
)

PREDICTIONS = ViewArraysSpec(
    kind="view_predictions",
    schema_version=1,
    arrays=(DEPTH, CONF, INTRINSICS, CAM_FROM_WORLD),
    convention=_CAMERA_CONVENTION,
)
"""A model's per-view output on a scene (baseline or adapted)."""
IMAGES = ViewArraysSpec(
    kind="view_images",
    schema_version=1,
    arrays=(IMAGE,),
    convention="RGB, uint8, row-major (y, x), resized to the array resolution",
)
"""The input views as the model saw them (after resizing/cropping)."""

VIEW_ARRAY_SPECS: Mapping[str, ViewArraysSpec] = {s.kind: s for s in (PREDICTIONS, IMAGES)}

_COMPRESSOR_ARGS = {"cname": "zstd", "clevel": 5, "shuffle": "shuffle"}


class ViewArrays:
    """An opened per-view Zarr group. Index views by position or by name (``image_names``)."""

    def __init__(self, path: Path, group: Any, spec: ViewArraysSpec) -> None:
        self.path = path
        self.group = group
        self.spec = spec
        attrs = dict(group.attrs)
        self.attrs: dict[str, Any] = attrs
        self.image_names: tuple[str, ...] = tuple(attrs["image_names"])
        self.height: int = int(attrs["height"])
        self.width: int = int(attrs["width"])
        self.stage_key: str = str(attrs["stage_key"])
        self.extra: dict[str, Any] = dict(attrs.get("extra", {}))

    @property
    def n_views(self) -> int:
        return len(self.image_names)

    def __getitem__(self, name: str) -> Any:
        """The zarr array ``name`` (read it with slicing: ``va["depth"][i]``)."""
        self.spec.array(name)
        return self.group[name]

    def index(self, view: int | str) -> int:
        """Position of a view given by position or name."""
        if isinstance(view, str):
            try:
                return self.image_names.index(view)
            except ValueError:
                raise ArtifactError(f"{self.path}: no view named {view!r}") from None
        if isinstance(view, bool) or not isinstance(view, (int, np.integer)) or not 0 <= view < self.n_views:
            raise ArtifactError(f"{self.path}: view index {view!r} out of range [0, {self.n_views})")
        return int(view)

    def done_mask(self) -> np.ndarray:
        """``(N,)`` bool: which views have been written completely."""
        return np.asarray(self.group[_DONE][:], dtype=bool)

    def missing(self) -> list[str]:
        """Names of the views not yet written completely, in scene order."""
        done = self.done_mask()
        return [n for n, d in zip(self.image_names, done, strict=True) if not d]

    def is_complete(self) -> bool:
        return bool(self.done_mask().all())

    def read_view(self, view: int | str) -> dict[str, np.ndarray]:
        """All arrays of one completed view."""
        i = self.index(view)
        if not bool(self.group[_DONE][i]):
            raise ArtifactError(f"{self.path}: view {self.image_names[i]!r} has not been written")
        return {a.name: np.asarray(self.group[a.name][i]) for a in self.spec.arrays}


def _resolve_dtypes(spec: ViewArraysSpec, dtypes: Mapping[str, str] | None) -> dict[str, str]:
    chosen = {a.name: a.dtypes[0] for a in spec.arrays}
    for name, dt in (dtypes or {}).items():
        allowed = spec.array(name).dtypes
        if dt not in allowed:
            raise SchemaError(f"{spec.kind}.{name}: dtype {dt!r} not allowed; choose from {list(allowed)}")
        chosen[name] = dt
    return chosen


def _json_ready(extra: Mapping[str, Any] | None) -> dict[str, Any]:
    try:
        return json.loads(json.dumps(dict(extra or {}), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"extra_attrs must be JSON-ready (no NaN): {exc}") from exc


def create_view_arrays(
    group_path: str | Path,
    spec: ViewArraysSpec,
    n_views: int,
    height: int,
    width: int,
    *,
    image_names: Sequence[str],
    stage_key: str,
    dtypes: Mapping[str, str] | None = None,
    extra_attrs: Mapping[str, Any] | None = None,
    exists: Literal["error", "overwrite", "resume"] = "error",
) -> ViewArrays:
    """Create an empty per-view group (all views not done) and return it opened for writing.

    ``extra_attrs`` (JSON-ready) is stored under ``attrs["extra"]``; ``dtypes`` picks among each
    array's allowed dtypes (e.g. ``{"conf": "float16"}``). ``exists`` says what happens to a group
    already at ``group_path``: an error, replaced (``"overwrite"``), or, with ``"resume"``, opened
    for more writes if it was created with exactly these arguments and replaced otherwise
    (unreadable or different); resume by skipping its ``done_mask()`` views.
    """
    import zarr

    path = Path(group_path)
    names = [str(n) for n in image_names]
    if len(names) != n_views or len(set(names)) != n_views:
        raise SchemaError(f"{path}: need {n_views} distinct image_names, got {len(names)} ({len(set(names))} distinct)")
    if n_views <= 0 or height <= 0 or width <= 0:
        raise SchemaError(f"{path}: non-positive size n_views={n_views}, height={height}, width={width}")
    chosen = _resolve_dtypes(spec, dtypes)
    extra = _json_ready(extra_attrs)
    if exists == "resume" and (path / "zarr.json").is_file():
        try:
            va = open_view_arrays(path, require_complete=False, spec=spec, mode="r+")
        except (ArtifactError, SchemaError) as exc:
            logger.info("not resuming %s: %s", path, exc)
        else:
            created = (list(va.image_names), va.n_views, va.height, va.width, va.stage_key, va.attrs.get("dtypes"))
            if created == (names, n_views, height, width, stage_key, chosen) and va.extra == extra:
                return va
            logger.info("not resuming %s: it was created with other arguments", path)
    elif exists == "error" and path.exists():
        raise ArtifactError(f"{path} already exists; pass exists='overwrite' to replace it")
    group = zarr.open_group(path, mode="w")
    compressor = zarr.codecs.BloscCodec(**_COMPRESSOR_ARGS)
    chunk_keys = {"name": "default", "separator": "/"}
    for a in spec.arrays:
        shape = a.shape(n_views, height, width)
        group.create_array(
            a.name,
            shape=shape,
            chunks=(1, *shape[1:]),
            dtype=chosen[a.name],
            fill_value=a.fill_value,
            compressors=compressor,
            chunk_key_encoding=chunk_keys,
            dimension_names=a.dims,
        )
    group.create_array(
        _DONE,
        shape=(n_views,),
        chunks=(1,),
        dtype="bool",
        fill_value=False,
        chunk_key_encoding=chunk_keys,
        dimension_names=("view",),
    )
    group.attrs.update(
        {
            "kind": spec.kind,
            "schema_version": spec.schema_version,
            "image_names": names,
            "height": int(height),
            "width": int(width),
            "units": {a.name: a.units for a in spec.arrays},
            "dtypes": chosen,
            "convention": spec.convention,
            "stage_key": stage_key,
            "extra": extra,
        }
    )
    return ViewArrays(path, group, spec)


def _validate_group(path: Path, group: Any, spec: ViewArraysSpec) -> None:
    attrs = dict(group.attrs)
    n = len(attrs["image_names"])
    h, w = int(attrs["height"]), int(attrs["width"])
    stored_dtypes = attrs.get("dtypes", {})
    present = set(group.array_keys())
    missing = [a.name for a in spec.arrays if a.name not in present] + ([] if _DONE in present else [_DONE])
    if missing:
        raise SchemaError(f"{path}: {spec.kind} group lacks arrays {missing}. {_FIX}")
    for a in spec.arrays:
        arr = group[a.name]
        expected_shape = a.shape(n, h, w)
        dtype = str(arr.dtype)
        if dtype not in a.dtypes or stored_dtypes.get(a.name) != dtype:
            raise SchemaError(f"{path}: array {a.name!r} has dtype {dtype}, expected one of {list(a.dtypes)}. {_FIX}")
        if tuple(arr.shape) != expected_shape or tuple(arr.chunks) != (1, *expected_shape[1:]):
            raise SchemaError(
                f"{path}: array {a.name!r} has shape {arr.shape} / chunks {arr.chunks}, expected {expected_shape} "
                f"/ {(1, *expected_shape[1:])}. {_FIX}"
            )
    done = group[_DONE]
    if tuple(done.shape) != (n,) or str(done.dtype) != "bool":
        raise SchemaError(f"{path}: 'done' has shape {done.shape} dtype {done.dtype}, expected ({n},) bool. {_FIX}")


def open_view_arrays(
    path: str | Path,
    require_complete: bool = True,
    *,
    spec: ViewArraysSpec | None = None,
    mode: Literal["r", "r+"] = "r",
) -> ViewArrays:
    """Open and validate a per-view group.

    The kind and ``schema_version`` in its attrs must match ``spec`` (default: the registered spec
    of the stored kind); arrays, dtypes, shapes and chunks are checked. With ``require_complete``
    an :class:`ArtifactError` lists the views whose ``done`` flag is not set. ``mode="r+"`` opens
    for resuming writes.
    """
    import zarr

    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise ArtifactError(f"view arrays {path} do not exist. {_FIX}")
    try:
        group = zarr.open_group(path, mode=mode)
    except (OSError, ValueError, TypeError) as exc:
        raise SchemaError(f"{path} is not a readable Zarr v3 group ({exc}). {_FIX}") from exc
    attrs = dict(group.attrs)
    kind = attrs.get("kind")
    expected = spec if spec is not None else VIEW_ARRAY_SPECS.get(str(kind))
    if expected is None or kind != expected.kind:
        want = expected.kind if expected is not None else f"one of {sorted(VIEW_ARRAY_SPECS)}"
        raise SchemaError(f"{path}: view arrays of kind {kind!r}, expected {want}. {_FIX}")
    if attrs.get("schema_version") != expected.schema_version:
        raise SchemaError(
            f"{path}: {kind} has schema_version {attrs.get('schema_version')}, this selfgeom reads "
            f"version {expected.schema_version}. {_FIX}"
        )
    for key in ("image_names", "height", "width", "stage_key"):
        if key not in attrs:
            raise SchemaError(f"{path}: attrs lack {key!r}. {_FIX}")
    _validate_group(path, group, expected)
    va = ViewArrays(path, group, expected)
    if require_complete:
        missing = va.missing()
        if missing:
            shown = ", ".join(repr(m) for m in missing[:20]) + (
                f" and {len(missing) - 20} more" if len(missing) > 20 else ""
            )
            raise ArtifactError(
                f"{path}: {len(missing)} of {va.n_views} views are not written ({shown}); the stage that "
                "writes them was interrupted. Fix: re-run it (it resumes or recomputes)."
            )
    return va


def write_view(group: ViewArrays, i: int | str, **arrays: Any) -> None:
    """Write every array of view ``i`` (position or name), then set ``done[i]``.

    Each value must have the per-view shape ``tail`` of its spec and a dtype that casts to the
    stored one within its kind (float64 -> float32 is fine, float -> uint8 is not). Rewriting a
    done view clears its flag first, so an interrupted rewrite is never mistaken for complete.
    """
    idx = group.index(i)
    names = {a.name for a in group.spec.arrays}
    if set(arrays) != names:
        raise SchemaError(
            f"{group.path}: write_view needs exactly the arrays {sorted(names)}; "
            f"missing {sorted(names - set(arrays))}, unexpected {sorted(set(arrays) - names)}"
        )
    prepared: dict[str, np.ndarray] = {}
    for a in group.spec.arrays:
        target = group.group[a.name]
        value = np.asarray(arrays[a.name])
        expected = tuple(target.shape[1:])
        if value.shape != expected:
            raise SchemaError(f"{group.path}: {a.name} of view {idx} has shape {value.shape}, expected {expected}")
        try:
            prepared[a.name] = value.astype(target.dtype, casting="same_kind", copy=False)
        except TypeError as exc:
            raise SchemaError(f"{group.path}: {a.name} dtype {value.dtype} does not cast to {target.dtype}") from exc
    done = group.group[_DONE]
    if bool(done[idx]):
        done[idx] = False
    for name, value in prepared.items():
        group.group[name][idx] = value
    done[idx] = True
