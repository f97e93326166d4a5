"""The objective's ceiling: the Self-Geometry objective optimised over free per-view parameters.

TTA can only move a model's predictions as far as its LoRA reaches. :func:`optimise_free_parameters`
removes the network: it starts from the baseline predictions and optimises, for every view, a pose
correction (axis-angle and translation, left-multiplied: ``cam_from_world = exp(xi) @ T_base``;
view 0 stays fixed, which fixes the gauge), a log focal correction (``fx``, ``fy`` scaled alike,
principal point fixed) and a per-pixel log-depth correction, with the same terms, Huber deltas,
DWA and Gradient Disentanglement as :class:`~selfgeom.tta.objectives.SelfGeometry`, on every
training pair of all views at once. What it reaches is how much the objective itself can improve
on the baseline (the "free-parameter bound" row of ``benchmarks/bench_quality.py``).

A local optimiser started at the baseline stays in the baseline's basin when its poses are tens of
degrees off, while a model whose cameras are solved from its own features (sg-tiny) can leave it.
:func:`best_of_starts` therefore refines every candidate start (the baseline, the adapted model's
prediction, ...) and keeps the one the objective prefers, chosen without GT by the geometric mean
of the median MVC and EC residuals of all training matches.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from typing import Any, Literal

import torch
from torch import nn

from selfgeom.errors import ConfigError
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.models.base import ModelInput, VFMOutput
from selfgeom.schemas.config import StageConfig
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.dwa import DynamicWeightAveraging
from selfgeom.tta.gd import per_loss_gradients, unflatten
from selfgeom.tta.guard import combined_px, holdout_residuals
from selfgeom.tta.objectives import Batch, BatchPair, MatchPair, SelfGeometry, TTAContext, TTAScene

logger = logging.getLogger(__name__)

__all__ = [
    "FreeParameterConfig",
    "FreeParameterResult",
    "FreeParameters",
    "StartsResult",
    "best_of_starts",
    "match_consistency_px",
    "optimise_free_parameters",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class FreeParameterConfig(StageConfig):
    """How the free per-view parameters are optimised."""

    optimizer: Literal["lbfgs", "adam"] = "lbfgs"
    """``lbfgs``: L-BFGS with a strong-Wolfe line search on the weighted sum of the terms (their
    ``lambda``; no DWA or GD, which act on gradients, not on the objective): what the objective
    itself reaches. ``adam``: the TTA loop's update rule (DWA weights, Gradient Disentanglement,
    Adam with cosine decay to 1 % of ``lr``), for comparison with a first-order optimiser."""
    steps: int = 300
    """L-BFGS iterations (over all rounds), or Adam steps."""
    rounds: int = 4
    """L-BFGS only: the MVC / EC Huber deltas stay fixed within a round (a line search needs one fixed
    objective). With the TTA's ``delta_mode="reestimate"`` each round starts with deltas from the
    current prediction's residuals (iteratively reweighted, so the deltas follow the residuals as in
    the TTA loop); with ``"baseline"`` they are the baseline's throughout."""
    lr: float = 2e-3
    """Adam's step size of every parameter group: radians, scene units (view 0's median depth is
    about 1), log focal and log depth alike (L-BFGS starts at 1 and searches along its lines)."""
    optimise_pose: bool = True
    optimise_focal: bool = True
    optimise_depth: bool = True

    def validate(self) -> None:
        if self.steps < 1 or self.lr <= 0 or not 1 <= self.rounds <= self.steps:
            raise ConfigError(
                f"FreeParameterConfig: need steps >= 1, lr > 0 and 1 <= rounds <= steps, got {self.steps}, "
                f"{self.lr}, {self.rounds}"
            )
        if not (self.optimise_pose or self.optimise_focal or self.optimise_depth):
            raise ConfigError("FreeParameterConfig: optimise at least one of pose, focal, depth")


