"""What the peer objectives share: the frozen model's forward (LoRA switched off) and their
history-row layout."""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator, Mapping
from typing import Any

import torch
from torch import nn

from selfgeom.errors import ConfigError
from selfgeom.models.base import ModelInput, VFMAdapter, VFMOutput
from selfgeom.tta.objectives import LossTerms

__all__ = [
    "CONTRACT_COLUMNS",
    "TERMS_COLUMN",
    "WeightedSumObjective",
    "frozen_forward",
    "frozen_model",
    "lora_disabled",
    "peer_row",
]

CONTRACT_COLUMNS: tuple[str, ...] = (
    "loss_mvc", "loss_ec", "loss_pc", "loss_eds", "loss_bdc", "raw_mvc_px", "raw_ec_px",
    "w_mvc", "w_ec", "w_pc", "w_eds", "w_bdc", "delta_mvc", "delta_ec", "delta_bdc", "grad_cos",
)  # fmt: skip
"""The objective columns of the adapt history contract; a peer fills the meaningful ones, NaN elsewhere."""

TERMS_COLUMN = "terms"
"""Extra history column of the peers: JSON object of every named term (unweighted) and extras."""


@contextlib.contextmanager
def lora_disabled(module: nn.Module) -> Iterator[None]:
    """Every peft LoRA layer of ``module`` computes its base layer only (the frozen model).

    peft's ``enable_adapters(False)`` also clears ``requires_grad`` of the adapter weights;
    re-enabling sets it again, so the trainable set is unchanged afterwards.
    """
    from peft.tuners.tuners_utils import BaseTunerLayer

    layers = [m for m in module.modules() if isinstance(m, BaseTunerLayer)]
    if not layers:
        raise ConfigError(f"{type(module).__name__} has no LoRA layers to switch off")
    for layer in layers:
        layer.enable_adapters(False)
    try:
        yield
    finally:
        for layer in layers:
            layer.enable_adapters(True)


@contextlib.contextmanager
def frozen_model(module: nn.Module) -> Iterator[None]:
    """``module`` as the frozen model: LoRA off, eval mode, no gradients (each submodule's mode
    restored after: the loop's train mode keeps the base model's dropout off)."""
    modes = [(m, m.training) for m in module.modules()]
    module.eval()
    try:
        with torch.no_grad(), lora_disabled(module):
            yield
    finally:
        for m, training in modes:
            m.training = training


def frozen_forward(adapter: VFMAdapter, inputs: ModelInput) -> VFMOutput:
    """The frozen (LoRA-free) model's prediction of ``inputs``."""
    with frozen_model(adapter.module):
        return adapter(inputs)


def peer_row(
    views: list[int] | None, terms: Mapping[str, float | list[int]], contract: Mapping[str, float]
) -> dict[str, object]:
    """History cells of one iteration: the contract columns (NaN unless given), the ``terms`` JSON
    and, when the objective chose its own views, ``views`` / ``target_view`` (these override the
    loop's, which the loop writes before the objective's logs)."""
    row: dict[str, object] = {c: float("nan") for c in CONTRACT_COLUMNS}
    row.update(contract)
    plain = {
        k: (v if isinstance(v, list) else (float(v) if math.isfinite(float(v)) else None)) for k, v in terms.items()
    }
    row[TERMS_COLUMN] = json.dumps(plain, sort_keys=True)
    if views is not None:
        row["views"] = json.dumps(views)
        row["target_view"] = views[0]
    return row


class WeightedSumObjective:
    """What the peers share: one update from the weighted sum of their terms (no per-term gradient
    treatment), the unweighted sum as the best-state metric, and no state of their own."""

    def _weight(self, term: str) -> float:
        raise NotImplementedError

    def _total(self, terms: LossTerms, weights: Mapping[str, float] | None) -> torch.Tensor:
        parts = [(1.0 if weights is None else weights[k]) * self._weight(k) * v for k, v in terms.values.items()]
        return torch.stack(parts).sum()

    def gradient_losses(self, terms: LossTerms, weights: Mapping[str, float]) -> dict[str, torch.Tensor]:
        return {"total": self._total(terms, weights)}

    def combine(
        self, grads: Mapping[str, torch.Tensor], weights: Mapping[str, float]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        return grads["total"], {}

    def metric(self, terms: LossTerms) -> float:
        return float(self._total(terms, None).detach())

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        return None
