"""No-regression guard (beyond the paper): held-out pairs decide whether the adapted model is used.

Before adaptation :func:`split_holdout_pairs` sets aside a seeded share of whole usable pairs; their
matches never enter training. After adaptation :func:`guard_decision` compares the baseline and the
adapted all-view predictions on *every* verified match of those pairs (the matches that fit
their pair's model-free fundamental matrix, not the filter stage's EC / MVC survivors: those
thresholds come from the baseline's own residuals, so its survivors would favour the baseline; the
medians are robust to the remaining outliers). Per match, with view
``i`` as target and ``j`` as source (the stored order):

- MVC px: ``uv_j`` lifted with ``D_j`` (bilinear at ``uv_j``) and reprojected into ``i``, distance to
  ``uv_i`` (``inf`` if the depth is invalid or the point lands behind camera ``i``);
- EC px: ``sqrt(Sampson)`` under ``F_{i<-j}`` of the predicted cameras.

Rules (:data:`GuardRule`): ``combined`` (default) accepts the adapted model iff the geometric mean
``sqrt(MVC * EC)`` of the two held-out medians gets strictly smaller, the quantity the TTA loop
already uses to pick its kept state (:mod:`selfgeom.tta.loop`), so a large gain on one residual
can outweigh a smaller loss on the other; ``both`` accepts iff neither median gets worse and at
least one gets strictly better.

Other signals can decide before the held-out residuals (the predict stage chooses and orders them):
:func:`consensus_decision` (agreement with the bundle adjustments of the scene's matches from either
model's cameras, where both reach the same cameras), :func:`reference_decision` (agreement with an
independent COLMAP reconstruction) and :func:`support_decision` (agreement with the adjustment that
kept more observations, where the adjustments disagree).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch

from selfgeom.errors import ShapeError
from selfgeom.geometry.epipolar import fundamental_from_poses
from selfgeom.matching.filtering import ec_residuals, mvc_residuals, sample_depth
from selfgeom.models.base import VFMOutput
from selfgeom.tta.objectives import MatchPair

logger = logging.getLogger(__name__)

__all__ = [
    "GuardDecision",
    "GuardRule",
    "combined_px",
    "consensus_decision",
    "guard_decision",
    "holdout_residuals",
    "reference_agreement",
    "reference_decision",
    "rule_accepts",
    "split_holdout_pairs",
    "support_decision",
]


GuardRule = Literal["combined", "both"]
"""How the held-out MVC and EC medians decide (module docstring)."""


def split_holdout_pairs(
    pairs: Sequence[MatchPair],
    fraction: float,
    seed: int,
    *,
    min_pairs: int = 3,
    protected_view: int | None = None,
    min_train_per_view: int = 0,
) -> tuple[list[MatchPair], list[MatchPair]]:
    """``(train, holdout)``: ``max(1, round(fraction * n))`` whole pairs held out, chosen by a seeded
    permutation of the pairs sorted by ``(i, j)``; nothing is held out when ``n < min_pairs``.

    ``protected_view`` (the target, when training supervises only target-source pairs) is never
    in a held-out pair, so the hold-out takes nothing the loop would train on; the share is then
    of the other pairs. A pair whose hold-out would leave one of its views with fewer than
    ``min_train_per_view`` training pairs is skipped for the next one of the permutation (so fewer
    may be held out). Both lists keep the ``(i, j)`` order."""
    ordered = sorted(pairs, key=lambda p: (p.i, p.j))
    n = len(ordered)
    if n < min_pairs:
        return ordered, []
    candidates = [idx for idx, p in enumerate(ordered) if protected_view not in (p.i, p.j)]
    if not candidates:
        return ordered, []
    k = min(n - 1, len(candidates), max(1, round(fraction * len(candidates))))
    rng = np.random.default_rng(seed)
    degree = Counter(v for p in ordered for v in (p.i, p.j))
    chosen: set[int] = set()
    for c in rng.permutation(len(candidates)).tolist():
        if len(chosen) == k:
            break
        p = ordered[candidates[c]]
        if min(degree[p.i], degree[p.j]) - 1 < min_train_per_view:
            continue
        chosen.add(candidates[c])
        degree.subtract((p.i, p.j))
    train = [p for idx, p in enumerate(ordered) if idx not in chosen]
    hold = [p for idx, p in enumerate(ordered) if idx in chosen]
    return train, hold


def holdout_residuals(pairs: Sequence[MatchPair], pred: VFMOutput) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-match ``(mvc_px, ec_px)`` ``(M,)`` float64 of all matches of ``pairs`` under ``pred``
    (all-view prediction; pixels of ``pairs`` at its resolution)."""
    mvc, ec = [], []
    cam = pred.cam_from_world.detach().double()
    K = pred.K.detach().double()
    depth = pred.depth.detach().double()
    for p in pairs:
        if max(p.i, p.j) >= pred.n_views:
            raise ShapeError(f"pair ({p.i}, {p.j}) is outside the {pred.n_views} predicted views")
        uv_i, uv_j = p.uv_i.to(cam.device, torch.float64), p.uv_j.to(cam.device, torch.float64)
        d_j = sample_depth(depth[p.j], uv_j)
        mvc.append(mvc_residuals(uv_j, uv_i, d_j, K[p.j], cam[p.j], K[p.i], cam[p.i]))
        F = fundamental_from_poses(K[p.i], cam[p.i], K[p.j], cam[p.j])
        ec.append(ec_residuals(uv_i, uv_j, F))
    empty = torch.zeros(0, dtype=torch.float64)
    return (torch.cat(mvc).cpu() if mvc else empty), (torch.cat(ec).cpu() if ec else empty)


