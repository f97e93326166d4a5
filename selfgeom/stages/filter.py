"""Filter stage: Pseudo-Correspondence Filtering (paper Sec. GDO) of the stored matches under the
baseline predictions, once at scene initialisation (Algorithm 1, line 2).

Input: the match stage's matches (original-image pixels) and the baseline predictions (model-input
resolution). Each usable pair ``(i, j)``, ``i < j``, is filtered with view ``i`` as the target and
``j`` as the source (:func:`selfgeom.matching.filtering.filter_matches`: EC, then MVC on the EC
survivors). Pixels are moved to the model input with the centre-origin rule
``u' = (u + 0.5) * s - 0.5``, ``s = model size / original size`` per axis and view (the models
resize without cropping, :mod:`selfgeom.models.preprocess`), so residuals are in model-input px.

Thresholds: ``threshold_scope="pair"`` (default) computes each filter's MAD threshold per pair
(``group`` = pair); ``"scene"`` uses one threshold over the scene's matches. The sg-tiny baseline's
residuals differ a lot between pairs (median MVC residual of tens of px), so one scene-wide
threshold follows the worst pairs. Measured on 4 synthetic scenes (``demo`` preset, 6 views
192x144, seeds 200000-200002 and 3, shipped sg-tiny, SIFT 512 keypoints, GT labels at 2 px;
precision / recall of the kept matches, raw precision first): per pair 0.889 -> 0.929 / 0.993,
0.928 -> 0.951 / 0.973, 0.825 -> 0.865 / 1.000, 0.957 -> 0.967 / 0.960; scene-wide 0.906 / 1.000,
0.946 / 0.872, 0.850 / 0.917, 0.962 / 0.896: per pair is better in precision on all four and in
recall on three. (``matching.filtering`` recommends scene-wide thresholds from a benchmark with
near-GT cameras, 0.5-1 deg noise, not a weak model's predictions.)
A pair with fewer than ``min_matches`` kept matches is marked unusable (its matches are not
kept); fewer than ``min_pairs`` usable pairs fails the stage with
:class:`~selfgeom.matching.base.TooFewMatchesError`.

Output (``<scene>/filter/``): ``matches.parquet`` (``filtered_matches`` table: every match of the
pairs the match stage found usable, with ``keep``, ``after_ec`` and the baseline residuals
``ec_px`` / ``mvc_px`` in model-input px), ``pairs.parquet`` (``filter_pairs`` table: counts raw /
after EC / after MVC, thresholds, usable, reason) and ``filter.json`` (views, original and model
sizes, summary). Read back with :func:`read_filtered`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import pyarrow as pa
import torch

from selfgeom.errors import ArtifactError, ConfigError, SchemaError
from selfgeom.geometry.epipolar import fundamental_from_poses
from selfgeom.matching.base import SceneMatches, TooFewMatchesError
from selfgeom.matching.filtering import FilterConfig, ec_residuals, filter_matches, mvc_residuals, sample_depth
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage, upstream_key
from selfgeom.schemas.artifacts import atomic_write_bytes, read_table, read_table_meta, write_table
from selfgeom.schemas.config import StageConfig, canonical_json
from selfgeom.stages.baseline import Predictions, read_predictions
from selfgeom.stages.match import read_matches

logger = logging.getLogger(__name__)

__all__ = [
    "CODE_VERSION",
    "FilterStageConfig",
    "FilteredMatches",
    "FilteredPair",
    "ModelPxPair",
    "filter_scene",
    "original_to_model_px",
    "read_filtered",
    "run_filter",
]

CODE_VERSION = "filter-1"
_INFO_FILE = "filter.json"
_INFO_VERSION = 1


@dataclasses.dataclass(frozen=True, kw_only=True)
class FilterStageConfig(StageConfig):
    """EC + MVC filtering of the stored matches under the baseline, and the usability rules."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "raw": {"filter": FilterConfig.PRESETS["raw"]},
        "ec": {"filter": FilterConfig.PRESETS["ec"]},
        "mvc": {"filter": FilterConfig.PRESETS["mvc"]},
        "scene-threshold": {"threshold_scope": "scene"},
    }

    filter: FilterConfig = dataclasses.field(default_factory=FilterConfig)
    """Which filters and their threshold rules."""
    threshold_scope: Literal["pair", "scene"] = "pair"
    """Robust thresholds per pair or one over the whole scene."""
    min_matches: int = 8
    """A pair keeping fewer matches is unusable (8: the fewest that constrain a fundamental matrix)."""
    min_pairs: int = 1
    """Fewer usable pairs fail the stage with TooFewMatchesError."""

    def validate(self) -> None:
        if self.min_matches < 1 or self.min_pairs < 1:
            raise ConfigError(
                f"FilterStageConfig: min_matches and min_pairs must be >= 1, got {self.min_matches}, {self.min_pairs}"
            )


