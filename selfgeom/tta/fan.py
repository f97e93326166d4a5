"""Frame Angular-Neighbor (FAN, paper Sec. FAN): SO(3) bins, Geometry-Rich View selection (GRV)
and Angular-Neighbor Sampling (ANS).

Angles: ``theta_ij = acos((tr(R_i R_j^T) - 1) / 2)`` in ``[0, pi]`` (evaluated with
:func:`selfgeom.geometry.so3.geodesic_angle_rad`, float64). ``R`` are the ``cam_from_world``
rotations ``[:, :3, :3]``; ``theta_ij`` does not change when the world frame does
(``R_i Q (R_j Q)^T = R_i R_j^T``), so any model's reference frame gives the same bins.

Bins: ``[0, pi]`` is cut into ``B = ceil(pi / w)`` half-open intervals ``[b w, (b + 1) w)`` of
width ``w`` (the last one ends at ``pi``, closed): 15 deg -> 12 bins, 30 deg -> 6, 45 deg -> 4
(the paper's ablation table says "15 deg (9 bins)", which does not cover ``[0, pi]``; we cover
it). An angle within 1e-6 rad (6e-5 deg) below a boundary counts as on it, so rotations of
exactly ``k w`` built in float32 land in bin ``k`` despite rounding.

GRV (:func:`grv_select`): for every candidate target ``v`` the other views are binned by their
angle to ``v``; the candidates with the most active (non-empty) bins form ``V``; the target is the
one in ``V`` with the largest bin entropy ``H(v) = -sum_b p_b log p_b`` (natural log,
``p_b = n_b / (N - 1)``). Ties, after a 1e-12 tolerance on ``H``, go to the lowest index, so the
choice is deterministic (all views in one bin, two views, identical rotations: view 0).

ANS (:class:`AngularNeighborSampler`), our definition (the paper says only "samples source views
from each SO(3) bin"): each active bin ``b`` of the target lists its members in the configured
order (``sequential``: by angle to the target, then index; ``asc_matches`` / ``desc_matches``: by
the number of filtered matches with the target, then angle, then index; ``random``: a seeded
permutation fixed at construction). Iteration ``t`` takes ``k_b`` consecutive members of every
bin, cycling: ``members[(t * k_b + m) mod L_b]`` for ``m < k_b``, with ``k_b = min(views_per_bin,
L_b)``. So an iteration uses ``1 + sum_b min(views_per_bin, L_b)`` views (at most
``1 + active_bins * views_per_bin``), target first, then sources by bin (nearest bin first), and
any ``ceil(L_b / k_b)`` consecutive iterations use every member of bin ``b``: over the run all
views are used. ``sample`` is a pure function of ``t``, so resuming needs only the target and the
rotations (:meth:`AngularNeighborSampler.state_dict`).

``max_views`` caps the views per iteration: bins are filled nearest first and the farthest bins
are dropped (the last kept one may take fewer than ``views_per_bin``). Far bins are dropped
because views at large angles to the target share the fewest matches with it, and MVC/EC only
supervise target-source matches (SIFT on 70 pairs of 5 synthetic ``demo`` scenes, by GT angle:
15-30 deg 92 matches per pair, 30-45 deg 68, 45-90 deg 23, 90-180 deg 5). Views only in dropped
bins are never sampled (:attr:`AngularNeighborSampler.unused_views` lists them). Beyond the paper,
``min_source_matches`` also keeps out views sharing too few filtered matches with the target.

Target modes (``FANConfig.target``): ``grv`` (paper: GRV once on the baseline rotations),
``fixed0`` (view 0), ``dynamic`` (GRV re-run on the adapting model's rotations of all views: the
loop calls :meth:`AngularNeighborSampler.retarget`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from selfgeom.errors import BadInputError, ConfigError, GeometryError, ShapeError
from selfgeom.geometry.checks import check_tensor
from selfgeom.geometry.so3 import geodesic_angle_rad
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = [
    "AngularNeighborSampler",
    "FANConfig",
    "GRVResult",
    "SourceOrder",
    "TargetMode",
    "grv_select",
    "num_bins",
    "relative_angles_rad",
    "resolve_target",
    "so3_bins",
]

_BOUNDARY_TOL_RAD = 1e-6
_ENTROPY_TOL = 1e-12
_STATE_VERSION = 1

TargetMode = Literal["grv", "fixed0", "dynamic"]
SourceOrder = Literal["sequential", "asc_matches", "desc_matches", "random"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class FANConfig(StageConfig):
    """View selection and sampling of the TTA loop (rules in the module docstring)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "bin30": {"bin_width_deg": 30.0},
        "bin45": {"bin_width_deg": 45.0},
        "fixed-target": {"target": "fixed0"},
        "dynamic-target": {"target": "dynamic"},
        "order-asc": {"order": "asc_matches"},
        "order-desc": {"order": "desc_matches"},
    }

    bin_width_deg: float = 15.0
    """Width of the SO(3) angle bins over [0, 180] deg."""
    target: TargetMode = "grv"
    """Target view: GRV once on the baseline (paper), view 0, or GRV re-run each iteration."""
    order: SourceOrder = "sequential"
    """Order in which each bin's views are cycled through."""
    views_per_bin: int = 1
    """Source views taken from every active bin per iteration."""
    max_views: int | None = None
    """Cap on views per iteration, target included (None: no cap; far bins are dropped first)."""
    min_source_matches: int = 0
    """Beyond the paper: only views sharing at least this many filtered matches with the target
    are sampled as sources (0: every view, as the paper). A source without matches to the target
    gives MVC/EC nothing to supervise, and its iteration is skipped."""

    def validate(self) -> None:
        if not 0.0 < self.bin_width_deg <= 180.0:
            raise ConfigError(f"FANConfig.bin_width_deg must be in (0, 180], got {self.bin_width_deg}")
        if self.views_per_bin < 1:
            raise ConfigError(f"FANConfig.views_per_bin must be >= 1, got {self.views_per_bin}")
        if self.min_source_matches < 0:
            raise ConfigError(f"FANConfig.min_source_matches must be >= 0, got {self.min_source_matches}")
        if self.max_views is not None and self.max_views < 2:
            raise ConfigError(f"FANConfig.max_views must be >= 2 (target + one source) or None, got {self.max_views}")

    @property
    def bin_width_rad(self) -> float:
        return math.radians(self.bin_width_deg)


