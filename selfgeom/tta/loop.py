"""The per-scene TTA loop (paper Supp. Algorithm 1) and the adapted all-view forward.

:func:`run_tta` (objective-agnostic; :mod:`selfgeom.tta.objectives`):

- init: LoRA (peft, zero B: the model still gives the baseline) on the objective's targets, base
  weights frozen; the no-regression guard's held-out pairs are split off (:mod:`selfgeom.tta.guard`)
  and never enter training; the target view comes from ``select_views`` (``fan.target = "grv"``)
  or view 0 / GRV on the baseline; the objective's setup (Self-Geometry: Huber deltas).
- iteration ``t``: ANS views (target first: the model's reference view 0), forward in train mode
  (LoRA dropout on; dropout/batch-norm modules of the base model stay in eval mode), the
  objective's terms, DWA weights, per-loss gradients w.r.t. the flattened LoRA parameters
  (one vmapped backward), the objective's combination (Self-Geometry: GD), clipping to the global
  norm ``clip``, AdamW at the scheduled rate (:mod:`selfgeom.tta.schedule`).
- best state: the checkpoint metric of iteration ``t`` is measured on the forward of the
  parameters *before* step ``t``, so it is attributed to them (the initial, zero LoRA included:
  if no step beats it the result is the baseline). The paper's Algorithm 1 keeps the parameters
  after the step with the metric measured before it; we keep the pair that belongs together.
  With ``select = "fixed_batch"`` the metric is :func:`consistency_metric` of one fixed all-view
  batch instead, measured every ``select_every`` iterations and once more after the last step
  (then ``best_iteration`` is the number of iterations).
- supervision: ``target`` (paper) puts MVC and EC on the target-source pairs of the sampled views;
  ``all_pairs`` on every training pair among them, in both orientations. The guard's hold-out
  spares the target's pairs when only those are trained.
- skips: a non-finite model output, loss or gradient, or too few matches in the sampled views
  skip the step (the row's ``skipped`` says why; DWA and AdamW do not advance). No training pair,
  or every step skipped: ``stop_reason`` is set and the initial (zero) LoRA is the result.

Determinism: everything runs inside ``torch.random.fork_rng`` seeded with ``config.seed`` (the
caller's RNG, CPU and the parameters' CUDA devices, is untouched); with a :class:`CheckpointIO` the
loop saves its whole state (the CPU and CUDA RNG states included) every ``checkpoint_every``
iterations and a resumed run continues bit-identically.

Train mode lasts from the forward until the step's gradients are taken: models that checkpoint
activations in train mode (VGGT, π3) recompute their forward during the backward, which must see
the forward's modules, LoRA dropout included.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from selfgeom.errors import ArtifactError, BadInputError, ConfigError
from selfgeom.models.base import ModelInput, VFMAdapter, VFMOutput
from selfgeom.models.inputs import subset_inputs
from selfgeom.models.lora import inject_lora, lora_parameters, set_train_mode
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.dwa import DynamicWeightAveraging
from selfgeom.tta.fan import AngularNeighborSampler, resolve_target
from selfgeom.tta.gd import per_loss_gradients, unflatten
from selfgeom.tta.guard import split_holdout_pairs
from selfgeom.tta.objectives import (
    Batch,
    BatchPair,
    MatchPair,
    Objective,
    TTAContext,
    TTAScene,
)
from selfgeom.tta.registry import make_objective
from selfgeom.tta.schedule import learning_rate

logger = logging.getLogger(__name__)

__all__ = [
    "LOOP_COLUMNS",
    "CheckpointIO",
    "FileCheckpoint",
    "TTAResult",
    "TTAScene",
    "predict_all_views",
    "run_tta",
]

LOOP_COLUMNS: tuple[str, ...] = (
    "iteration",
    "lr",
    "target_view",
    "views",
    "n_matches",
    "grad_norm",
    "metric",
    "select_metric",
    "is_best",
    "skipped",
    "time_s",
)
"""History columns of the loop itself; the objective adds its own (``Objective.history_columns``)."""


@dataclasses.dataclass
class TTAResult:
    """Outcome of :func:`run_tta`. ``lora_state``: the best LoRA parameters (name -> tensor, also
    loaded into the module); ``best_iteration``: the iteration whose forward measured them (None:
    the initial LoRA); ``history``: one row per iteration; ``train_pairs`` / ``holdout_pairs``:
    ``(i, j)`` of the guard split; timings ``init_s``, ``fan_s``, ``gdo_s``, ``total_s``.
    With ``select = "fixed_batch"``, ``best_iteration == len(history)`` means the state after the
    last step."""

    lora_state: dict[str, torch.Tensor]
    history: list[dict[str, Any]]
    best_iteration: int | None
    best_metric: float
    stop_reason: str | None
    target: int
    timings: dict[str, float]
    train_pairs: list[tuple[int, int]]
    holdout_pairs: list[tuple[int, int]]
    guard_note: str
    lora_targets: tuple[str, ...]


class CheckpointIO(Protocol):
    """Where the loop's resumable state goes (``save`` must be atomic)."""

    def load(self) -> dict[str, Any] | None: ...

    def save(self, state: Mapping[str, Any]) -> None: ...