@dataclasses.dataclass(frozen=True)
class GuardDecision:
    """The guard's verdict, the signal it used and the numbers it was based on.

    ``signal``: ``holdout`` (held-out medians, px; ``nan`` without matches), ``reference`` (pose
    AUC@``ref_threshold_deg`` against the COLMAP reference on its registered views) or ``consensus``
    (the same against the two bundle adjustments, :func:`consensus_decision`; ``ref_registered``: the
    views both adjusted, ``consensus_auc``: their agreement with each other) or ``support`` (the same
    against the adjustment that kept more observations, :func:`support_decision`; ``ref_registered``:
    the views it refined)."""

    accepted: bool
    mvc_base: float
    mvc_adapted: float
    ec_base: float
    ec_adapted: float
    reason: str
    n_pairs: int = 0
    n_matches: int = 0
    signal: str = "holdout"
    rule: str = ""
    """The held-out :data:`GuardRule` that decided (empty for the ``reference`` signal)."""
    ref_auc_base: float = float("nan")
    ref_auc_adapted: float = float("nan")
    ref_registered: int = 0
    ref_threshold_deg: int = 0
    consensus_auc: float = float("nan")
    ba_observations_base: int = 0
    ba_observations_adapted: int = 0
    """``consensus`` / ``support``: observations each bundle adjustment kept (from the baseline's and the
    adapted model's cameras)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _median(x: torch.Tensor) -> float:
    x = x[~torch.isnan(x)]
    return float("nan") if x.numel() == 0 else float(x.median())


def combined_px(mvc_px: float, ec_px: float) -> float:
    """``sqrt(MVC * EC)`` of two residual medians (px): the ``combined`` rule's quantity."""
    return math.sqrt(mvc_px * ec_px)


def rule_accepts(rule: GuardRule, mvc_base: float, mvc_adapted: float, ec_base: float, ec_adapted: float) -> bool:
    """Whether ``rule`` accepts the adapted medians over the baseline's (module docstring)."""
    if rule == "combined":
        return combined_px(mvc_adapted, ec_adapted) < combined_px(mvc_base, ec_base)
    no_worse = mvc_adapted <= mvc_base and ec_adapted <= ec_base
    return no_worse and (mvc_adapted < mvc_base or ec_adapted < ec_base)