class FreeParameters(nn.Module):
    """Per-view corrections of a baseline prediction; :meth:`forward` gives the corrected prediction."""

    def __init__(self, baseline: VFMOutput) -> None:
        super().__init__()
        n, h, w = baseline.depth.shape
        dtype = baseline.depth.dtype
        self.register_buffer("cam_base", baseline.cam_from_world.detach().clone())
        self.register_buffer("K_base", baseline.K.detach().clone())
        self.register_buffer("depth_base", baseline.depth.detach().clone())
        self.register_buffer("conf_base", baseline.depth_conf.detach().clone())
        self.xi = nn.Parameter(torch.zeros(n - 1, 6, dtype=dtype))
        self.log_focal = nn.Parameter(torch.zeros(n, dtype=dtype))
        self.log_depth = nn.Parameter(torch.zeros(n, h, w, dtype=dtype))

    def forward(self) -> VFMOutput:
        n = self.depth_base.shape[0]
        delta = torch.eye(4, dtype=self.xi.dtype, device=self.xi.device).repeat(n, 1, 1)
        rot = axis_angle_to_rotmat(self.xi[:, :3])
        delta = torch.cat(
            [delta[:1], torch.cat([torch.cat([rot, self.xi[:, 3:, None]], dim=-1), delta[1:, 3:]], dim=-2)]
        )
        scale = torch.ones_like(self.K_base)
        scale[:, :2, :2] = self.log_focal.exp()[:, None, None]
        return VFMOutput(
            cam_from_world=delta @ self.cam_base,
            K=self.K_base * scale,
            depth=self.depth_base * self.log_depth.exp(),
            depth_conf=self.conf_base,
        )


@dataclasses.dataclass
class FreeParameterResult:
    """The optimised prediction, the objective's metric before and after, and per-step logs."""

    prediction: VFMOutput
    metric_start: float
    metric_end: float
    history: list[dict[str, Any]]


def _all_pairs_batch(scene: TTAScene, inputs: ModelInput, pairs: Sequence[MatchPair]) -> Batch:
    bp = []
    for p in pairs:
        bp.append(BatchPair(src=p.j, uv_tgt=p.uv_i, uv_src=p.uv_j, keep=p.keep, tgt=p.i))
        bp.append(BatchPair(src=p.i, uv_tgt=p.uv_j, uv_src=p.uv_i, keep=p.keep, tgt=p.j))
    return Batch(iteration=0, views=tuple(range(inputs.n_views)), inputs=inputs, images=scene.images, pairs=tuple(bp))


def optimise_free_parameters(
    inputs: ModelInput,
    scene: TTAScene,
    baseline: VFMOutput,
    tta: TTAConfig,
    config: FreeParameterConfig,
    *,
    pairs: Sequence[MatchPair] | None = None,
    start: VFMOutput | None = None,
) -> FreeParameterResult:
    """Optimise :class:`FreeParameters` with ``tta``'s Self-Geometry terms on ``pairs`` (default:
    every usable pair of ``scene``) of all views; the photometric, smoothness and baseline-depth
    terms act on view 0 (the batch's target), as in the TTA loop. The corrections apply to
    ``start`` (default: ``baseline``); the terms' baseline (Huber deltas, baseline-depth term) stays
    ``baseline``."""
    train = [p for p in (scene.pairs if pairs is None else pairs) if bool(p.keep.any())]
    model = FreeParameters(baseline if start is None else start)
    params = [
        p
        for p, on in ((model.xi, config.optimise_pose), (model.log_focal, config.optimise_focal),
                      (model.log_depth, config.optimise_depth))
        if on
    ]  # fmt: skip
    if config.optimizer == "lbfgs":
        # a line search needs one fixed objective: the filter stage's matches, not a re-filter per evaluation
        tta = tta.replace(refilter=False)
    objective = SelfGeometry(tta)  # scores the start and the end (and drives Adam)
    ctx = TTAContext(
        adapter=None,  # type: ignore[arg-type]  # the objective reads only the baseline and the pairs
        inputs=inputs,
        scene=scene,
        config=tta,
        baseline=baseline,
        params=params,
        train_pairs=tuple(train),
        target=0,
    )
    objective.setup(ctx)
    batch = _all_pairs_batch(scene, inputs, train)
    dwa = DynamicWeightAveraging(
        objective.loss_names(), temperature=tta.dwa.temperature, ratio_clamp=tta.dwa.ratio_clamp,
        enabled=tta.dwa.enabled,
    )  # fmt: skip
    history: list[dict[str, Any]] = []
    metric_start = objective.metric(objective.losses(ctx, batch, model()))
    if config.optimizer == "lbfgs":
        reestimate = tta.losses.delta_mode == "reestimate"
        # with fixed deltas the objective's own (the baseline's, from setup) serve every round
        fixed = SelfGeometry(tta.replace(losses={"delta_mode": "baseline"})) if reestimate else objective
        for r in range(config.rounds):
            if reestimate:
                with torch.no_grad():
                    fixed.fix_deltas(train, model(), source=f"round {r} of the free-parameter bound")
            steps = config.steps // config.rounds + (r < config.steps % config.rounds)
            _lbfgs(fixed, ctx, batch, model, params, steps, history, round_index=r)
    else:
        _adam(objective, ctx, batch, model, params, config, dwa, history)
    with torch.no_grad():
        final = model()
        metric_end = objective.metric(objective.losses(ctx, batch, final))
    detached = VFMOutput(*(t.detach() for t in (final.cam_from_world, final.K, final.depth, final.depth_conf)))
    return FreeParameterResult(prediction=detached, metric_start=metric_start, metric_end=metric_end, history=history)