# ---- checkpoint files ---------------------------------------------------------------------------

_CKPT_JSON = "checkpoint.json"


def _split_tensors(obj: Any, tensors: dict[str, torch.Tensor], path: str) -> Any:
    """JSON-ready copy of ``obj`` with tensors / arrays replaced by references into ``tensors``."""
    if isinstance(obj, torch.Tensor):
        tensors[path] = obj.detach().cpu().contiguous()
        return {"__tensor__": path}
    if isinstance(obj, np.ndarray):
        tensors[path] = torch.from_numpy(np.ascontiguousarray(obj))
        return {"__ndarray__": path}
    if isinstance(obj, Mapping):
        if not all(isinstance(k, (str, int)) for k in obj):
            raise ConfigError(f"checkpoint state {path!r} has keys that are not str or int")
        return {"__map__": [[k, _split_tensors(v, tensors, f"{path}/{k}")] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return [_split_tensors(v, tensors, f"{path}/{i}") for i, v in enumerate(obj)]
    return obj


def _join_tensors(obj: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]].clone()
        if "__ndarray__" in obj:
            return tensors[obj["__ndarray__"]].numpy().copy()
        if "__map__" in obj:
            return {k: _join_tensors(v, tensors) for k, v in obj["__map__"]}
    if isinstance(obj, list):
        return [_join_tensors(v, tensors) for v in obj]
    return obj


class FileCheckpoint:
    """The loop state in ``directory``: ``checkpoint-<iteration>.safetensors`` (every tensor) and
    ``checkpoint.json`` (the rest, naming its tensor file). Each file is written atomically, the
    tensor file first under a new name, then the JSON, then the old tensor file is removed: a kill
    at any point leaves a consistent pair (or none)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    def load(self) -> dict[str, Any] | None:
        from selfgeom.models.loading import read_checkpoint

        meta_path = self.directory / _CKPT_JSON
        if not meta_path.is_file():
            return None
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            tensors = read_checkpoint(self.directory / meta["tensors"], require_safetensors=True).state_dict
        except (OSError, KeyError, json.JSONDecodeError, BadInputError) as exc:
            raise ArtifactError(f"{meta_path}: unreadable TTA checkpoint ({exc}); delete it to restart") from exc
        return _join_tensors(meta["state"], tensors)

    def save(self, state: Mapping[str, Any]) -> None:
        from safetensors.torch import save

        from selfgeom.schemas.artifacts import atomic_write_bytes

        tensors: dict[str, torch.Tensor] = {}
        plain = _split_tensors(dict(state), tensors, "s")
        name = f"checkpoint-{int(state['next_iteration']):06d}.safetensors"
        atomic_write_bytes(self.directory / name, save(tensors))
        atomic_write_bytes(self.directory / _CKPT_JSON, json.dumps({"tensors": name, "state": plain}).encode("utf-8"))
        for old in self.directory.glob("checkpoint-*.safetensors"):
            if old.name != name:
                old.unlink()

    def remove(self) -> None:
        """Delete the checkpoint files (after the stage's outputs are written)."""
        for p in [self.directory / _CKPT_JSON, *self.directory.glob("checkpoint-*.safetensors")]:
            p.unlink(missing_ok=True)


# ---- forward helpers ----------------------------------------------------------------------------


def _scaled(out: VFMOutput, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    cam = out.cam_from_world.clone()
    cam[:, :3, 3] = cam[:, :3, 3] * s
    return cam, out.depth * s


def predict_all_views(adapter: VFMAdapter, inputs: ModelInput, *, chunk_size: int) -> VFMOutput:
    """The model's prediction for all views, without gradients, in eval mode.

    ``N <= chunk_size``: one forward. Otherwise views ``1..N-1`` are split into consecutive groups
    of ``chunk_size - 1`` and each chunk is ``[0] + group``, so every chunk contains the reference
    view 0. Chunk ``c`` is brought into the first chunk's frame and scale: its depths and
    translations are multiplied by ``s = median(D_0^first) / median(D_0^c)`` (view 0's median
    depth ratio), then ``P_v <- P_v (P_0^c)^-1 P_0^first`` (exact for models whose world frame is
    view 0, where ``P_0`` is the identity in every chunk). View 0's outputs are the first chunk's.
    The chunks still see different view sets, so a set-dependent model gives different numbers
    than one forward over all views. sg-tiny, which solves its cameras over the views it is given,
    can place a later chunk's views only through view 0 and each other, so chunking costs it pose
    accuracy (tests/tta/test_loop.py): keep ``chunk_size`` at or above the scene's view count.
    """
    from selfgeom.geometry.camera import invert_pose

    if chunk_size < 2:
        raise ConfigError(f"chunk_size must be >= 2 (view 0 plus one view), got {chunk_size}")
    was_training = adapter.module.training
    adapter.module.eval()
    try:
        with torch.no_grad():
            n = inputs.n_views
            if n <= chunk_size:
                return adapter(inputs)
            first: VFMOutput | None = None
            cams, Ks, depths, confs = {}, {}, {}, {}
            rest = list(range(1, n))
            for start in range(0, len(rest), chunk_size - 1):
                group = rest[start : start + chunk_size - 1]
                out = adapter(subset_inputs(inputs, [0, *group]))
                if first is None:
                    first = out
                    cam, depth = out.cam_from_world, out.depth
                    cams[0], Ks[0], depths[0], confs[0] = cam[0], out.K[0], depth[0], out.depth_conf[0]
                else:
                    s = first.depth[0].median() / out.depth[0].median()
                    cam, depth = _scaled(out, s)
                    cam = cam @ invert_pose(cam[0]) @ first.cam_from_world[0]
                for k, v in enumerate(group, start=1):
                    cams[v], Ks[v], depths[v], confs[v] = cam[k], out.K[k], depth[k], out.depth_conf[k]
            order = range(n)
            return VFMOutput(
                cam_from_world=torch.stack([cams[v] for v in order]),
                K=torch.stack([Ks[v] for v in order]),
                depth=torch.stack([depths[v] for v in order]),
                depth_conf=torch.stack([confs[v] for v in order]),
            )
    finally:
        adapter.module.train(was_training)


def consistency_metric(adapter: VFMAdapter, batch: Batch) -> float:
    """``sqrt(median MVC * median EC)`` (px) of ``batch``'s filter-kept matches under the model's
    prediction of its views (eval mode, no gradient); ``inf`` without a usable match."""
    from selfgeom.tta.losses import ec_residuals_px, mvc_residuals_px

    module = adapter.module
    was_training = module.training
    module.eval()
    try:
        with torch.no_grad():
            out = adapter(batch.inputs)
    except BadInputError:
        return math.inf
    finally:
        module.train(was_training)
    mvc, ec = [], []
    for p in batch.pairs:
        keep = p.keep.to(out.depth.device)
        if not bool(keep.any()):
            continue
        ut = p.uv_tgt[keep].to(out.depth)[None]
        us = p.uv_src[keep].to(out.depth)[None]
        a, b = p.tgt, p.src
        cams = (out.K[a][None], out.cam_from_world[a][None], out.K[b][None], out.cam_from_world[b][None])
        r, v = mvc_residuals_px(ut, us, out.depth[b][None], cams[2], cams[3], cams[0], cams[1])
        mvc.append(torch.where(v, r, torch.full_like(r, math.inf)).reshape(-1))
        r, v = ec_residuals_px(ut, us, *cams)
        ec.append(torch.where(v, r, torch.full_like(r, math.inf)).reshape(-1))
    if not mvc:
        return math.inf
    m, e = float(torch.cat(mvc).median()), float(torch.cat(ec).median())
    return math.sqrt(m * e) if math.isfinite(m) and math.isfinite(e) else math.inf


# ---- the loop -----------------------------------------------------------------------------------


def _snapshot(module: nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in module.named_parameters() if ".lora_A." in n or ".lora_B." in n}


def _restore(module: nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    named = dict(module.named_parameters())
    with torch.no_grad():
        for n, t in state.items():
            named[n].copy_(t)


def _batch(
    scene: TTAScene,
    inputs: ModelInput,
    pairs: Mapping[tuple[int, int], MatchPair],
    views: list[int],
    t: int,
    supervision: str = "target",
) -> Batch:
    """The batch of ``views`` (target first): its target-source pairs, or with ``supervision =
    "all_pairs"`` every training pair among its views, in both orientations."""
    bp = []
    targets = range(1) if supervision == "target" else range(len(views))
    for a in targets:
        for b in range(len(views)):
            if b == a or (supervision != "target" and b < a):
                continue
            p = pairs.get((min(views[a], views[b]), max(views[a], views[b])))
            if p is None:
                continue
            _, uv_a, uv_b = p.oriented(views[a])
            bp.append(BatchPair(src=b, uv_tgt=uv_a, uv_src=uv_b, keep=p.keep, tgt=a))
            if supervision != "target":
                bp.append(BatchPair(src=a, uv_tgt=uv_b, uv_src=uv_a, keep=p.keep, tgt=b))
    idx = torch.as_tensor(views, dtype=torch.long)
    return Batch(
        iteration=t,
        views=tuple(views),
        inputs=subset_inputs(inputs, views),
        images=scene.images.index_select(0, idx.to(scene.images.device)),
        pairs=tuple(bp),
    )


def _match_counts(n: int, pairs: Sequence[MatchPair]) -> np.ndarray:
    counts = np.zeros((n, n), dtype=np.int64)
    for p in pairs:
        c = int(p.keep.sum())
        counts[p.i, p.j] = counts[p.j, p.i] = c
    return counts


def _empty_row(objective: Objective) -> dict[str, Any]:
    row: dict[str, Any] = {c: float("nan") for c in objective.history_columns()}
    row.update(grad_norm=float("nan"), metric=float("nan"), is_best=False, skipped=None, n_matches=0)
    return row


def run_tta(
    adapter: VFMAdapter,
    inputs: ModelInput,
    scene: TTAScene,
    config: TTAConfig,
    *,
    baseline: VFMOutput,
    checkpoint: CheckpointIO | None = None,
    objective: Objective | None = None,
    on_iteration: Callable[[int, int, Mapping[str, Any]], None] | None = None,
) -> TTAResult:
    """Adapt ``adapter`` to ``scene`` (Algorithm 1; rules in the module docstring).

    Args:
        adapter: the model; LoRA is injected into ``adapter.module`` unless it already has LoRA.
        inputs: all views, preprocessed (``inputs.images[0, v]`` is view ``v`` of ``scene``).
        scene: matches (model px), images in [0, 1], target view.
        config: the TTA settings.
        baseline: the frozen model's all-view prediction (detached).
        checkpoint: resumable state store (saved every ``config.checkpoint_every`` iterations).
        objective: default :func:`selfgeom.tta.registry.make_objective` of ``config``.
        on_iteration: called after each iteration with (iterations done, total, its history row).

    Returns:
        :class:`TTAResult`; the module holds the best LoRA state afterwards.
    """
    t_start = time.monotonic()
    n = inputs.n_views
    if len(scene.view_names) != n or baseline.n_views != n:
        raise BadInputError(
            f"scene {scene.scene!r}: {len(scene.view_names)} view names, {n} input views and "
            f"{baseline.n_views} baseline views must agree",
            scene=scene.scene,
        )
    objective = make_objective(config) if objective is None else objective
    module = adapter.module
    if not lora_parameters(module):
        inject_lora(module, objective.lora_target_regex(adapter), config.lora)
    params = lora_parameters(module)
    lora_targets = tuple(
        sorted({name.split(".lora_")[0] for name, _ in module.named_parameters() if ".lora_A." in name})
    )
    initial = _snapshot(module)
    baseline = VFMOutput(
        *(t.detach() for t in (baseline.cam_from_world, baseline.K, baseline.depth, baseline.depth_conf))
    )

    t_fan = time.monotonic()
    R = baseline.cam_from_world[:, :3, :3]
    if scene.target is not None and config.fan.target == "grv":
        target = scene.target
    else:
        target = resolve_target(R, config.fan)
    fan_s = time.monotonic() - t_fan

    usable = [p for p in scene.pairs if bool(p.keep.any())]
    gc = config.guard
    if gc.enabled and len(usable) >= gc.min_usable_pairs:
        # with target-source supervision only, held-out target pairs would be lost to training
        protected = target if config.supervision == "target" and config.fan.target != "dynamic" else None
        train, hold = split_holdout_pairs(
            usable,
            gc.holdout_fraction,
            config.seed,
            min_pairs=gc.min_usable_pairs,
            protected_view=protected,
            min_train_per_view=gc.min_train_pairs_per_view,
        )
        guard_note = f"{len(hold)} of {len(usable)} usable pairs held out"
        if not hold:
            guard_note = (
                f"guard disabled: no pair can be held out without leaving a view with fewer than "
                f"{gc.min_train_pairs_per_view} training pairs"
            )
    else:
        train, hold = sorted(usable, key=lambda p: (p.i, p.j)), []
        guard_note = (
            "guard disabled by config"
            if not gc.enabled
            else f"guard disabled: {len(usable)} usable pairs < {gc.min_usable_pairs}"
        )
    init_s = time.monotonic() - t_start - fan_s

    t_fan = time.monotonic()
    sampler = AngularNeighborSampler(R, target, config.fan, _match_counts(n, train), seed=config.seed)
    fan_s += time.monotonic() - t_fan

    t_setup = time.monotonic()
    ctx = TTAContext(
        adapter=adapter,
        inputs=inputs,
        scene=scene,
        config=config,
        baseline=baseline,
        params=params,
        train_pairs=tuple(train),
        target=target,
    )
    objective.setup(ctx)
    init_s += time.monotonic() - t_setup

    def result(
        best_state: dict[str, torch.Tensor],
        history: list[dict[str, Any]],
        best_it: int | None,
        best_metric: float,
        stop: str | None,
        gdo_s: float,
    ) -> TTAResult:
        _restore(module, best_state)
        return TTAResult(
            lora_state={k: v.clone() for k, v in best_state.items()},
            history=history,
            best_iteration=best_it,
            best_metric=best_metric,
            stop_reason=stop,
            target=target,
            timings={"init_s": init_s, "fan_s": fan_s, "gdo_s": gdo_s, "total_s": time.monotonic() - t_start},
            train_pairs=[(p.i, p.j) for p in train],
            holdout_pairs=[(p.i, p.j) for p in hold],
            guard_note=guard_note,
            lora_targets=lora_targets,
        )

    if not train:
        logger.warning("scene %s: no usable training pairs; keeping the baseline", scene.scene)
        return result(initial, [], None, math.inf, "no usable training pairs", 0.0)

    pair_map = {(p.i, p.j): p for p in train}
    oc = config.optim
    optimizer = torch.optim.AdamW(params, lr=oc.lr, weight_decay=oc.weight_decay)
    dwa = DynamicWeightAveraging(
        objective.loss_names(),
        temperature=config.dwa.temperature,
        ratio_clamp=config.dwa.ratio_clamp,
        enabled=config.dwa.enabled,
    )
    history: list[dict[str, Any]] = []
    best_state, best_metric, best_it = initial, math.inf, None
    start = 0
    fixed = None
    if config.select == "fixed_batch":
        fixed = _batch(scene, inputs, pair_map, [target, *(v for v in range(n) if v != target)], -1, "all_pairs")
    t_gdo = time.monotonic()
    with torch.random.fork_rng(devices=_cuda_devices(ctx)):
        torch.manual_seed(config.seed)
        saved = None if checkpoint is None else checkpoint.load()
        if saved is not None:
            _restore(module, saved["lora"])
            optimizer.load_state_dict(saved["optimizer"])
            dwa.load_state_dict(saved["dwa"])
            sampler.load_state_dict(saved["sampler"])
            objective.load_state_dict(saved["objective"])
            torch.set_rng_state(saved["rng_torch"])
            if saved.get("rng_cuda"):
                torch.cuda.set_rng_state_all(saved["rng_cuda"])
            history = list(saved["history"])
            best_state, best_metric = saved["best_lora"], float(saved["best_metric"])
            best_it = saved["best_iteration"]
            start = int(saved["next_iteration"])
            logger.info("scene %s: resuming TTA at iteration %d", scene.scene, start)
        for t in range(start, oc.iterations):
            select = math.nan
            if fixed is not None and t % config.select_every == 0:
                select = consistency_metric(adapter, fixed)
            row, pre = _step(t, ctx, objective, sampler, dwa, optimizer, pair_map)
            row["select_metric"] = select
            score = row["metric"] if fixed is None else select
            if (fixed is not None or row["skipped"] is None) and score < best_metric:
                best_metric, best_state, best_it = score, pre, t
                row["is_best"] = True
            history.append(row)
            done = t + 1
            if on_iteration is not None:
                on_iteration(done, oc.iterations, row)
            if checkpoint is not None and done % config.checkpoint_every == 0 and done < oc.iterations:
                checkpoint.save(
                    {
                        "next_iteration": done,
                        "lora": _snapshot(module),
                        "optimizer": optimizer.state_dict(),
                        "dwa": dwa.state_dict(),
                        "sampler": sampler.state_dict(),
                        "objective": objective.state_dict(),
                        "rng_torch": torch.get_rng_state(),
                        "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else [],
                        "history": history,
                        "best_lora": best_state,
                        "best_metric": best_metric,
                        "best_iteration": best_it,
                    }
                )
        if fixed is not None and history and history[-1]["skipped"] is None:
            final = consistency_metric(adapter, fixed)  # the state after the last step
            if final < best_metric:
                best_metric, best_state, best_it = final, _snapshot(module), len(history)
    gdo_s = time.monotonic() - t_gdo
    stop = None
    if history and all(r["skipped"] is not None for r in history):
        stop = f"all {len(history)} iterations skipped (first: {history[0]['skipped']})"
        logger.warning("scene %s: %s; keeping the baseline", scene.scene, stop)
    return result(best_state, history, best_it, best_metric, stop, gdo_s)


def _cuda_devices(ctx: TTAContext) -> list[int]:
    """CUDA devices whose RNG the loop forks (and checkpoints): those of the LoRA parameters."""
    return sorted({p.device.index or 0 for p in ctx.params if p.device.type == "cuda"})


def _step(
    t: int,
    ctx: TTAContext,
    objective: Objective,
    sampler: AngularNeighborSampler,
    dwa: DynamicWeightAveraging,
    optimizer: torch.optim.Optimizer,
    pairs: Mapping[tuple[int, int], MatchPair],
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """One iteration; returns its history row and the LoRA state its forward used."""
    tic = time.monotonic()
    config, module = ctx.config, ctx.adapter.module
    lr = learning_rate(t, config.optim)
    for group in optimizer.param_groups:
        group["lr"] = lr
    if config.fan.target == "dynamic":
        R = predict_all_views(ctx.adapter, ctx.inputs, chunk_size=ctx.inputs.n_views).cam_from_world[:, :3, :3]
        sampler.retarget(R)
    views = sampler.sample(t)
    row = _empty_row(objective)
    row.update(iteration=t, lr=lr, target_view=views[0], views=json.dumps(views))
    pre = _snapshot(module)

    def done(reason: str | None) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        module.eval()
        row["skipped"] = reason
        row["time_s"] = time.monotonic() - tic
        if reason is not None:
            logger.info("TTA iteration %d skipped: %s", t, reason)
        return row, pre

    batch = _batch(ctx.scene, ctx.inputs, pairs, views, t, config.supervision)
    # train mode until done(): checkpointed blocks (VGGT, π3) recompute their forward in the backward
    set_train_mode(module)
    try:
        out = ctx.adapter(batch.inputs)
    except BaseException as exc:
        module.eval()
        if isinstance(exc, BadInputError):
            return done(f"non-finite model output ({exc})")
        raise
    terms = objective.losses(ctx, batch, out)
    row.update(terms.logs)
    row["n_matches"] = terms.n_matches
    weights = dwa.weights()
    for k, w in weights.items():
        row[f"w_{k}"] = w
    if terms.skip is not None:
        return done(terms.skip)
    bad = [k for k, v in terms.values.items() if not bool(torch.isfinite(v))]
    if bad:
        return done(f"non-finite loss {', '.join(bad)}")
    grads = per_loss_gradients(objective.gradient_losses(terms, weights), ctx.params)
    g, logs = objective.combine(grads, weights)
    row.update(logs)
    norm = float(g.norm())
    row["grad_norm"] = norm
    if not math.isfinite(norm):
        return done("non-finite gradient")
    clip = config.optim.clip
    if clip > 0 and norm > clip:
        g = g * (clip / norm)
    row["metric"] = objective.metric(terms)
    for p, gp in zip(ctx.params, unflatten(g, ctx.params), strict=True):
        p.grad = gp.clone()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    dwa.update(
        {k: float(terms.values[k].detach()) if k in terms.values else float("nan") for k in objective.loss_names()}
    )
    return done(None)