def guard_decision(
    holdout: Sequence[MatchPair], baseline: VFMOutput, adapted: VFMOutput, *, rule: GuardRule = "combined"
) -> GuardDecision:
    """Accept ``adapted`` by ``rule`` on the held-out median MVC and EC (module docstring)."""
    mvc_b, ec_b = holdout_residuals(holdout, baseline)
    mvc_a, ec_a = holdout_residuals(holdout, adapted)
    m_b, m_a, e_b, e_a = _median(mvc_b), _median(mvc_a), _median(ec_b), _median(ec_a)
    n = int(mvc_b.numel())
    medians = f"MVC {m_b:.3f} -> {m_a:.3f} px, EC {e_b:.3f} -> {e_a:.3f} px"
    worse = [name for name, b, a in (("MVC", m_b, m_a), ("EC", e_b, e_a)) if a > b]
    if n == 0 or any(np.isnan(v) for v in (m_b, m_a, e_b, e_a)):
        accepted, reason = False, "no held-out matches to compare on"
    elif rule == "combined":
        c_b, c_a = combined_px(m_b, e_b), combined_px(m_a, e_a)
        accepted = rule_accepts(rule, m_b, m_a, e_b, e_a)
        verdict = "improved" if accepted else "did not improve"
        if worse and not accepted:
            verdict += f", {' and '.join(worse)} got worse"
        reason = f"held-out sqrt(MVC * EC) {c_b:.3f} -> {c_a:.3f} px {verdict} ({medians})"
    elif rule_accepts(rule, m_b, m_a, e_b, e_a):
        accepted, reason = True, f"held-out median {medians}"
    else:
        accepted = False
        reason = (
            f"held-out median {' and '.join(worse)} got worse" if worse else "no held-out median improved"
        ) + f" ({medians})"
    logger.info("guard: %s (%s)", "accept" if accepted else "reject", reason)
    return GuardDecision(
        accepted=accepted,
        mvc_base=m_b,
        mvc_adapted=m_a,
        ec_base=e_b,
        ec_adapted=e_a,
        reason=reason,
        n_pairs=len(holdout),
        n_matches=n,
        rule=rule,
    )


def reference_agreement(
    cam_from_world: torch.Tensor, reference_cam_from_world: np.ndarray, indices: np.ndarray, threshold_deg: int
) -> float:
    """Pose AUC@``threshold_deg`` (DA3 protocol) of ``cam_from_world[indices]`` with the reference
    poses ``(R, 4, 4)`` of those views taken as GT."""
    from selfgeom.eval.pose import auc_key, evaluate_poses

    pred = cam_from_world.detach().double().cpu()[torch.as_tensor(indices, dtype=torch.long)]
    metrics = evaluate_poses(pred, reference_cam_from_world, thresholds_deg=(threshold_deg,))
    return float(metrics.auc[auc_key(threshold_deg)])


def reference_decision(
    reference_cam_from_world: np.ndarray,
    indices: np.ndarray,
    baseline: VFMOutput,
    adapted: VFMOutput,
    *,
    threshold_deg: int = 30,
    holdout: GuardDecision | None = None,
) -> GuardDecision:
    """Accept ``adapted`` iff its poses agree better with the reference's than the baseline's do
    (pose AUC@``threshold_deg`` on the registered views ``indices``, ties rejected). The held-out
    medians of ``holdout`` (if given) are recorded beside the verdict."""
    return _agreement_verdict(
        "reference", f"agreement with the COLMAP reference ({len(indices)} registered views, AUC@{threshold_deg})",
        reference_cam_from_world, indices, baseline, adapted, threshold_deg, holdout,
    )  # fmt: skip


def _agreement_verdict(
    signal: str,
    describe: str,
    reference_cam_from_world: np.ndarray,
    indices: np.ndarray,
    baseline: VFMOutput,
    adapted: VFMOutput,
    threshold_deg: int,
    holdout: GuardDecision | None,
    **extra: float,
) -> GuardDecision:
    """The :func:`_pose_verdict` of both models' agreement with one reference (``describe`` opens its reason)."""
    a_b = reference_agreement(baseline.cam_from_world, reference_cam_from_world, indices, threshold_deg)
    a_a = reference_agreement(adapted.cam_from_world, reference_cam_from_world, indices, threshold_deg)
    reason = f"{describe} {a_b:.3f} -> {a_a:.3f}"
    return _pose_verdict(signal, a_b, a_a, reason, len(indices), threshold_deg, holdout, **extra)


def _pose_verdict(
    signal: str,
    a_b: float,
    a_a: float,
    reason: str,
    n_views: int,
    threshold_deg: int,
    holdout: GuardDecision | None,
    **extra: float,
) -> GuardDecision:
    """A pose-agreement verdict (accept iff ``a_a > a_b``) with the held-out medians of ``holdout`` beside it."""
    fields = {
        "ref_auc_base": a_b,
        "ref_auc_adapted": a_a,
        "ref_registered": n_views,
        "ref_threshold_deg": threshold_deg,
    }
    return _verdict(signal, a_a > a_b, reason, holdout, **fields, **extra)


