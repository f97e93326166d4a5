"""Gradient Disentanglement (paper Eq. gdo_projection) on flattened gradient vectors.

The paper projects the MVC gradient onto the orthogonal complement of the EC gradient,
``g_mvc <- g_mvc - <g_mvc, g_ec> / |g_ec|^2 g_ec``, leaving ``g_ec`` unchanged
(``"ec_preserving"``, the paper's "grad L_ec Disent." and its default). The ablation variants are
``"mvc_preserving"`` (the reverse), ``"bidirectional"`` (each projected against the *original*
other) and ``"none"``.

The paper's equation projects at every step, whatever the angle: that is the default here.
``on_conflict_only=True`` projects only when the gradients conflict (``<g_mvc, g_ec> < 0``), as
PCGrad (Yu et al. 2020) does.

:func:`per_loss_gradients` gets each loss's gradient w.r.t. the trainable parameters with one
batched backward (``torch.autograd.grad(..., is_grads_batched=True)``, i.e. vmap over the
backward graph) or one backward per loss (faster on CPU; see its docstring).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Literal, get_args

import torch
from torch.utils.weak import WeakIdKeyDictionary

from selfgeom.errors import ConfigError, ShapeError

logger = logging.getLogger(__name__)

__all__ = ["GDMode", "disentangle", "flatten_grads", "per_loss_gradients", "unflatten"]

GDMode = Literal["ec_preserving", "mvc_preserving", "bidirectional", "none"]
_MODES: tuple[str, ...] = get_args(GDMode)


def _project_out(g: torch.Tensor, onto: torch.Tensor, dot: torch.Tensor, norm2: torch.Tensor) -> torch.Tensor:
    return g - (dot / norm2) * onto


def disentangle(
    g_mvc: torch.Tensor,
    g_ec: torch.Tensor,
    mode: GDMode = "ec_preserving",
    *,
    on_conflict_only: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Project the MVC/EC gradients against each other.

    A projection against a zero vector is skipped (that gradient is returned unchanged).

    Args:
        g_mvc, g_ec: ``(P,)`` flattened gradients of one dtype.
        mode: see the module docstring.
        on_conflict_only: project only when ``<g_mvc, g_ec> < 0``.

    Returns:
        ``(g_mvc', g_ec', cos)``: the new gradients (new tensors, inputs untouched) and the cosine
        of the angle between the *original* gradients (``nan`` if either norm is 0).
    """
    if mode not in _MODES:
        raise ConfigError(f"disentangle: unknown mode {mode!r}; expected one of {_MODES}")
    for name, g in (("g_mvc", g_mvc), ("g_ec", g_ec)):
        if not isinstance(g, torch.Tensor) or g.ndim != 1 or not g.is_floating_point():
            got = tuple(g.shape) if isinstance(g, torch.Tensor) else type(g).__name__
            raise ShapeError(f"{name} must be a floating (P,) tensor, got {got}")
    if g_mvc.shape != g_ec.shape or g_mvc.dtype != g_ec.dtype:
        raise ShapeError(
            f"g_mvc and g_ec must share shape and dtype, got {tuple(g_mvc.shape)} {g_mvc.dtype} "
            f"and {tuple(g_ec.shape)} {g_ec.dtype}"
        )
    dot = torch.dot(g_mvc, g_ec)
    n2_mvc, n2_ec = torch.dot(g_mvc, g_mvc), torch.dot(g_ec, g_ec)
    both = bool(n2_mvc > 0) and bool(n2_ec > 0)
    cos = float(dot / (n2_mvc.sqrt() * n2_ec.sqrt())) if both else float("nan")
    project = mode != "none" and (not on_conflict_only or bool(dot < 0))
    new_mvc, new_ec = g_mvc.clone(), g_ec.clone()
    if project and mode in ("ec_preserving", "bidirectional") and bool(n2_ec > 0):
        new_mvc = _project_out(g_mvc, g_ec, dot, n2_ec)
    if project and mode in ("mvc_preserving", "bidirectional") and bool(n2_mvc > 0):
        new_ec = _project_out(g_ec, g_mvc, dot, n2_mvc)
    return new_mvc, new_ec, cos


