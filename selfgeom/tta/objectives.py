"""What the TTA loop optimises: the :class:`Objective` protocol and the Self-Geometry objective.

The loop (:mod:`selfgeom.tta.loop`) owns everything shared by TTA methods: LoRA injection, view
sampling, the forward, DWA, per-loss gradients, clipping, AdamW and its schedule, the best-state
metric, history rows and checkpoints. An objective decides, per iteration:

1. :meth:`Objective.losses`: named scalar loss terms of the sampled views' forward (plus logs and
   an optional skip reason), from the :class:`TTAContext` (frozen baseline, scene, config) and the
   :class:`Batch` (views, their input, their target-source matches);
2. :meth:`Objective.gradient_losses`: the scalars whose gradients it needs separately (with the
   DWA weights at hand; e.g. the weighted sum of terms it never treats apart);
3. :meth:`Objective.combine`: the update direction ``(P,)`` from those flattened gradients.

Another objective (Free-Geometry, TCO, :mod:`selfgeom.tta.peers`) implements the same methods
(:mod:`selfgeom.tta.registry` names them all); state it needs beyond the
context (a frozen teacher, its tokens) is built in :meth:`Objective.setup`, which runs once after
LoRA injection and before the first iteration.

Self-Geometry (paper Sec. GDO, Supp. "Total Loss Formulation"): MVC and EC on every target-source
match of the batch (target = the batch's view 0), PC of every source warped into the target, EDS
and BDC on the target. MVC/EC Huber deltas are fixed in :meth:`SelfGeometry.setup` from the
baseline's residuals on the training matches (top 10 % dropped); the PC and BDC deltas are
re-estimated every iteration from the current residuals (the paper states it for BDC; PC, the
other auxiliary term, is treated alike). The gradient of the auxiliary terms is taken as one
(``aux`` = sum of ``w_k lambda_k L_k``), MVC and EC separately, then Gradient Disentanglement, then
``w_mvc lambda_mvc g_mvc' + w_ec lambda_ec g_ec' + g_aux`` (three backward passes). With
``TTAConfig.gd_scope = "mvc_aux"`` (our deviation, one backward fewer) the auxiliary terms join MVC
before the projection: ``(w_mvc lambda_mvc g_mvc + g_aux)' + w_ec lambda_ec g_ec'``, and
``grad_cos`` is then the cosine of that sum with ``g_ec``. Checkpoint metric
``sqrt(L~ec * L~mvc)`` (with one of them off: the other one).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import torch

from selfgeom.errors import ShapeError
from selfgeom.geometry.epipolar import fundamental_from_poses
from selfgeom.matching.filtering import filter_matches, sample_depth
from selfgeom.models.base import ModelInput, VFMAdapter, VFMOutput
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.gd import disentangle
from selfgeom.tta.losses import (
    baseline_depth_residuals,
    ec_residuals_px,
    edge_aware_smoothness,
    mvc_residuals_px,
    photometric_residuals,
    robust_mean,
)
from selfgeom.tta.robust import huber_delta

logger = logging.getLogger(__name__)

__all__ = [
    "SELF_GEOMETRY_LOSSES",
    "Batch",
    "BatchPair",
    "LossTerms",
    "MatchPair",
    "Objective",
    "SelfGeometry",
    "TTAContext",
    "TTAScene",
]

SELF_GEOMETRY_LOSSES: tuple[str, ...] = ("mvc", "ec", "pc", "eds", "bdc")


@dataclasses.dataclass(frozen=True, eq=False)
class MatchPair:
    """Matches of one usable view pair ``i < j`` in model-input px: ``uv_i``/``uv_j`` ``(M, 2)``,
    ``keep`` ``(M,)`` the filter stage's decision (under the baseline)."""

    i: int
    j: int
    uv_i: torch.Tensor
    uv_j: torch.Tensor
    keep: torch.Tensor

    def __post_init__(self) -> None:
        m = self.uv_i.shape[0] if self.uv_i.ndim == 2 else -1
        if (
            not (0 <= self.i < self.j)
            or self.uv_i.shape != (m, 2)
            or self.uv_j.shape != (m, 2)
            or self.keep.shape != (m,)
        ):
            raise ShapeError(
                f"MatchPair needs 0 <= i < j, uv_i/uv_j (M, 2) and keep (M,); got ({self.i}, {self.j}), "
                f"{tuple(self.uv_i.shape)}, {tuple(self.uv_j.shape)}, {tuple(self.keep.shape)}"
            )

    def oriented(self, target: int) -> tuple[int, torch.Tensor, torch.Tensor]:
        """``(source view, uv_target, uv_source)`` with ``target`` (one of ``i``, ``j``) first."""
        if target == self.i:
            return self.j, self.uv_i, self.uv_j
        if target == self.j:
            return self.i, self.uv_j, self.uv_i
        raise ShapeError(f"view {target} is not in pair ({self.i}, {self.j})")


