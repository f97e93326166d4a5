"""Learning rate of TTA iteration ``t``: linear warm-up, then cosine decay to the final rate.

With ``T`` iterations and ``W = ceil(warmup * T)`` warm-up iterations (``W = 0`` when
``warmup = 0``): ``lr(t) = lr * (t + 1) / W`` for ``t < W``; afterwards
``lr(t) = final + (lr - final) * (1 + cos(pi * p)) / 2`` with ``p = (t - W) / (T - W - 1)``, so
the first post-warm-up step uses ``lr`` and the last one ``final`` (a single post-warm-up step
uses ``lr``). The rate is a pure function of ``t``: resuming needs no scheduler state.
"""

from __future__ import annotations

import math

from selfgeom.errors import ConfigError
from selfgeom.tta.config import OptimConfig

__all__ = ["learning_rate", "warmup_iterations"]


def warmup_iterations(config: OptimConfig) -> int:
    """``ceil(warmup * iterations)`` (5 % of 50 -> 3)."""
    return min(config.iterations, math.ceil(config.warmup * config.iterations - 1e-9))


def learning_rate(iteration: int, config: OptimConfig) -> float:
    """The rate of 0-based ``iteration`` in ``[0, config.iterations)``."""
    T = config.iterations
    if not 0 <= iteration < T:
        raise ConfigError(f"iteration {iteration} is outside [0, {T})")
    W = warmup_iterations(config)
    if iteration < W:
        return config.lr * (iteration + 1) / W
    span = T - W - 1
    p = 0.0 if span <= 0 else (iteration - W) / span
    return config.final_lr + (config.lr - config.final_lr) * 0.5 * (1.0 + math.cos(math.pi * p))
