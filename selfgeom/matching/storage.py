"""Persist a scene's matches: Parquet tables from :mod:`selfgeom.schemas.artifacts` plus a status file.

Layout of a scene directory:

- ``matches.parquet`` (``matches`` table): one row per match, the pair in canonical name order
  ``image0 < image1`` (:func:`~selfgeom.schemas.artifacts.pair_key`), so a pair ``(i, j)`` whose
  names sort the other way is stored swapped; ``idx*`` index ``keypoints.parquet``;
- ``keypoints.parquet`` (``keypoints`` table): every keypoint of every view;
- ``match_status.json``: view order, image sizes and status of every view, the status, reason
  and match count of every matched pair (pairs without matches have no rows above), and how the
  pairs and the backend were chosen (``selection``).

Pixel convention: centre-origin pixels of the original image (pixel (0, 0) is the centre of the
top-left pixel), as the tables' ``pixel_convention`` metadata says.

Reading one pair is a filtered Parquet read (row groups skipped by statistics), not a full load.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pyarrow as pa

from selfgeom.errors import ArtifactError, SchemaError
from selfgeom.matching.base import MatcherConfig, PairMatches, SceneMatches
from selfgeom.schemas.artifacts import (
    atomic_write_bytes,
    pair_key,
    read_pair_matches,
    read_table,
    read_table_meta,
    write_table,
)
from selfgeom.schemas.config import canonical_json

logger = logging.getLogger(__name__)

__all__ = [
    "KEYPOINTS_FILE",
    "MATCHES_FILE",
    "STATUS_FILE",
    "read_pair",
    "read_scene_matches",
    "write_scene_matches",
]

MATCHES_FILE = "matches.parquet"
KEYPOINTS_FILE = "keypoints.parquet"
STATUS_FILE = "match_status.json"
_STATUS_VERSION = 1


def _dict_column(values: list[str] | np.ndarray, codes: np.ndarray, index_type: pa.DataType) -> pa.DictionaryArray:
    return pa.DictionaryArray.from_arrays(pa.array(codes, type=index_type), pa.array(list(values), type=pa.string()))


def write_scene_matches(
    out_dir: str | Path,
    matches: SceneMatches,
    *,
    stage_key: str,
    inliers: Mapping[tuple[int, int], np.ndarray] | None = None,
) -> Path:
    """Write the three files of :mod:`this module <selfgeom.matching.storage>` into ``out_dir``.

    Args:
        out_dir: the scene's match directory (created).
        matches: the scene's matches.
        stage_key: cache key of the producing stage (stored in every file).
        inliers: optional ``(M,)`` bool per pair ``(i, j)``; default all True.

    Returns:
        ``out_dir``.
    """
    out = Path(out_dir)
    names = list(matches.view_names)
    config_json = matches.config.to_json()

    kp_cols: dict[str, list[np.ndarray]] = {
        k: [] for k in ("image", "idx", "x", "y", "scale_px", "orientation_rad", "score")
    }
    for v, xy in enumerate(matches.keypoints_px):
        n = xy.shape[0]
        kp_cols["image"].append(np.full(n, v, np.int32))
        kp_cols["idx"].append(np.arange(n, dtype=np.int32))
        kp_cols["x"].append(xy[:, 0])
        kp_cols["y"].append(xy[:, 1])
        kp_cols["scale_px"].append(matches.keypoint_scales_px[v])
        kp_cols["orientation_rad"].append(matches.keypoint_oris_rad[v])
        kp_cols["score"].append(matches.keypoint_scores[v])
    kp = {k: np.concatenate(v) if v else np.zeros(0) for k, v in kp_cols.items()}
    n_kp = kp["idx"].shape[0]
    kp_table = pa.table(
        {
            "scene": _dict_column([matches.scene], np.zeros(n_kp, np.int16), pa.int16()),
            "image": _dict_column(names, kp["image"].astype(np.int32), pa.int32()),
            **{k: pa.array(kp[k].astype(np.int32 if k == "idx" else np.float32)) for k in kp if k != "image"},
        }
    )

    m_cols: dict[str, list[np.ndarray]] = {
        k: [] for k in ("pair", "image0", "image1", "idx0", "idx1", "score", "inlier")
    }
    for pair_index, p in enumerate(matches.pairs):
        a, b, ia, ib = p.i, p.j, p.idx_i, p.idx_j
        if pair_key(names[a], names[b]) != (names[a], names[b]):
            a, b, ia, ib = b, a, ib, ia
        m = p.num_matches
        inl = (
            np.ones(m, bool) if inliers is None or (p.i, p.j) not in inliers else np.asarray(inliers[(p.i, p.j)], bool)
        )
        if inl.shape != (m,):
            raise SchemaError(f"inliers of pair ({p.i}, {p.j}) must have shape ({m},), got {inl.shape}")
        m_cols["pair"].append(np.full(m, pair_index, np.int32))
        m_cols["image0"].append(np.full(m, a, np.int32))
        m_cols["image1"].append(np.full(m, b, np.int32))
        m_cols["idx0"].append(ia.astype(np.int32))
        m_cols["idx1"].append(ib.astype(np.int32))
        m_cols["score"].append(p.scores.astype(np.float32))
        m_cols["inlier"].append(inl)
    mc = {k: np.concatenate(v) if v else np.zeros(0, np.int32) for k, v in m_cols.items()}
    n_m = mc["idx0"].shape[0]
    xy0 = _gather_xy(matches, mc["image0"], mc["idx0"])
    xy1 = _gather_xy(matches, mc["image1"], mc["idx1"])
    m_table = pa.table(
        {
            "scene": _dict_column([matches.scene], np.zeros(n_m, np.int16), pa.int16()),
            "pair": pa.array(mc["pair"].astype(np.int32)),
            "image0": _dict_column(names, mc["image0"].astype(np.int32), pa.int32()),
            "image1": _dict_column(names, mc["image1"].astype(np.int32), pa.int32()),
            "idx0": pa.array(mc["idx0"].astype(np.int32)),
            "idx1": pa.array(mc["idx1"].astype(np.int32)),
            "x0": pa.array(xy0[:, 0]),
            "y0": pa.array(xy0[:, 1]),
            "x1": pa.array(xy1[:, 0]),
            "y1": pa.array(xy1[:, 1]),
            "score": pa.array(mc["score"].astype(np.float32)),
            "inlier": pa.array(mc["inlier"].astype(bool)),
        }
    )
    status = {
        "status_version": _STATUS_VERSION,
        "scene": matches.scene,
        "stage_key": stage_key,
        "config": json.loads(config_json),
        "views": [
            {"name": n, "height": hw[0], "width": hw[1], "status": s, "num_keypoints": int(xy.shape[0])}
            for n, hw, s, xy in zip(names, matches.image_hw, matches.view_status, matches.keypoints_px, strict=True)
        ],
        "pairs": [
            {"i": p.i, "j": p.j, "status": p.status, "reason": p.reason, "num_matches": p.num_matches}
            for p in matches.pairs
        ],
        "summary": matches.summary(),
        "selection": matches.selection,
    }
    write_table(out / KEYPOINTS_FILE, kp_table, kind="keypoints", stage_key=stage_key, config_json=config_json)
    write_table(out / MATCHES_FILE, m_table, kind="matches", stage_key=stage_key, config_json=config_json)
    atomic_write_bytes(out / STATUS_FILE, canonical_json(status).encode("utf-8"))
    logger.info("wrote %d matches of %d pairs to %s", n_m, len(matches.pairs), out)
    return out


def _gather_xy(matches: SceneMatches, views: np.ndarray, idx: np.ndarray) -> np.ndarray:
    xy = np.zeros((views.shape[0], 2), np.float32)
    for v in np.unique(views):
        sel = views == v
        xy[sel] = matches.keypoints_px[int(v)][idx[sel]]
    return xy


def _read_status(path: Path) -> dict:
    f = path / STATUS_FILE
    if not f.is_file():
        raise ArtifactError(f"{f} does not exist; re-run the matching stage")
    status = json.loads(f.read_text(encoding="utf-8"))
    if status.get("status_version") != _STATUS_VERSION:
        raise SchemaError(f"{f}: status_version {status.get('status_version')} != {_STATUS_VERSION}; re-run matching")
    return status


def read_scene_matches(scene_dir: str | Path) -> SceneMatches:
    """Inverse of :func:`write_scene_matches` (views in the stored scene order)."""
    path = Path(scene_dir)
    status = _read_status(path)
    key = status["stage_key"]
    for name, kind in ((KEYPOINTS_FILE, "keypoints"), (MATCHES_FILE, "matches")):
        meta = read_table_meta(path / name, kind)  # type: ignore[arg-type]
        if meta.stage_key != key:
            raise ArtifactError(
                f"{path / name} has stage_key {meta.stage_key}, {STATUS_FILE} has {key}; re-run matching"
            )
    names = [v["name"] for v in status["views"]]
    pos = {n: k for k, n in enumerate(names)}
    kp = read_table(path / KEYPOINTS_FILE, "keypoints").to_pydict()
    kp_view = np.array([pos[n] for n in kp["image"]], np.int64)
    kp_idx = np.asarray(kp["idx"], np.int64)
    per_view = {}
    for col in ("x", "y", "score", "scale_px", "orientation_rad"):
        arr = np.asarray(kp[col], np.float32)
        per_view[col] = []
        for v in range(len(names)):
            sel = kp_view == v
            out = np.empty(int(sel.sum()), np.float32)
            out[kp_idx[sel]] = arr[sel]
            per_view[col].append(out)
    m = read_table(path / MATCHES_FILE, "matches", columns=["image0", "image1", "idx0", "idx1", "score"]).to_pydict()
    v0 = np.array([pos[n] for n in m["image0"]], np.int64)
    v1 = np.array([pos[n] for n in m["image1"]], np.int64)
    idx0, idx1 = np.asarray(m["idx0"], np.int32), np.asarray(m["idx1"], np.int32)
    score = np.asarray(m["score"], np.float32)
    pairs = []
    for rec in status["pairs"]:
        i, j = rec["i"], rec["j"]
        fwd = (v0 == i) & (v1 == j)
        bwd = (v0 == j) & (v1 == i)
        idx_i = np.concatenate([idx0[fwd], idx1[bwd]])
        idx_j = np.concatenate([idx1[fwd], idx0[bwd]])
        pairs.append(
            PairMatches(i, j, idx_i, idx_j, np.concatenate([score[fwd], score[bwd]]), rec["status"], rec["reason"])
        )
        if pairs[-1].num_matches != rec["num_matches"]:
            raise ArtifactError(
                f"{path}: pair ({i}, {j}) has {pairs[-1].num_matches} rows, status says {rec['num_matches']}"
            )
    return SceneMatches(
        scene=status["scene"],
        view_names=tuple(names),
        image_hw=tuple((v["height"], v["width"]) for v in status["views"]),
        keypoints_px=tuple(np.stack([x, y], axis=1) for x, y in zip(per_view["x"], per_view["y"], strict=True)),
        keypoint_scores=tuple(per_view["score"]),
        keypoint_scales_px=tuple(per_view["scale_px"]),
        keypoint_oris_rad=tuple(per_view["orientation_rad"]),
        view_status=tuple(v["status"] for v in status["views"]),
        pairs=tuple(pairs),
        config=MatcherConfig.from_dict(status["config"]),
        selection=dict(status.get("selection", {})),
    )


def read_pair(scene_dir: str | Path, name_a: str, name_b: str, *, inliers_only: bool = False) -> dict[str, np.ndarray]:
    """Matches of one pair by a filtered read, oriented as asked (``a`` first, either name order).

    Returns:
        ``uv_a``, ``uv_b`` ``(M, 2)`` float32 pixels, ``idx_a``, ``idx_b`` ``(M,)`` int32,
        ``score`` ``(M,)`` float32, ``inlier`` ``(M,)`` bool.
    """
    image0, image1 = pair_key(name_a, name_b)
    t = read_pair_matches(Path(scene_dir) / MATCHES_FILE, image0, image1, inliers_only=inliers_only)
    cols = {c: t[c].to_numpy() for c in ("idx0", "idx1", "x0", "y0", "x1", "y1", "score", "inlier")}
    uv0 = np.stack([cols["x0"], cols["y0"]], axis=1).astype(np.float32)
    uv1 = np.stack([cols["x1"], cols["y1"]], axis=1).astype(np.float32)
    swap = image0 != name_a
    return {
        "uv_a": uv1 if swap else uv0,
        "uv_b": uv0 if swap else uv1,
        "idx_a": (cols["idx1"] if swap else cols["idx0"]).astype(np.int32),
        "idx_b": (cols["idx0"] if swap else cols["idx1"]).astype(np.int32),
        "score": cols["score"].astype(np.float32),
        "inlier": cols["inlier"].astype(bool),
    }