def num_bins(bin_width_rad: float) -> int:
    """``B = ceil(pi / w)`` bins cover ``[0, pi]`` (a ratio within 1e-9 of an integer counts as it)."""
    if not (math.isfinite(bin_width_rad) and 0.0 < bin_width_rad <= math.pi + 1e-12):
        raise ConfigError(f"bin width must be in (0, pi] rad, got {bin_width_rad}")
    return max(1, math.ceil(math.pi / bin_width_rad - 1e-9))


def _check_rotations(R: torch.Tensor) -> torch.Tensor:
    """``R`` ``(N, 3, 3)`` as float64; ShapeError on shape, GeometryError on non-finite values."""
    check_tensor("R", R, (3, 3))
    if R.ndim != 3:
        raise ShapeError(f"R must be (N, 3, 3), got {tuple(R.shape)}")
    if not bool(torch.isfinite(R).all()):
        raise GeometryError("rotations contain NaN or inf")
    return R.detach().to(torch.float64)


def relative_angles_rad(R: torch.Tensor) -> torch.Tensor:
    """``(N, N)`` float64 geodesic angles ``theta_ij`` in ``[0, pi]`` of rotations ``R`` ``(N, 3, 3)``;
    symmetric with a zero diagonal."""
    R64 = _check_rotations(R)
    theta = geodesic_angle_rad(R64[:, None], R64[None, :])
    theta = 0.5 * (theta + theta.T)  # exact symmetry, so both orders bin alike
    return theta.fill_diagonal_(0.0)