def _verdict(signal: str, accepted: bool, reason: str, holdout: GuardDecision | None, **fields: Any) -> GuardDecision:
    """A verdict of ``signal`` with the held-out medians of ``holdout`` (if any) recorded beside it."""
    logger.info("guard: %s (%s)", "accept" if accepted else "reject", reason)
    nan = float("nan")
    h = holdout
    return GuardDecision(
        accepted=accepted,
        mvc_base=nan if h is None else h.mvc_base,
        mvc_adapted=nan if h is None else h.mvc_adapted,
        ec_base=nan if h is None else h.ec_base,
        ec_adapted=nan if h is None else h.ec_adapted,
        reason=reason,
        n_pairs=0 if h is None else h.n_pairs,
        n_matches=0 if h is None else h.n_matches,
        signal=signal,
        **fields,
    )


def consensus_decision(
    refined_base: np.ndarray,
    refined_adapted: np.ndarray,
    indices: np.ndarray,
    baseline: VFMOutput,
    adapted: VFMOutput,
    *,
    min_consensus: float,
    threshold_deg: int = 30,
    holdout: GuardDecision | None = None,
) -> GuardDecision | None:
    """The bundle-adjustment consensus verdict, or None where the two adjustments disagree.

    ``refined_base`` / ``refined_adapted``: ``(R, 4, 4)`` poses of the views ``indices`` after
    triangulating and bundle-adjusting the scene's kept matches from the baseline's and from the
    adapted model's cameras (the export's refinement). Where both starts reach the same cameras (their
    mutual pose AUC@``threshold_deg`` at least ``min_consensus``) the matches alone determine them, so
    they serve as a reference that depends on neither model; the adapted model is accepted iff its
    poses agree with both adjustments better, on average, than the baseline's do (ties rejected).
    Where they disagree the matches do not pin the cameras down (a weak, sparse scene), and the
    caller's next signal decides. The medians of ``holdout`` (if given) are recorded beside the verdict.
    """
    mutual = reference_agreement(torch.as_tensor(refined_base), refined_adapted, np.arange(len(indices)), threshold_deg)
    if not mutual >= min_consensus:
        logger.info(
            "guard: the bundle adjustments from the two models' cameras disagree (AUC@%d %.3f < %.3f)",
            threshold_deg, mutual, min_consensus,
        )  # fmt: skip
        return None

    def agreement(out: VFMOutput) -> float:
        return 0.5 * sum(
            reference_agreement(out.cam_from_world, ref, indices, threshold_deg)
            for ref in (refined_base, refined_adapted)
        )

    a_b, a_a = agreement(baseline), agreement(adapted)
    reason = (
        f"agreement with the bundle adjustments of the matches ({len(indices)} views; the adjustments from either "
        f"model's cameras agree at AUC@{threshold_deg} {mutual:.3f}) {a_b:.3f} -> {a_a:.3f}"
    )
    return _pose_verdict("consensus", a_b, a_a, reason, len(indices), threshold_deg, holdout, consensus_auc=mutual)


def support_decision(
    refined: np.ndarray,
    indices: np.ndarray,
    baseline: VFMOutput,
    adapted: VFMOutput,
    *,
    observations_base: int,
    observations_adapted: int,
    threshold_deg: int = 30,
    holdout: GuardDecision | None = None,
) -> GuardDecision:
    """The verdict where the two bundle adjustments end in different cameras: ``refined`` ``(R, 4, 4)``
    is the one that kept more observations of the scene's matches within the final limits (the
    adapted model's start iff ``observations_adapted > observations_base``), which lies in the better
    basin (COLMAP, too, keeps its largest model) and is the reference; ``adapted`` is accepted iff its
    poses agree better with it (pose AUC@``threshold_deg`` on the views ``indices`` that adjustment
    refined; ties rejected). The better basin does not make its start the better model: an adjustment
    from the baseline's cameras may keep more observations and still end nearer the adapted model's poses."""
    start = "adapted" if observations_adapted > observations_base else "baseline"
    describe = (
        f"agreement with the bundle adjustment of the matches from the {start} cameras, which kept more "
        f"observations ({observations_base} from the baseline's, {observations_adapted} from the adapted's; "
        f"{len(indices)} views)"
    )
    counts = {"ba_observations_base": observations_base, "ba_observations_adapted": observations_adapted}
    return _agreement_verdict(
        "support", describe, refined, indices, baseline, adapted, threshold_deg, holdout, **counts
    )