@dataclasses.dataclass(frozen=True, eq=False)
class TTAScene:
    """A scene as the loop sees it: ``images`` ``(N, 3, h, w)`` RGB in [0, 1] at model resolution,
    the usable pairs' matches in model px, and the target view chosen by ``select_views`` (None:
    the loop resolves it from ``config.fan``)."""

    scene: str
    view_names: tuple[str, ...]
    pairs: tuple[MatchPair, ...]
    images: torch.Tensor
    target: int | None = None

    def __post_init__(self) -> None:
        n = len(self.view_names)
        if self.images.ndim != 4 or self.images.shape[:2] != (n, 3):
            raise ShapeError(f"TTAScene.images must be ({n}, 3, h, w), got {tuple(self.images.shape)}")
        if any(p.j >= n for p in self.pairs):
            raise ShapeError(f"TTAScene has a pair beyond its {n} views")
        if self.target is not None and not 0 <= self.target < n:
            raise ShapeError(f"TTAScene.target {self.target} is not a view index in [0, {n})")


@dataclasses.dataclass(eq=False)
class TTAContext:
    """Fixed for a run: the adapter (LoRA injected), all-view inputs, the scene, config, the frozen
    baseline (all views, detached), the trainable parameters, training pairs and the target."""

    adapter: VFMAdapter
    inputs: ModelInput
    scene: TTAScene
    config: TTAConfig
    baseline: VFMOutput
    params: list[torch.nn.Parameter]
    train_pairs: tuple[MatchPair, ...]
    target: int


@dataclasses.dataclass(frozen=True, eq=False)
class BatchPair:
    """Matches of the batch's views ``tgt`` and ``src`` (local indices; ``tgt`` is the batch's
    target view 0 unless every matched pair is supervised, ``TTAConfig.supervision``), model px."""

    src: int
    uv_tgt: torch.Tensor
    uv_src: torch.Tensor
    keep: torch.Tensor
    tgt: int = 0


@dataclasses.dataclass(frozen=True, eq=False)
class Batch:
    """One iteration's views: ``views`` global indices (target first), their model input and
    ``images`` ``(V, 3, h, w)`` in [0, 1], and the target-source training matches."""

    iteration: int
    views: tuple[int, ...]
    inputs: ModelInput
    images: torch.Tensor
    pairs: tuple[BatchPair, ...]


@dataclasses.dataclass
class LossTerms:
    """An objective's terms for one forward: ``values`` name -> 0-dim tensor (in the graph),
    ``logs`` extra history columns, ``n_matches`` used, ``skip`` a reason to skip the step."""

    values: dict[str, torch.Tensor]
    logs: dict[str, float]
    n_matches: int
    skip: str | None = None