def _bin_index(theta: torch.Tensor, bin_width_rad: float) -> torch.Tensor:
    b = torch.floor((theta + _BOUNDARY_TOL_RAD) / bin_width_rad).long()
    return b.clamp(0, num_bins(bin_width_rad) - 1)


def so3_bins(R: torch.Tensor, target: int, bin_width_rad: float) -> torch.Tensor:
    """Bin of every view's angle to ``target``: ``(N,)`` int64 in ``[0, B)``, ``-1`` for the target."""
    theta = relative_angles_rad(R)
    target = _check_target(target, theta.shape[0])
    bins = _bin_index(theta[target], bin_width_rad)
    bins[target] = -1
    return bins


def _check_target(target: int, n: int) -> int:
    if isinstance(target, bool) or not isinstance(target, (int, np.integer)) or not 0 <= int(target) < n:
        raise BadInputError(f"target view {target!r} is not in [0, {n})")
    return int(target)


@dataclasses.dataclass(frozen=True, eq=False)
class GRVResult:
    """GRV over all candidates: ``bin_counts`` ``(N, B)`` int64 (row ``v``: sources per bin when
    ``v`` is the target), ``active_bins`` ``(N,)`` int64, ``entropy`` ``(N,)`` float64 (nats),
    ``angles_rad`` ``(N, N)`` float64; ``candidates`` maximise ``active_bins``."""

    target: int
    candidates: tuple[int, ...]
    active_bins: torch.Tensor
    entropy: torch.Tensor
    bin_counts: torch.Tensor
    angles_rad: torch.Tensor
    bin_width_rad: float

    def bins(self, target: int | None = None) -> torch.Tensor:
        """``(N,)`` bin of each view w.r.t. ``target`` (default: the chosen one), ``-1`` for it."""
        t = self.target if target is None else _check_target(target, self.angles_rad.shape[0])
        b = _bin_index(self.angles_rad[t], self.bin_width_rad)
        b[t] = -1
        return b


def grv_select(R: torch.Tensor, bin_width_rad: float) -> GRVResult:
    """Geometry-Rich View selection on rotations ``R`` ``(N, 3, 3)`` (rules in the module docstring).

    Raises:
        GeometryError: fewer than two views (no source view to bin).
    """
    theta = relative_angles_rad(R)
    n = theta.shape[0]
    if n < 2:
        raise GeometryError(f"FAN needs at least 2 views (a target and a source), got {n}")
    n_bins = num_bins(bin_width_rad)
    bins = _bin_index(theta, bin_width_rad)  # (N, N): row v = bins of every view w.r.t. v
    off_diag = ~torch.eye(n, dtype=torch.bool)
    counts = torch.zeros(n, n_bins, dtype=torch.int64)
    counts.scatter_add_(1, bins, off_diag.long())
    active = (counts > 0).sum(dim=1)
    p = counts.double() / (n - 1)
    entropy = -torch.where(counts > 0, p * torch.log(p.clamp_min(1e-300)), torch.zeros_like(p)).sum(dim=1)
    entropy = entropy + 0.0  # -0.0 -> 0.0
    candidates = torch.nonzero(active == active.max()).flatten()
    best = entropy[candidates].max()
    target = int(candidates[entropy[candidates] >= best - _ENTROPY_TOL][0])
    logger.debug(
        "GRV: target %d of %d views, %d active bins, entropy %.4f", target, n, int(active[target]), float(best)
    )
    return GRVResult(
        target=target,
        candidates=tuple(int(c) for c in candidates),
        active_bins=active,
        entropy=entropy,
        bin_counts=counts,
        angles_rad=theta,
        bin_width_rad=float(bin_width_rad),
    )


