"""Dynamic Weight Averaging (Liu et al. 2019, paper Supp. Eq. dwa).

At iteration ``t`` (counted from 1), with ``L_k(t)`` the loss values reported by :meth:`update`::

    r_k(t) = clamp(L_k(t-1) / L_k(t-2), lo, hi),   w_k(t) = K * softmax_k(r_k(t) / T)

``K`` is the number of losses (the active ones: pass only the enabled losses' names). Weights
are 1 until two iterations have been reported. A ratio whose history is not usable (a ``nan``,
``inf``, non-positive or zero value, e.g. a term that was skipped) is taken as 1 (no trend);
a loss that drops fast gets a smaller weight, one that stalls or grows a larger one.
``enabled=False`` always gives 1.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

from selfgeom.errors import ConfigError

logger = logging.getLogger(__name__)

__all__ = ["DynamicWeightAveraging"]


class DynamicWeightAveraging:
    """Per-loss weights from the last two reported losses (rules in the module docstring).

    Args:
        names: the losses (at least one, unique).
        temperature: softmax temperature ``T > 0``.
        ratio_clamp: ``(lo, hi)`` bounds of the ratio, ``0 < lo <= hi``.
        enabled: ``False`` -> all weights 1.
    """

    def __init__(
        self,
        names: Sequence[str],
        *,
        temperature: float = 1.0,
        ratio_clamp: tuple[float, float] = (0.5, 2.0),
        enabled: bool = True,
    ) -> None:
        names = list(names)
        if not names or len(set(names)) != len(names):
            raise ConfigError(f"DynamicWeightAveraging: names must be non-empty and unique, got {names}")
        lo, hi = ratio_clamp
        if not temperature > 0 or not 0 < lo <= hi:
            raise ConfigError(
                f"DynamicWeightAveraging: need temperature > 0 and 0 < lo <= hi, got {temperature}, {ratio_clamp}"
            )
        self.names = names
        self.temperature = float(temperature)
        self.ratio_clamp = (float(lo), float(hi))
        self.enabled = enabled
        self._history: list[dict[str, float]] = []

    def ratios(self) -> dict[str, float]:
        """Clamped ratios ``r_k`` of the last two reported iterations (1 before two, or if unusable)."""
        if len(self._history) < 2:
            return dict.fromkeys(self.names, 1.0)
        prev2, prev1 = self._history
        lo, hi = self.ratio_clamp
        out = {}
        for n in self.names:
            a, b = prev1[n], prev2[n]
            usable = math.isfinite(a) and math.isfinite(b) and a > 0 and b > 0
            out[n] = min(max(a / b, lo), hi) if usable else 1.0
        return out

    def weights(self) -> dict[str, float]:
        """Weights ``w_k`` for the coming iteration; they sum to ``K``."""
        if not self.enabled or len(self._history) < 2:
            return dict.fromkeys(self.names, 1.0)
        r = self.ratios()
        m = max(r.values()) / self.temperature
        e = {n: math.exp(r[n] / self.temperature - m) for n in self.names}
        total = sum(e.values())
        K = len(self.names)
        return {n: K * e[n] / total for n in self.names}

    def update(self, losses: Mapping[str, float]) -> None:
        """Report this iteration's loss values (all ``names``; extra keys are an error)."""
        missing, extra = set(self.names) - set(losses), set(losses) - set(self.names)
        if missing or extra:
            raise ConfigError(f"DynamicWeightAveraging.update: missing {sorted(missing)}, unknown {sorted(extra)}")
        self._history = [*self._history, {n: float(losses[n]) for n in self.names}][-2:]

    def state_dict(self) -> dict[str, Any]:
        """JSON-serialisable state (names, settings and the last two reported losses)."""
        return {
            "names": list(self.names),
            "temperature": self.temperature,
            "ratio_clamp": list(self.ratio_clamp),
            "enabled": self.enabled,
            "history": [dict(h) for h in self._history],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` output; the names and settings must match this instance."""
        if (
            list(state["names"]) != self.names
            or float(state["temperature"]) != self.temperature
            or tuple(state["ratio_clamp"]) != self.ratio_clamp
            or bool(state["enabled"]) != self.enabled
        ):
            raise ConfigError("DynamicWeightAveraging.load_state_dict: state was saved with other names/settings")
        history = [dict(h) for h in state["history"]]
        if len(history) > 2 or any(set(h) != set(self.names) for h in history):
            raise ConfigError("DynamicWeightAveraging.load_state_dict: malformed history")
        self._history = [{n: float(h[n]) for n in self.names} for h in history]
