"""No-regression guard (beyond the paper): held-out pairs decide whether the adapted model is used.

Before adaptation :func:`split_holdout_pairs` sets aside a seeded share of whole usable pairs; their
matches never enter training. After adaptation :func:`guard_decision` compares the baseline and the
adapted all-view predictions on *every* match of those pairs (the raw matches, not the filter
stage's survivors: the filter thresholds come from the baseline's own residuals, so its survivors
would favour the baseline; the medians are robust to the outliers instead). Per match, with view
``i`` as target and ``j`` as source (the stored order):

- MVC px: ``uv_j`` lifted with ``D_j`` (bilinear at ``uv_j``) and reprojected into ``i``, distance to
  ``uv_i`` (``inf`` if the depth is invalid or the point lands behind camera ``i``);
- EC px: ``sqrt(Sampson)`` under ``F_{i<-j}`` of the predicted cameras.

The adapted model is accepted iff neither median gets worse and at least one gets strictly better.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from selfgeom.errors import ShapeError
from selfgeom.geometry.epipolar import fundamental_from_poses
from selfgeom.matching.filtering import ec_residuals, mvc_residuals, sample_depth
from selfgeom.models.base import VFMOutput
from selfgeom.tta.objectives import MatchPair

logger = logging.getLogger(__name__)

__all__ = ["GuardDecision", "guard_decision", "holdout_residuals", "split_holdout_pairs"]


def split_holdout_pairs(
    pairs: Sequence[MatchPair], fraction: float, seed: int, *, min_pairs: int = 3
) -> tuple[list[MatchPair], list[MatchPair]]:
    """``(train, holdout)``: ``max(1, round(fraction * n))`` whole pairs held out, chosen by a seeded
    permutation of the pairs sorted by ``(i, j)``; nothing is held out when ``n < min_pairs``.
    Both lists keep the ``(i, j)`` order."""
    ordered = sorted(pairs, key=lambda p: (p.i, p.j))
    n = len(ordered)
    if n < min_pairs:
        return ordered, []
    k = min(n - 1, max(1, round(fraction * n)))
    chosen = set(np.random.default_rng(seed).permutation(n)[:k].tolist())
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
    """The guard's verdict and the held-out medians it was based on (px; ``nan`` without matches)."""

    accepted: bool
    mvc_base: float
    mvc_adapted: float
    ec_base: float
    ec_adapted: float
    reason: str
    n_pairs: int = 0
    n_matches: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _median(x: torch.Tensor) -> float:
    x = x[~torch.isnan(x)]
    return float("nan") if x.numel() == 0 else float(x.median())


def guard_decision(holdout: Sequence[MatchPair], baseline: VFMOutput, adapted: VFMOutput) -> GuardDecision:
    """Accept ``adapted`` iff its held-out median MVC and EC are both <= the baseline's and one is <."""
    mvc_b, ec_b = holdout_residuals(holdout, baseline)
    mvc_a, ec_a = holdout_residuals(holdout, adapted)
    m_b, m_a, e_b, e_a = _median(mvc_b), _median(mvc_a), _median(ec_b), _median(ec_a)
    n = int(mvc_b.numel())
    if n == 0 or any(np.isnan(v) for v in (m_b, m_a, e_b, e_a)):
        accepted, reason = False, "no held-out matches to compare on"
    elif m_a <= m_b and e_a <= e_b and (m_a < m_b or e_a < e_b):
        accepted, reason = True, f"held-out median MVC {m_b:.3f} -> {m_a:.3f} px, EC {e_b:.3f} -> {e_a:.3f} px"
    else:
        accepted = False
        worse = [name for name, b, a in (("MVC", m_b, m_a), ("EC", e_b, e_a)) if a > b]
        reason = (
            f"held-out median {' and '.join(worse)} got worse" if worse else "no held-out median improved"
        ) + f" (MVC {m_b:.3f} -> {m_a:.3f} px, EC {e_b:.3f} -> {e_a:.3f} px)"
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
    )