def resolve_target(R: torch.Tensor, config: FANConfig) -> int:
    """The initial target view of ``config.target``: view 0 for ``fixed0``, else GRV on ``R``."""
    if config.target == "fixed0":
        if _check_rotations(R).shape[0] < 2:
            raise GeometryError(f"FAN needs at least 2 views, got {R.shape[0]}")
        return 0
    return grv_select(R, config.bin_width_rad).target


class AngularNeighborSampler:
    """Angular-Neighbor Sampling around a target view (rules in the module docstring).

    Args:
        R: ``(N, 3, 3)`` rotations of all views (baseline ``cam_from_world[:, :3, :3]``).
        target: the target view index.
        config: bin width, order, views per bin, cap.
        match_counts: ``(N, N)`` filtered match counts between views (needed by the
            ``asc_matches`` / ``desc_matches`` orders; only the target's row is used).
        seed: seed of the ``random`` order's per-bin permutations.

    Attributes (after construction and every :meth:`retarget`): ``target``; ``angles_rad`` ``(N,)``
    and ``view_bins`` ``(N,)`` (``-1`` for the target) of every view w.r.t. the target;
    ``unused_views``, the views that ``max_views`` or ``min_source_matches`` keep out.
    """

    def __init__(
        self,
        R: torch.Tensor,
        target: int,
        config: FANConfig,
        match_counts: np.ndarray | torch.Tensor | None = None,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.seed = int(seed)
        R64 = _check_rotations(R)
        n = R64.shape[0]
        if n < 2:
            raise GeometryError(f"FAN needs at least 2 views (a target and a source), got {n}")
        if (config.order in ("asc_matches", "desc_matches") or config.min_source_matches > 0) and match_counts is None:
            raise ConfigError(f"FANConfig order={config.order!r} / min_source_matches need match_counts (N, N)")
        if match_counts is not None:
            mc = np.asarray(match_counts.cpu() if isinstance(match_counts, torch.Tensor) else match_counts)
            if mc.shape != (n, n) or not np.issubdtype(mc.dtype, np.number) or not np.isfinite(mc).all():
                raise ShapeError(f"match_counts must be a finite ({n}, {n}) array, got {mc.shape} {mc.dtype}")
            self._match_counts: np.ndarray | None = mc.astype(np.int64)
        else:
            self._match_counts = None
        self._set(R64, target)

    # ---- construction of the bins -------------------------------------------------------------

    def _set(self, R64: torch.Tensor, target: int) -> None:
        n = R64.shape[0]
        self._R = R64.clone()
        self.target = _check_target(target, n)
        theta = relative_angles_rad(R64)[self.target]
        bins = _bin_index(theta, self.config.bin_width_rad)
        bins[self.target] = -1
        self.angles_rad = theta
        self.view_bins = bins
        eligible = self._eligible_sources(n)
        members: list[tuple[int, list[int]]] = []
        for b in sorted({int(bins[v]) for v in eligible}):
            views = [v for v in eligible if int(bins[v]) == b]
            members.append((b, self._ordered(b, views, theta)))
        budget = (self.config.max_views - 1) if self.config.max_views is not None else None
        plan: list[tuple[int, list[int], int]] = []
        for b, views in members:
            take = min(self.config.views_per_bin, len(views))
            if budget is not None:
                take = min(take, budget)
                budget -= take
            if take > 0:
                plan.append((b, views, take))
        self._plan = plan
        used = {v for _, views, _ in plan for v in views}
        self.unused_views: tuple[int, ...] = tuple(v for v in range(n) if v != self.target and v not in used)
        if self.unused_views:
            logger.info(
                "ANS: views %s are not sampled around target %d (max_views=%s, min_source_matches=%d)",
                list(self.unused_views),
                self.target,
                self.config.max_views,
                self.config.min_source_matches,
            )

    def _eligible_sources(self, n: int) -> list[int]:
        """Views that may be sampled as sources: all but the target, less those sharing fewer than
        ``min_source_matches`` matches with it (all of them again if that leaves none)."""
        others = [v for v in range(n) if v != self.target]
        k = self.config.min_source_matches
        if k == 0 or self._match_counts is None:
            return others
        kept = [v for v in others if int(self._match_counts[self.target, v]) >= k]
        if not kept:
            logger.warning("ANS: no view shares >= %d matches with target %d; sampling all views", k, self.target)
            return others
        return kept

    def _ordered(self, b: int, views: list[int], theta: torch.Tensor) -> list[int]:
        order = self.config.order
        if order == "random":
            rng = np.random.default_rng([self.seed, self.target, b])
            return [views[k] for k in rng.permutation(len(views))]
        ang = [float(theta[v]) for v in views]
        if order == "sequential":
            keys = [(a, v) for a, v in zip(ang, views, strict=True)]
        else:
            row = np.zeros(self.n_views, np.int64) if self._match_counts is None else self._match_counts[self.target]
            sign = 1 if order == "asc_matches" else -1
            keys = [(sign * int(row[v]), a, v) for a, v in zip(ang, views, strict=True)]
        return [k[-1] for k in sorted(keys)]

    # ---- public API ---------------------------------------------------------------------------

    @property
    def n_views(self) -> int:
        return int(self._R.shape[0])

    @property
    def bins(self) -> list[tuple[int, tuple[int, ...]]]:
        """The sampled bins, nearest first: ``(bin index, members in cycling order)``."""
        return [(b, tuple(views)) for b, views, _ in self._plan]

    @property
    def views_per_iteration(self) -> int:
        """Views returned by every :meth:`sample` call, target included."""
        return 1 + sum(take for _, _, take in self._plan)

    def sample(self, iteration: int) -> list[int]:
        """Views of iteration ``iteration`` (>= 0): the target first, then sources nearest bin first."""
        if isinstance(iteration, bool) or not isinstance(iteration, (int, np.integer)) or iteration < 0:
            raise BadInputError(f"iteration must be an int >= 0, got {iteration!r}")
        out = [self.target]
        for _, views, take in self._plan:
            start = int(iteration) * take
            out.extend(views[(start + m) % len(views)] for m in range(take))
        return out

    def retarget(self, R: torch.Tensor) -> int:
        """Dynamic GRV: re-run GRV on the current rotations ``R`` ``(N, 3, 3)`` of all views, rebin
        around the new target and return it (the cycle position stays a function of the iteration)."""
        R64 = _check_rotations(R)
        if R64.shape[0] != self.n_views:
            raise ShapeError(f"retarget needs rotations of all {self.n_views} views, got {tuple(R.shape)}")
        new = grv_select(R64, self.config.bin_width_rad).target
        if new != self.target:
            logger.debug("dynamic GRV: target %d -> %d", self.target, new)
        self._set(R64, new)
        return new

    def state_dict(self) -> dict[str, Any]:
        """JSON-ready state: target, rotations (float64 lists), config, seed."""
        return {
            "version": _STATE_VERSION,
            "target": self.target,
            "rotations": self._R.tolist(),
            "config": self.config.to_dict(),
            "seed": self.seed,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` taken from a sampler built with the same config and seed."""
        if state.get("version") != _STATE_VERSION:
            raise ConfigError(f"sampler state version {state.get('version')!r} != {_STATE_VERSION}")
        if state.get("config") != self.config.to_dict() or state.get("seed") != self.seed:
            raise ConfigError("sampler state was saved with another FANConfig or seed")
        R64 = torch.tensor(state["rotations"], dtype=torch.float64)
        if tuple(R64.shape) != (self.n_views, 3, 3):
            raise ShapeError(f"sampler state has rotations {tuple(R64.shape)}, expected ({self.n_views}, 3, 3)")
        self._set(R64, int(state["target"]))