@runtime_checkable
class Objective(Protocol):
    """A TTA objective (see the module docstring for the call order)."""

    name: str

    def loss_names(self) -> tuple[str, ...]:
        """The active terms, in DWA order (DWA weights and ``w_*`` / ``loss_*`` columns)."""
        ...

    def history_columns(self) -> tuple[str, ...]:
        """Every column of this objective's history rows besides the loop's own."""
        ...

    def lora_target_regex(self, adapter: VFMAdapter) -> str:
        """Anchored regex of the modules LoRA is injected into."""
        ...

    def setup(self, ctx: TTAContext) -> None:
        """Once, after LoRA injection and before the first iteration."""
        ...

    def losses(self, ctx: TTAContext, batch: Batch, out: VFMOutput) -> LossTerms:
        """The terms of the LoRA model's forward ``out`` on ``batch``."""
        ...

    def gradient_losses(self, terms: LossTerms, weights: Mapping[str, float]) -> dict[str, torch.Tensor]:
        """The scalars whose flattened gradients :meth:`combine` receives (same keys)."""
        ...

    def combine(
        self, grads: Mapping[str, torch.Tensor], weights: Mapping[str, float]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The update direction ``(P,)`` (before clipping) and log columns."""
        ...

    def metric(self, terms: LossTerms) -> float:
        """Checkpoint metric of this forward (lower is better)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """JSON-ready state that :meth:`setup` does not rebuild deterministically."""
        ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


def _pad_pairs(
    pairs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(uv_tgt, uv_src)`` ``(S, M, 2)`` and ``mask`` ``(S, M)`` from per-pair selected matches."""
    m = max((u.shape[0] for u, _, _ in pairs), default=0)
    s = len(pairs)
    uv_t = torch.zeros(s, m, 2, dtype=dtype, device=device)
    uv_s = torch.zeros(s, m, 2, dtype=dtype, device=device)
    mask = torch.zeros(s, m, dtype=torch.bool, device=device)
    for k, (ut, us, keep) in enumerate(pairs):
        n = ut.shape[0]
        uv_t[k, :n] = ut.to(dtype=dtype, device=device)
        uv_s[k, :n] = us.to(dtype=dtype, device=device)
        mask[k, :n] = keep.to(device)
    return uv_t, uv_s, mask


def _masked_mean(r: torch.Tensor, valid: torch.Tensor) -> float:
    n = int(valid.sum())
    return float("nan") if n == 0 else float(r.detach()[valid].mean())


class SelfGeometry:
    """The paper's objective (module docstring); ``config.losses`` switches terms on and off."""

    name = "self-geometry"

    def __init__(self, config: TTAConfig) -> None:
        self.config = config
        self.delta_mvc: torch.Tensor | None = None
        self.delta_ec: torch.Tensor | None = None

    # ---- protocol -----------------------------------------------------------------------------

    def loss_names(self) -> tuple[str, ...]:
        return self.config.losses.enabled()

    def history_columns(self) -> tuple[str, ...]:
        return (
            *(f"loss_{k}" for k in SELF_GEOMETRY_LOSSES),
            "raw_mvc_px",
            "raw_ec_px",
            *(f"w_{k}" for k in SELF_GEOMETRY_LOSSES),
            "delta_mvc",
            "delta_ec",
            "delta_bdc",
            "grad_cos",
        )

    def lora_target_regex(self, adapter: VFMAdapter) -> str:
        return adapter.qkv_target_regex

    def setup(self, ctx: TTAContext) -> None:
        """Fix the MVC/EC Huber deltas from the baseline residuals on the training matches."""
        if self.config.losses.delta_mode == "baseline":
            self.fix_deltas(ctx.train_pairs, ctx.baseline, source="the baseline")

    def fix_deltas(self, pairs: Sequence[MatchPair], pred: VFMOutput, *, source: str) -> None:
        """Fix the MVC/EC Huber deltas (used where ``delta_mode="baseline"``) from the residuals of
        ``pred`` (named ``source`` in the log) on the kept matches of ``pairs``."""
        lc = self.config.losses
        if not lc.huber or not pairs:
            return
        mvc, ec = [], []
        b = pred
        for p in pairs:
            keep = p.keep
            if not bool(keep.any()):
                continue
            uv_i = p.uv_i[keep].to(b.depth.device, b.depth.dtype)[None]
            uv_j = p.uv_j[keep].to(b.depth.device, b.depth.dtype)[None]
            r, v = mvc_residuals_px(
                uv_i,
                uv_j,
                b.depth[p.j][None],
                b.K[p.j][None],
                b.cam_from_world[p.j][None],
                b.K[p.i][None],
                b.cam_from_world[p.i][None],
            )
            mvc.append(r[v])
            r, v = ec_residuals_px(
                uv_i, uv_j, b.K[p.i][None], b.cam_from_world[p.i][None], b.K[p.j][None], b.cam_from_world[p.j][None]
            )
            ec.append(r[v])
        if mvc:
            self.delta_mvc = huber_delta(torch.cat(mvc), drop_top=lc.huber_drop_top)
            self.delta_ec = huber_delta(torch.cat(ec), drop_top=lc.huber_drop_top)
            logger.info(
                "Huber deltas from %s: MVC %.4f px, EC %.4f px", source, float(self.delta_mvc), float(self.delta_ec)
            )

    def _select(
        self, batch: Batch, out: VFMOutput
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Padded ``uv_tgt``, ``uv_src`` ``(S, M, 2)``, ``mask`` ``(S, M)``, source and target indices
        ``(S,)`` of the matches used: every match re-filtered (EC then MVC, thresholds per pair as
        the filter stage's default) under the current detached predictions, or the filter stage's ``keep``."""
        dtype, device = out.depth.dtype, out.depth.device
        if not batch.pairs:
            e = torch.zeros(0, 0, 2, dtype=dtype, device=device)
            none = torch.zeros(0, dtype=torch.long, device=device)
            return e, e, torch.zeros(0, 0, dtype=torch.bool, device=device), none, none
        src = torch.tensor([p.src for p in batch.pairs], dtype=torch.long, device=device)
        tgt = torch.tensor([p.tgt for p in batch.pairs], dtype=torch.long, device=device)
        if not self.config.refilter:
            uv_t, uv_s, mask = _pad_pairs([(p.uv_tgt, p.uv_src, p.keep) for p in batch.pairs], dtype, device)
            return uv_t, uv_s, mask, src, tgt
        with torch.no_grad():
            ones = [torch.ones_like(p.keep) for p in batch.pairs]
            uv_t, uv_s, mask = _pad_pairs(
                [(p.uv_tgt, p.uv_src, o) for p, o in zip(batch.pairs, ones, strict=True)], dtype, device
            )
            cam, K, depth = out.cam_from_world.detach(), out.K.detach(), out.depth.detach()
            flat = mask.reshape(-1)
            if not bool(flat.any()):
                return uv_t, uv_s, mask, src, tgt
            d_src = sample_depth(depth[src], uv_s).reshape(-1)[flat]  # (S, M) -> selected
            s_idx = src[:, None].expand_as(mask).reshape(-1)[flat]
            t_idx = tgt[:, None].expand_as(mask).reshape(-1)[flat]
            group = torch.arange(mask.shape[0], device=device)[:, None].expand_as(mask).reshape(-1)[flat]
            ut, us = uv_t.reshape(-1, 2)[flat], uv_s.reshape(-1, 2)[flat]
            K_t, T_t = K[t_idx], cam[t_idx]
            K_s, T_s = K[s_idx], cam[s_idx]
            res = filter_matches(
                ut,
                us,
                F_ij=fundamental_from_poses(K_t, T_t, K_s, T_s),
                depth_j_at_uv=d_src,
                K_i=K_t,
                cam_from_world_i=T_t,
                K_j=K_s,
                cam_from_world_j=T_s,
                config=self.config.filter,
                group=group,
            )
            new_mask = torch.zeros_like(flat)
            new_mask[flat] = res.keep
        return uv_t, uv_s, new_mask.reshape(mask.shape), src, tgt

    def losses(self, ctx: TTAContext, batch: Batch, out: VFMOutput) -> LossTerms:
        lc = self.config.losses
        nan = float("nan")
        values: dict[str, torch.Tensor] = {}
        logs: dict[str, float] = {c: nan for c in self.history_columns()}
        cam, K, depth = out.cam_from_world, out.K, out.depth
        uv_t, uv_s, mask, src, tgt = self._select(batch, out)
        n_matches = int(mask.sum())
        skip = None
        if (lc.use_mvc or lc.use_ec) and n_matches < lc.min_matches:
            skip = f"too few matches ({n_matches} < {lc.min_matches}) in views {list(batch.views)}"
        if n_matches > 0 and (lc.use_mvc or lc.use_ec):
            K_t, T_t = K[tgt], cam[tgt]
            if lc.use_mvc:
                r, v = mvc_residuals_px(uv_t, uv_s, depth[src], K[src], cam[src], K_t, T_t)
                v = v & mask
                delta = self._delta(self.delta_mvc, r, v)
                values["mvc"] = robust_mean(r, v, delta)
                logs["raw_mvc_px"] = _masked_mean(r, v)
                logs["delta_mvc"] = float("nan") if delta is None else float(delta)
            if lc.use_ec:
                r, v = ec_residuals_px(uv_t, uv_s, K_t, T_t, K[src], cam[src])
                v = v & mask
                delta = self._delta(self.delta_ec, r, v)
                values["ec"] = robust_mean(r, v, delta)
                logs["raw_ec_px"] = _masked_mean(r, v)
                logs["delta_ec"] = float("nan") if delta is None else float(delta)
        n_src = out.n_views - 1
        if lc.use_pc and n_src > 0:
            s = torch.arange(1, out.n_views, device=depth.device)
            r, v = photometric_residuals(
                batch.images[0].expand(n_src, -1, -1, -1),
                batch.images[1:],
                depth[0].expand(n_src, -1, -1),
                K[0].expand(n_src, 3, 3),
                cam[0].expand(n_src, 4, 4),
                K[s],
                cam[s],
                alpha=lc.pc_alpha,
            )
            values["pc"] = robust_mean(r, v, huber_delta(r, valid=v) if lc.huber else None)
        if lc.use_eds:
            values["eds"] = edge_aware_smoothness(depth[:1], batch.images[:1])
        if lc.use_bdc:
            t = batch.views[0]
            r, v = baseline_depth_residuals(
                depth[:1],
                ctx.baseline.depth[t : t + 1],
                ctx.baseline.depth_conf[t : t + 1],
                q=lc.bdc_q,
                scale_align=True,
            )
            delta = huber_delta(r, valid=v) if lc.huber else None
            values["bdc"] = robust_mean(r, v, delta)
            logs["delta_bdc"] = nan if delta is None else float(delta)
        for k, val in values.items():
            logs[f"loss_{k}"] = float(val.detach())
        return LossTerms(values=values, logs=logs, n_matches=n_matches, skip=skip)

    def _delta(self, fixed: torch.Tensor | None, r: torch.Tensor, valid: torch.Tensor) -> torch.Tensor | None:
        """The MVC/EC Huber delta: None without Huber, else the fixed one or (``reestimate``) one
        from the current residuals (``huber_drop_top`` of the largest dropped, as for the fixed one)."""
        lc = self.config.losses
        if not lc.huber:
            return None
        if lc.delta_mode == "reestimate":
            return huber_delta(r, valid=valid, drop_top=lc.huber_drop_top, floor=1e-6)
        return fixed

    def _lambda(self, name: str) -> float:
        return float(getattr(self.config.losses, f"lambda_{name}"))

    def weight_of(self, name: str) -> float:
        """The static weight ``lambda`` of term ``name``."""
        return self._lambda(name)

    def gradient_losses(self, terms: LossTerms, weights: Mapping[str, float]) -> dict[str, torch.Tensor]:
        v = terms.values
        aux = [weights[k] * self._lambda(k) * t for k, t in v.items() if k not in ("mvc", "ec")]
        if self.config.gd_scope == "mvc_aux" and "mvc" in v and "ec" in v:
            rest = weights["mvc"] * self._lambda("mvc") * v["mvc"]
            return {"ec": v["ec"], "mvc_aux": torch.stack([rest, *aux]).sum()}
        out = {k: v[k] for k in ("mvc", "ec") if k in v}
        if aux:
            out["aux"] = torch.stack(aux).sum()
        return out

    def combine(
        self, grads: Mapping[str, torch.Tensor], weights: Mapping[str, float]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        if "mvc_aux" in grads:
            g_rest, g_ec, cos = disentangle(grads["mvc_aux"], grads["ec"], self.config.gd)
            return g_rest + weights["ec"] * self._lambda("ec") * g_ec, {"grad_cos": cos}
        g_mvc, g_ec = grads.get("mvc"), grads.get("ec")
        cos = float("nan")
        if g_mvc is not None and g_ec is not None:
            g_mvc, g_ec, cos = disentangle(g_mvc, g_ec, self.config.gd)
        parts = []
        if g_mvc is not None:
            parts.append(weights["mvc"] * self._lambda("mvc") * g_mvc)
        if g_ec is not None:
            parts.append(weights["ec"] * self._lambda("ec") * g_ec)
        if "aux" in grads:
            parts.append(grads["aux"])
        return torch.stack(parts).sum(0), {"grad_cos": cos}

    def metric(self, terms: LossTerms) -> float:
        v = terms.values
        if "mvc" in v and "ec" in v:
            return math.sqrt(max(float(v["ec"].detach()), 0.0) * max(float(v["mvc"].detach()), 0.0))
        one = v.get("mvc", v.get("ec"))
        if one is not None:
            return float(one.detach())
        return float(sum(float(t.detach()) for t in v.values()))

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        return None