def _check_params(params: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    params = list(params)
    if not params or not all(isinstance(p, torch.Tensor) for p in params):
        raise ShapeError("params must be a non-empty sequence of tensors")
    return params


def flatten_grads(grads: Sequence[torch.Tensor | None], params: Sequence[torch.Tensor]) -> torch.Tensor:
    """Concatenate per-parameter gradients into one ``(P,)`` vector (``None`` -> zeros).

    ``P = sum(p.numel())``; dtype and device of the first parameter.
    """
    params = _check_params(params)
    if len(grads) != len(params):
        raise ShapeError(f"got {len(grads)} gradients for {len(params)} parameters")
    parts = []
    for k, (g, p) in enumerate(zip(grads, params, strict=True)):
        if g is None:
            parts.append(torch.zeros(p.numel(), dtype=p.dtype, device=p.device))
        elif g.shape != p.shape:
            raise ShapeError(f"gradient {k} has shape {tuple(g.shape)}, parameter {tuple(p.shape)}")
        else:
            parts.append(g.reshape(-1))
    return torch.cat(parts)


def unflatten(vec: torch.Tensor, params: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """Split a ``(P,)`` vector into tensors shaped like ``params`` (views of ``vec``)."""
    params = _check_params(params)
    total = sum(p.numel() for p in params)
    if not isinstance(vec, torch.Tensor) or vec.ndim != 1 or vec.numel() != total:
        got = tuple(vec.shape) if isinstance(vec, torch.Tensor) else type(vec).__name__
        raise ShapeError(f"vec must have shape ({total},), got {got}")
    return [v.view(p.shape) for v, p in zip(vec.split([p.numel() for p in params]), params, strict=True)]


_NO_BATCHED: WeakIdKeyDictionary = WeakIdKeyDictionary()
"""First parameter of each parameter set whose batched backward failed -> the error message."""


def _batched(losses: list[torch.Tensor], params: list[torch.Tensor], retain_graph: bool) -> torch.Tensor:
    stacked = torch.stack(losses)
    eye = torch.eye(len(losses), dtype=stacked.dtype, device=stacked.device)
    grads = torch.autograd.grad(
        stacked, params, grad_outputs=eye, retain_graph=retain_graph, allow_unused=True, is_grads_batched=True
    )
    rows = [
        torch.zeros(len(losses), p.numel(), dtype=p.dtype, device=p.device) if g is None else g.reshape(len(losses), -1)
        for g, p in zip(grads, params, strict=True)
    ]
    return torch.cat(rows, dim=1)


def per_loss_gradients(
    losses: Mapping[str, torch.Tensor],
    params: Sequence[torch.Tensor],
    *,
    retain_graph: bool = False,
    batched: bool | None = None,
) -> dict[str, torch.Tensor]:
    """Flattened gradient ``(P,)`` of each scalar loss w.r.t. ``params`` (zeros where unused).

    ``batched=True`` runs one vmapped backward over the stacked losses; if an op of the graph has
    no batching rule (e.g. the LoRA dropout that VGGT's and π3's activation checkpointing replays
    inside the backward: "random operations inside of vmap") it logs a warning and falls back to
    one ``autograd.grad`` per loss (for the fallback to be possible the batched attempt always
    retains the graph; it is freed when the caller drops the losses). The failure is remembered
    for the parameter set (keyed by its first tensor, held weakly): later calls with the same
    parameters, i.e. the rest of the TTA run, go straight to the per-loss backward.
    ``batched=False`` runs one ``autograd.grad`` per loss. ``None`` picks sequential on CPU, where
    the vmapped backward costs more than the sequential ones, and batched on other devices, where
    one batched pass may fill the device better.
    ``retain_graph`` keeps the graph after the last backward (e.g. for a further backward).

    Args:
        losses: name -> 0-dim tensor in one graph.
        params: the trainable parameters (e.g. :func:`selfgeom.models.lora.lora_parameters`).
        retain_graph: see above.
        batched: see above.

    Returns:
        name -> ``(P,)`` in the order of ``losses``.
    """
    params = _check_params(params)
    names = list(losses)
    values = [losses[n] for n in names]
    for n, v in zip(names, values, strict=True):
        if not isinstance(v, torch.Tensor) or v.ndim != 0:
            raise ShapeError(f"loss {n!r} must be a 0-dim tensor")
    if not names:
        return {}
    if batched is None:
        batched = params[0].device.type != "cpu"
    if batched and len(names) > 1 and params[0] not in _NO_BATCHED:
        try:
            mat = _batched(values, params, retain_graph=True)
            return {n: mat[k] for k, n in enumerate(names)}
        except RuntimeError as exc:
            _NO_BATCHED[params[0]] = str(exc)
            logger.warning(
                "batched per-loss backward failed (%s); falling back to one backward per loss, for the rest of "
                "the run (these parameters)",
                exc,
            )
    out: dict[str, torch.Tensor] = {}
    for k, (n, v) in enumerate(zip(names, values, strict=True)):
        last = k == len(names) - 1
        if not v.requires_grad:
            out[n] = flatten_grads([None] * len(params), params)
            continue
        grads = torch.autograd.grad(v, params, retain_graph=retain_graph or not last, allow_unused=True)
        out[n] = flatten_grads(grads, params)
    return out