def original_to_model_px(uv_px: np.ndarray, original_hw: tuple[int, int], model_hw: tuple[int, int]) -> np.ndarray:
    """Centre-origin pixels ``(M, 2)`` of an image of size ``original_hw`` in the resized
    ``model_hw`` image: ``u' = (u + 0.5) * s - 0.5`` per axis (float64)."""
    (h0, w0), (h1, w1) = original_hw, model_hw
    s = np.array([w1 / w0, h1 / h0], dtype=np.float64)
    return (np.asarray(uv_px, dtype=np.float64) + 0.5) * s - 0.5


@dataclasses.dataclass(frozen=True, eq=False)
class FilteredPair:
    """The filter's verdict on the matches ``(M,)`` of views ``i < j`` (``i`` the target).

    ``idx_i``/``idx_j`` keypoint indices of the match stage, ``uv_i``/``uv_j`` ``(M, 2)`` float32
    original-image px, ``ec_px``/``mvc_px`` baseline residuals in model-input px (``inf`` where
    undefined), ``after_ec`` / ``after_mvc`` (passed EC / both filters) and ``keep`` (``after_mvc``
    of a usable pair) bool; ``usable`` pair-level, ``reason`` why not.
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
    config: FilterStageConfig

    def usable_pairs(self) -> list[FilteredPair]:
        return [p for p in self.pairs if p.usable]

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
            "n_after_ec": int(sum(int(p.after_ec.sum()) for p in self.pairs)),
            "n_after_mvc": int(sum(int(p.after_mvc.sum()) for p in self.pairs)),
            "n_kept": int(sum(p.n_kept for p in self.pairs)),
            "unusable": [{"i": p.i, "j": p.j, "reason": p.reason} for p in self.pairs if not p.usable],
        }


def filter_scene(
    matches: SceneMatches, pred: Predictions, config: FilterStageConfig
) -> tuple[list[FilteredPair], tuple[int, int]]:
    """Filter every pair of ``matches`` with status ``ok`` under ``pred`` (rules in the module
    docstring); returns the pairs in match order and the model-input size ``(h, w)``."""
    if tuple(matches.view_names) != tuple(pred.image_names):
        raise ArtifactError(
            f"scene {matches.scene!r}: the match stage has views {list(matches.view_names)}, the baseline "
            f"{list(pred.image_names)}; re-run both from the same ingest"
        )
    model_hw = (int(pred.depth.shape[1]), int(pred.depth.shape[2]))
    pairs = [(k, p) for k, p in enumerate(matches.pairs) if p.status == "ok"]
    if not pairs:
        return [], model_hw
    K = torch.from_numpy(pred.K).double()
    T = torch.from_numpy(pred.cam_from_world).double()
    depth = torch.from_numpy(pred.depth).double()
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("vi", "vj", "uv_i", "uv_j", "group")}
    for g, (_, p) in enumerate(pairs):
        uv_i, uv_j = matches.uv(p)
        cols["vi"].append(np.full(p.num_matches, p.i))
        cols["vj"].append(np.full(p.num_matches, p.j))
        cols["uv_i"].append(original_to_model_px(uv_i, matches.image_hw[p.i], model_hw))
        cols["uv_j"].append(original_to_model_px(uv_j, matches.image_hw[p.j], model_hw))
        cols["group"].append(np.full(p.num_matches, g))
    vi, vj, group = (torch.from_numpy(np.concatenate(cols[k])).long() for k in ("vi", "vj", "group"))
    uv_i, uv_j = (torch.from_numpy(np.concatenate(cols[k])) for k in ("uv_i", "uv_j"))
    depth_j = torch.empty(vj.shape, dtype=torch.float64)
    for v in torch.unique(vj).tolist():
        sel = vj == v
        depth_j[sel] = sample_depth(depth[v], uv_j[sel])
    pi = torch.tensor([p.i for _, p in pairs])
    pj = torch.tensor([p.j for _, p in pairs])
    F_ij = fundamental_from_poses(K[pi], T[pi], K[pj], T[pj])[group]  # one F per pair, per match
    per_pair = config.threshold_scope == "pair"
    out = filter_matches(
        uv_i, uv_j, F_ij=F_ij, depth_j_at_uv=depth_j, K_i=K[vi], cam_from_world_i=T[vi], K_j=K[vj],
        cam_from_world_j=T[vj], config=config.filter, group=group if per_pair else None,
    )  # fmt: skip
    ec_px = ec_residuals(uv_i, uv_j, F_ij) if out.ec is None else out.ec.residual_px
    mvc_px = mvc_residuals(uv_j, uv_i, depth_j, K[vj], T[vj], K[vi], T[vi]) if out.mvc is None else out.mvc.residual_px
    after_ec = torch.ones_like(out.keep) if out.ec is None else out.ec.keep

    def threshold(result: Any, g: int) -> float:
        if result is None:
            return float("nan")
        t = result.threshold_px
        return float(t[g] if per_pair else t)

    filtered = []
    for g, (k, p) in enumerate(pairs):
        sel = (group == g).numpy()
        passed = out.keep.numpy()[sel]
        n_kept = int(passed.sum())
        usable = n_kept >= config.min_matches
        reason = "" if usable else f"{n_kept} matches kept < min_matches={config.min_matches}"
        uv_i0, uv_j0 = matches.uv(p)
        filtered.append(
            FilteredPair(
                pair=k,
                i=p.i,
                j=p.j,
                idx_i=p.idx_i.astype(np.int32),
                idx_j=p.idx_j.astype(np.int32),
                uv_i=uv_i0.astype(np.float32),
                uv_j=uv_j0.astype(np.float32),
                score=p.scores.astype(np.float32),
                ec_px=ec_px.numpy()[sel].astype(np.float32),
                mvc_px=mvc_px.numpy()[sel].astype(np.float32),
                after_ec=after_ec.numpy()[sel].copy(),
                after_mvc=passed,
                keep=passed & usable,
                ec_threshold_px=threshold(out.ec, g),
                mvc_threshold_px=threshold(out.mvc, g),
                usable=usable,
                reason=reason,
            )
        )
    return filtered, model_hw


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
            "n_after_ec": pa.array([int(p.after_ec.sum()) for p in pairs], pa.int32()),
            "n_after_mvc": pa.array([int(p.after_mvc.sum()) for p in pairs], pa.int32()),
            "ec_threshold_px": pa.array([p.ec_threshold_px for p in pairs], pa.float32()),
            "mvc_threshold_px": pa.array([p.mvc_threshold_px for p in pairs], pa.float32()),
            "usable": pa.array([p.usable for p in pairs], pa.bool_()),
            "reason": pa.array([p.reason for p in pairs], pa.string()),
        }
    )


def run_filter(config: FilterStageConfig, layout: RunLayout, scene: str) -> StageResult:
    """Filter the matches of ``scene`` under its baseline predictions and store the verdicts.

    Raises:
        TooFewMatchesError: fewer than ``config.min_pairs`` pairs keep ``config.min_matches``
            matches (nothing is written; earlier stages stay).
    """
    key = make_stage_key(
        "filter", CODE_VERSION, config,
        upstream_keys=[upstream_key(layout, scene, "match"), upstream_key(layout, scene, "baseline")],
    )  # fmt: skip

    def write(out: Path) -> dict[str, float]:
        matches = read_matches(layout, scene)
        pred = read_predictions(layout, scene, "baseline")
        pairs, model_hw = filter_scene(matches, pred, config)
        result = FilteredMatches(
            scene=scene,
            view_names=tuple(matches.view_names),
            image_hw=tuple(matches.image_hw),
            model_hw=model_hw,
            pairs=tuple(pairs),
            config=config,
        )
        summary = result.summary()
        n_usable = summary["num_usable_pairs"]
        if n_usable < config.min_pairs:
            raise TooFewMatchesError(
                f"{n_usable} of {len(pairs)} matched pairs keep >= {config.min_matches} matches after filtering "
                f"under the baseline, need {config.min_pairs} ({summary['n_raw']} raw, {summary['n_kept']} kept "
                f"matches; match stage: {matches.summary()['pair_status']})",
                scene=scene,
                summary={**matches.summary(), "filter": summary},
            )
        cfg_json = config.to_json()
        write_table(
            layout.filtered_matches(scene, within=out), _matches_table(scene, pairs), kind="filtered_matches",
            stage_key=key.digest, config_json=cfg_json,
        )  # fmt: skip
        write_table(
            layout.pair_summary(scene, within=out), _pairs_table(scene, matches.view_names, pairs),
            kind="filter_pairs", stage_key=key.digest, config_json=cfg_json,
        )  # fmt: skip
        info = {
            "info_version": _INFO_VERSION,
            "scene": scene,
            "stage_key": key.digest,
            "view_names": list(matches.view_names),
            "image_hw": [list(hw) for hw in matches.image_hw],
            "model_hw": list(model_hw),
            "config": config.to_dict(),
            "summary": summary,
        }
        atomic_write_bytes(layout.stage_file(scene, "filter", _INFO_FILE, within=out), canonical_json(info).encode())
        logger.info(
            "scene %s: kept %d of %d matches, %d of %d pairs usable",
            scene, summary["n_kept"], summary["n_raw"], n_usable, len(pairs),
        )  # fmt: skip
        return {}

    return run_stage(layout, scene, "filter", key, write)


def read_filtered(layout: RunLayout, scene: str) -> FilteredMatches:
    """The :class:`FilteredMatches` the filter stage stored for ``scene``."""
    info_path = layout.stage_file(scene, "filter", _INFO_FILE)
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
        config=FilterStageConfig.from_dict(info["config"]),
    )