def _total(objective: SelfGeometry, terms_values: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.stack([objective.weight_of(k) * v for k, v in terms_values.items()]).sum()


def _lbfgs(
    objective: SelfGeometry,
    ctx: TTAContext,
    batch: Batch,
    model: FreeParameters,
    params: list[nn.Parameter],
    steps: int,
    history: list[dict[str, Any]],
    *,
    round_index: int,
) -> None:
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=steps, history_size=50, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad(set_to_none=True)
        terms = objective.losses(ctx, batch, model())
        total = _total(objective, terms.values)
        if not bool(torch.isfinite(total)):
            raise FloatingPointError("non-finite objective")
        total.backward()
        history.append(
            {
                "step": len(history),
                "round": round_index,
                "metric": objective.metric(terms),
                "total": float(total.detach()),
                "delta_mvc": terms.logs["delta_mvc"],
                "delta_ec": terms.logs["delta_ec"],
            }
        )
        return total.detach()

    try:
        opt.step(closure)
    except FloatingPointError:  # the line search left the valid region: keep what the last good step gave
        logger.warning("free-parameter bound: non-finite objective after %d evaluations", len(history))


def _adam(
    objective: SelfGeometry,
    ctx: TTAContext,
    batch: Batch,
    model: FreeParameters,
    params: list[nn.Parameter],
    config: FreeParameterConfig,
    dwa: DynamicWeightAveraging,
    history: list[dict[str, Any]],
) -> None:
    opt = torch.optim.Adam(params, lr=config.lr)
    for step in range(config.steps):
        for group in opt.param_groups:
            group["lr"] = config.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * step / config.steps)))
        terms = objective.losses(ctx, batch, model())
        metric = objective.metric(terms)
        if terms.skip is not None or not all(bool(torch.isfinite(v)) for v in terms.values.values()):
            logger.warning("free-parameter bound stopped at step %d: %s", step, terms.skip or "non-finite loss")
            break
        weights = dwa.weights()
        grads = per_loss_gradients(objective.gradient_losses(terms, weights), params)
        g, logs = objective.combine(grads, weights)
        for p, gp in zip(params, unflatten(g, params), strict=True):
            p.grad = gp.clone()
        opt.step()
        opt.zero_grad(set_to_none=True)
        dwa.update({k: float(v.detach()) for k, v in terms.values.items()})
        history.append({"step": step, "metric": metric, **terms.logs, **logs})


def match_consistency_px(pairs: Sequence[MatchPair], pred: VFMOutput) -> float:
    """``sqrt(median MVC * median EC)`` (px) of the kept matches of ``pairs`` under ``pred``: the
    GT-free score by which :func:`best_of_starts` compares refined starts (lower is better)."""
    mvc, ec = holdout_residuals(pairs, pred)
    keep = torch.cat([p.keep.to(torch.bool).cpu() for p in pairs]) if pairs else torch.zeros(0, dtype=torch.bool)
    if not bool(keep.any()):
        return math.inf
    return combined_px(float(mvc[keep].median()), float(ec[keep].median()))


@dataclasses.dataclass
class StartsResult:
    """Each start's refined result and consistency; ``chosen`` names the kept one."""

    chosen: str
    results: dict[str, FreeParameterResult]
    consistency_px: dict[str, float]

    @property
    def best(self) -> FreeParameterResult:
        return self.results[self.chosen]


def best_of_starts(
    inputs: ModelInput,
    scene: TTAScene,
    baseline: VFMOutput,
    tta: TTAConfig,
    config: FreeParameterConfig,
    starts: dict[str, VFMOutput],
) -> StartsResult:
    """Refine every start of ``starts`` (name -> prediction of all views) with
    :func:`optimise_free_parameters` and keep the one with the lowest :func:`match_consistency_px`
    on the usable pairs (ties: the first)."""
    if not starts:
        raise ConfigError("best_of_starts: give at least one start")
    train = [p for p in scene.pairs if bool(p.keep.any())]
    results, scores = {}, {}
    for name, start in starts.items():
        results[name] = optimise_free_parameters(inputs, scene, baseline, tta, config, pairs=train, start=start)
        scores[name] = match_consistency_px(train, results[name].prediction)
    chosen = min(scores, key=lambda k: scores[k])
    logger.info("free-parameter bound: start %s kept (%s)", chosen, {k: round(v, 3) for k, v in scores.items()})
    return StartsResult(chosen=chosen, results=results, consistency_px=scores)
