"""Filter stage: Pseudo-Correspondence Filtering (paper Sec. GDO) of the stored matches under the
baseline predictions, once at scene initialisation (Algorithm 1, line 2).

Input: the match stage's matches (original-image pixels) and the baseline predictions (model-input
resolution). Each usable pair ``(i, j)``, ``i < j``, is filtered with view ``i`` as the target and
``j`` as the source (:func:`selfgeom.matching.filtering.filter_matches`: EC, then MVC on the EC
survivors). Beyond the paper, ``verify="fundamental"`` (preset ``verified``; off by default) also
requires each kept match to fit a robust fundamental matrix of its pair's matches alone
(:mod:`selfgeom.matching.verification`), which does not depend on the baseline: the EC / MVC
thresholds come from the baseline's residuals and cannot reject outliers a weak baseline explains
as badly as the inliers. The EC / MVC thresholds are computed on all matches, as without it. It
raises the kept matches' GT precision but has not raised sg-tiny's TTA gains on held-out synthetic
scenes (benchmarks/RESULTS.md, the ablations' filtering block, row ``filter-verified``), hence off
by default. Pixels are moved to the model input with the centre-origin rule
``u' = (u + 0.5) * s - 0.5``, ``s = model size / original size`` per axis and view (the models
resize without cropping, :mod:`selfgeom.models.preprocess`), so residuals are in model-input px.

Thresholds: ``threshold_scope="pair"`` (default) computes each filter's MAD threshold per pair
(``group`` = pair); ``"scene"`` uses one threshold over the scene's matches. A weak baseline's
residuals (sg-tiny's) differ a lot between pairs, and one scene-wide threshold follows the worst
pairs; ``matching.filtering``'s scene-wide recommendation assumes near-GT cameras.
A pair with fewer than ``min_matches`` kept matches is marked unusable (its matches are not
kept); fewer than ``min_pairs`` usable pairs fails the stage with
:class:`~selfgeom.matching.base.TooFewMatchesError`.

Output (``<scene>/filter/``): ``matches.parquet`` (``filtered_matches`` table: every match of the
pairs the match stage found usable, with ``keep``, ``after_ec`` and the baseline residuals
``ec_px`` / ``mvc_px`` in model-input px), ``pairs.parquet`` (``filter_pairs`` table: counts raw /
after EC / after MVC, thresholds, usable, reason) and ``filter.json`` (views, original and model
sizes, summary), written and read back by :mod:`selfgeom.artifacts.filter`.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from selfgeom.artifacts.filter import FilteredMatches, FilteredPair, write_filtered
from selfgeom.artifacts.match import read_matches
from selfgeom.artifacts.predictions import Predictions, read_predictions
from selfgeom.errors import ArtifactError, ConfigError
from selfgeom.geometry.conventions import original_to_model_px
from selfgeom.geometry.epipolar import fundamental_from_poses
from selfgeom.matching.base import SceneMatches, TooFewMatchesError
from selfgeom.matching.filtering import FilterConfig, ec_residuals, filter_matches, mvc_residuals, sample_depth
from selfgeom.matching.verification import verify_fundamental
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "SPEC", "FilterStageConfig", "filter_scene", "run_filter"]

CODE_VERSION = "filter-3"


@dataclasses.dataclass(frozen=True, kw_only=True)
class FilterStageConfig(StageConfig):
    """EC + MVC filtering of the stored matches under the baseline, and the usability rules."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "raw": {"filter": FilterConfig.PRESETS["raw"]},
        "ec": {"filter": FilterConfig.PRESETS["ec"]},
        "mvc": {"filter": FilterConfig.PRESETS["mvc"]},
        "verified": {"verify": "fundamental"},
        "scene-threshold": {"threshold_scope": "scene"},
    }

    filter: FilterConfig = dataclasses.field(default_factory=FilterConfig)
    """Which filters and their threshold rules."""
    threshold_scope: Literal["pair", "scene"] = "pair"
    """Robust thresholds per pair or one over the whole scene."""
    verify: Literal["none", "fundamental"] = "none"
    """``fundamental`` (beyond the paper; preset ``verified``): a kept match must also fit its pair's
    robust fundamental matrix (MAGSAC++ on the pair's raw matches, model-free)."""
    verify_threshold: float = 0.004
    """The verification's inlier threshold as a fraction of the pair's longer original image side
    (1 px at 256 px, 4 px at 1024 px: COLMAP's 4 px on photographs)."""
    min_matches: int = 8
    """A pair keeping fewer matches is unusable (8: the fewest that constrain a fundamental matrix)."""
    min_pairs: int = 1
    """Fewer usable pairs fail the stage with TooFewMatchesError."""

    def validate(self) -> None:
        if not 0.0 < self.verify_threshold < 0.1:
            raise ConfigError(f"FilterStageConfig.verify_threshold must be in (0, 0.1), got {self.verify_threshold}")
        if self.min_matches < 1 or self.min_pairs < 1:
            raise ConfigError(
                f"FilterStageConfig: min_matches and min_pairs must be >= 1, got {self.min_matches}, {self.min_pairs}"
            )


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
        uv_i0, uv_j0 = matches.uv(p)
        verified = _verified(config, uv_i0, uv_j0, matches.image_hw[p.i], matches.image_hw[p.j])
        passed = out.keep.numpy()[sel]
        n_kept = int((passed & verified).sum())
        usable = n_kept >= config.min_matches
        reason = "" if usable else f"{n_kept} matches kept < min_matches={config.min_matches}"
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
                verified=verified,
                after_ec=after_ec.numpy()[sel].copy(),
                after_mvc=passed,
                keep=passed & verified & usable,
                ec_threshold_px=threshold(out.ec, g),
                mvc_threshold_px=threshold(out.mvc, g),
                usable=usable,
                reason=reason,
            )
        )
    return filtered, model_hw


def _verified(
    config: FilterStageConfig, uv_i: np.ndarray, uv_j: np.ndarray, hw_i: tuple[int, int], hw_j: tuple[int, int]
) -> np.ndarray:
    """``(M,)`` bool: the pair's matches that pass the model-free verification (all with ``none``)."""
    if config.verify == "none":
        return np.ones(uv_i.shape[0], bool)
    side = max(*hw_i, *hw_j)
    return verify_fundamental(uv_i, uv_j, threshold_px=config.verify_threshold * side)


def run_filter(config: FilterStageConfig, layout: RunLayout, scene: str) -> StageResult:
    """Filter the matches of ``scene`` under its baseline predictions and store the verdicts.

    Raises:
        TooFewMatchesError: fewer than ``config.min_pairs`` pairs keep ``config.min_matches``
            matches (nothing is written; earlier stages stay).
    """
    key = make_stage_key(
        "filter", CODE_VERSION, config,
        upstream_keys=SPEC.upstream_keys(layout, scene),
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
            config=config.to_dict(),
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
        write_filtered(layout, result, within=out, stage_key=key.digest)
        logger.info(
            "scene %s: kept %d of %d matches, %d of %d pairs usable",
            scene, summary["n_kept"], summary["n_raw"], n_usable, len(pairs),
        )  # fmt: skip
        return {}

    return run_stage(layout, scene, "filter", key, write)


SPEC = StageSpec(
    "filter", "filter", run_filter, FilterStageConfig, ("match", "baseline"),
    outputs=("filter.json", "matches.parquet", "pairs.parquet"),
)  # fmt: skip
