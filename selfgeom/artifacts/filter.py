"""The filter stage's verdicts: every match of the matched pairs with its keep flags and baseline
residuals (``filtered_matches`` table), per-pair counts and thresholds (``filter_pairs`` table) and
``filter.json`` (views, original and model sizes, config, summary), all under one stage key.

Coordinates are stored in original-image px (centre-origin); :meth:`FilteredMatches.to_model_px`
moves them to a model input (:func:`~selfgeom.geometry.conventions.original_to_model_px`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from selfgeom.errors import ArtifactError, SchemaError
from selfgeom.export.tracks import PairKeypointMatches
from selfgeom.geometry.conventions import original_to_model_px
from selfgeom.pipeline.layout import RunLayout
from selfgeom.schemas.artifacts import atomic_write_bytes, read_table, read_table_meta, write_table
from selfgeom.schemas.config import canonical_json

__all__ = ["FilteredMatches", "FilteredPair", "ModelPxPair", "read_filtered", "write_filtered"]

_INFO_VERSION = 2


@dataclasses.dataclass(frozen=True, eq=False)
class FilteredPair:
    """The filter's verdict on the matches ``(M,)`` of views ``i < j`` (``i`` the target).

    ``idx_i``/``idx_j`` keypoint indices of the match stage, ``uv_i``/``uv_j`` ``(M, 2)`` float32
    original-image px, ``ec_px``/``mvc_px`` baseline residuals in model-input px (``inf`` where
    undefined), ``verified`` (fits the pair's model-free fundamental matrix), ``after_ec`` /
    ``after_mvc`` (passed EC / both filters) and ``keep`` (verified and ``after_mvc``, in a usable
    pair) bool; ``usable`` pair-level, ``reason`` why not.
    """

    pair: int
    i: int
    j: int
    idx_i: np.ndarray
    idx_j: np.ndarray
    uv_i: np.ndarray
    uv_j: np.ndarray
    score: np.ndarray
    ec_px: np.ndarray
    mvc_px: np.ndarray
    verified: np.ndarray
    after_ec: np.ndarray
    after_mvc: np.ndarray
    keep: np.ndarray
    ec_threshold_px: float
    mvc_threshold_px: float
    usable: bool
    reason: str

    @property
    def n_raw(self) -> int:
        return int(self.keep.shape[0])

    @property
    def n_kept(self) -> int:
        return int(self.keep.sum())


@dataclasses.dataclass(frozen=True, eq=False)
class ModelPxPair:
    """Kept matches of one usable pair in model-input px: ``uv_i``, ``uv_j`` ``(M, 2)`` float32."""

    pair: int
    i: int
    j: int
    uv_i: np.ndarray
    uv_j: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class FilteredMatches:
    """Everything the filter stage stored for a scene; ``pairs`` in match-stage pair order."""

    scene: str
    view_names: tuple[str, ...]
    image_hw: tuple[tuple[int, int], ...]
    model_hw: tuple[int, int]
    pairs: tuple[FilteredPair, ...]
    config: dict[str, Any]
    """The filter stage's config as stored (``FilterStageConfig.to_dict()``)."""

    def usable_pairs(self) -> list[FilteredPair]:
        return [p for p in self.pairs if p.usable]

    def kept_keypoint_matches(self) -> list[PairKeypointMatches]:
        """The kept matches of the usable pairs as keypoint indices (what a COLMAP model triangulates)."""
        return [PairKeypointMatches(p.i, p.j, p.idx_i[p.keep], p.idx_j[p.keep]) for p in self.usable_pairs()]

    def match_counts(self) -> np.ndarray:
        """``(N, N)`` int64 symmetric count of kept matches per view pair (zero diagonal)."""
        n = len(self.view_names)
        out = np.zeros((n, n), np.int64)
        for p in self.pairs:
            out[p.i, p.j] = out[p.j, p.i] = p.n_kept
        return out

    def to_model_px(
        self, input_hw: tuple[int, int] | None = None, original_hw: Sequence[tuple[int, int]] | None = None
    ) -> list[ModelPxPair]:
        """Kept matches of every usable pair in pixels of the model input ``input_hw`` (default the
        baseline's), from the original sizes ``original_hw`` per view (default the stored ones)."""
        hw = self.model_hw if input_hw is None else (int(input_hw[0]), int(input_hw[1]))
        orig = self.image_hw if original_hw is None else tuple((int(h), int(w)) for h, w in original_hw)
        if len(orig) != len(self.view_names):
            raise SchemaError(f"original_hw has {len(orig)} entries for {len(self.view_names)} views")
        out = []
        for p in self.usable_pairs():
            k = p.keep
            out.append(
                ModelPxPair(
                    pair=p.pair,
                    i=p.i,
                    j=p.j,
                    uv_i=original_to_model_px(p.uv_i[k], orig[p.i], hw).astype(np.float32),
                    uv_j=original_to_model_px(p.uv_j[k], orig[p.j], hw).astype(np.float32),
                )
            )
        return out

    def summary(self) -> dict[str, Any]:
        """Counts over the scene (stored in ``filter.json``)."""
        usable = self.usable_pairs()
        return {
            "num_pairs": len(self.pairs),
            "num_usable_pairs": len(usable),
            "n_raw": int(sum(p.n_raw for p in self.pairs)),
            "n_verified": int(sum(int(p.verified.sum()) for p in self.pairs)),
            "n_after_ec": int(sum(int(p.after_ec.sum()) for p in self.pairs)),
            "n_after_mvc": int(sum(int(p.after_mvc.sum()) for p in self.pairs)),
            "n_kept": int(sum(p.n_kept for p in self.pairs)),
            "unusable": [{"i": p.i, "j": p.j, "reason": p.reason} for p in self.pairs if not p.usable],
        }


def _dict_column(values: Sequence[str], codes: np.ndarray, index_type: pa.DataType) -> pa.DictionaryArray:
    return pa.DictionaryArray.from_arrays(pa.array(codes, type=index_type), pa.array(list(values), type=pa.string()))


def _matches_table(scene: str, pairs: Sequence[FilteredPair]) -> pa.Table:
    def cat(get: Any, dtype: Any) -> np.ndarray:
        parts = [np.asarray(get(p), dtype) for p in pairs]
        return np.concatenate(parts) if parts else np.zeros(0, dtype)

    n = int(sum(p.n_raw for p in pairs))
    return pa.table(
        {
            "scene": _dict_column([scene], np.zeros(n, np.int16), pa.int16()),
            "pair": cat(lambda p: np.full(p.n_raw, p.pair), np.int32),
            "i": cat(lambda p: np.full(p.n_raw, p.i), np.int32),
            "j": cat(lambda p: np.full(p.n_raw, p.j), np.int32),
            "idx_i": cat(lambda p: p.idx_i, np.int32),
            "idx_j": cat(lambda p: p.idx_j, np.int32),
            "uv_i_x": cat(lambda p: p.uv_i[:, 0], np.float32),
            "uv_i_y": cat(lambda p: p.uv_i[:, 1], np.float32),
            "uv_j_x": cat(lambda p: p.uv_j[:, 0], np.float32),
            "uv_j_y": cat(lambda p: p.uv_j[:, 1], np.float32),
            "score": cat(lambda p: p.score, np.float32),
            "ec_px": cat(lambda p: p.ec_px, np.float32),
            "mvc_px": cat(lambda p: p.mvc_px, np.float32),
            "verified": cat(lambda p: p.verified, bool),
            "after_ec": cat(lambda p: p.after_ec, bool),
            "after_mvc": cat(lambda p: p.after_mvc, bool),
            "keep": cat(lambda p: p.keep, bool),
        }
    )


def _pairs_table(scene: str, names: Sequence[str], pairs: Sequence[FilteredPair]) -> pa.Table:
    m = len(pairs)
    return pa.table(
        {
            "scene": _dict_column([scene], np.zeros(m, np.int16), pa.int16()),
            "pair": pa.array([p.pair for p in pairs], pa.int32()),
            "i": pa.array([p.i for p in pairs], pa.int32()),
            "j": pa.array([p.j for p in pairs], pa.int32()),
            "image_i": _dict_column(names, np.array([p.i for p in pairs], np.int32), pa.int32()),
            "image_j": _dict_column(names, np.array([p.j for p in pairs], np.int32), pa.int32()),
            "n_raw": pa.array([p.n_raw for p in pairs], pa.int32()),
            "n_verified": pa.array([int(p.verified.sum()) for p in pairs], pa.int32()),
            "n_after_ec": pa.array([int(p.after_ec.sum()) for p in pairs], pa.int32()),
            "n_after_mvc": pa.array([int(p.after_mvc.sum()) for p in pairs], pa.int32()),
            "ec_threshold_px": pa.array([p.ec_threshold_px for p in pairs], pa.float32()),
            "mvc_threshold_px": pa.array([p.mvc_threshold_px for p in pairs], pa.float32()),
            "usable": pa.array([p.usable for p in pairs], pa.bool_()),
            "reason": pa.array([p.reason for p in pairs], pa.string()),
        }
    )


def write_filtered(layout: RunLayout, filtered: FilteredMatches, *, within: Path, stage_key: str) -> None:
    """Store ``filtered`` in the stage directory ``within`` (both tables, then ``filter.json``)."""
    scene = filtered.scene
    config_json = canonical_json(filtered.config)
    write_table(
        layout.filtered_matches(scene, within=within), _matches_table(scene, filtered.pairs), kind="filtered_matches",
        stage_key=stage_key, config_json=config_json,
    )  # fmt: skip
    write_table(
        layout.pair_summary(scene, within=within), _pairs_table(scene, filtered.view_names, filtered.pairs),
        kind="filter_pairs", stage_key=stage_key, config_json=config_json,
    )  # fmt: skip
    info = {
        "info_version": _INFO_VERSION,
        "scene": scene,
        "stage_key": stage_key,
        "view_names": list(filtered.view_names),
        "image_hw": [list(hw) for hw in filtered.image_hw],
        "model_hw": list(filtered.model_hw),
        "config": filtered.config,
        "summary": filtered.summary(),
    }
    atomic_write_bytes(layout.filter_info(scene, within=within), canonical_json(info).encode())


def read_filtered(layout: RunLayout, scene: str) -> FilteredMatches:
    """The :class:`FilteredMatches` the filter stage stored for ``scene``."""
    info_path = layout.filter_info(scene)
    if not info_path.is_file():
        raise ArtifactError(f"{info_path} does not exist; run the filter stage of scene {scene!r}")
    info = json.loads(info_path.read_text(encoding="utf-8"))
    if info.get("info_version") != _INFO_VERSION:
        raise SchemaError(f"{info_path}: info_version {info.get('info_version')!r} != {_INFO_VERSION}; re-run filter")
    key = info["stage_key"]
    m_path, p_path = layout.filtered_matches(scene), layout.pair_summary(scene)
    for path, kind in ((m_path, "filtered_matches"), (p_path, "filter_pairs")):
        if read_table_meta(path, kind).stage_key != key:  # type: ignore[arg-type]
            raise ArtifactError(f"{path} has another stage_key than {info_path}; re-run the filter stage")
    m = read_table(m_path, "filtered_matches").to_pydict()
    s = read_table(p_path, "filter_pairs").to_pydict()
    pair_col = np.asarray(m["pair"], np.int64)
    arr = {c: np.asarray(v) for c, v in m.items() if c != "scene"}
    pairs = []
    for r in range(len(s["pair"])):
        sel = pair_col == s["pair"][r]
        pairs.append(
            FilteredPair(
                pair=int(s["pair"][r]),
                i=int(s["i"][r]),
                j=int(s["j"][r]),
                idx_i=arr["idx_i"][sel].astype(np.int32),
                idx_j=arr["idx_j"][sel].astype(np.int32),
                uv_i=np.stack([arr["uv_i_x"][sel], arr["uv_i_y"][sel]], axis=1).astype(np.float32),
                uv_j=np.stack([arr["uv_j_x"][sel], arr["uv_j_y"][sel]], axis=1).astype(np.float32),
                score=arr["score"][sel].astype(np.float32),
                ec_px=arr["ec_px"][sel].astype(np.float32),
                mvc_px=arr["mvc_px"][sel].astype(np.float32),
                verified=arr["verified"][sel].astype(bool),
                after_ec=arr["after_ec"][sel].astype(bool),
                after_mvc=arr["after_mvc"][sel].astype(bool),
                keep=arr["keep"][sel].astype(bool),
                ec_threshold_px=float(s["ec_threshold_px"][r]),
                mvc_threshold_px=float(s["mvc_threshold_px"][r]),
                usable=bool(s["usable"][r]),
                reason=str(s["reason"][r]),
            )
        )
        if pairs[-1].n_raw != s["n_raw"][r]:
            raise ArtifactError(
                f"{m_path}: pair {s['pair'][r]} has {pairs[-1].n_raw} rows, {p_path} says {s['n_raw'][r]}"
            )
    return FilteredMatches(
        scene=info["scene"],
        view_names=tuple(info["view_names"]),
        image_hw=tuple((int(h), int(w)) for h, w in info["image_hw"]),
        model_hw=(int(info["model_hw"][0]), int(info["model_hw"][1])),
        pairs=tuple(pairs),
        config=dict(info["config"]),
    )
