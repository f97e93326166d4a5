"""Huber robustification of per-element residuals with a MAD-based threshold (paper Supp.,
Eqs. huber_delta and huber_loss).

- ``sigma = 1.4826 * median(|r|)`` (:func:`mad_sigma`): the paper's scale is the median of the
  absolute residuals, not of the deviations from their median (residuals here are
  non-negative distances whose ideal value is 0). ``median`` is torch's lower median (the
  smaller middle value for an even count), as in :mod:`selfgeom.matching.filtering`.
- ``delta = 1.345 * sigma`` (:func:`huber_delta`); ``drop_top`` first removes the largest share
  of ``|r|`` (the paper sets the MVC/EC deltas once from the baseline residuals after removing
  the top 10 %, ``drop_top=0.1``).
- ``H_delta(r) = r^2 / 2`` if ``|r| <= delta`` else ``delta (|r| - delta / 2)`` (:func:`huber`).

Thresholds are statistics of the data, not functions to differentiate: :func:`mad_sigma` and
:func:`huber_delta` return detached 0-dim tensors. Entries that are masked out by ``valid`` or
are not finite never enter a statistic; with no usable entry the statistic is ``nan``.
"""

from __future__ import annotations

import logging

import torch

from selfgeom.errors import ConfigError, ShapeError

logger = logging.getLogger(__name__)

__all__ = ["HUBER_K", "MAD_TO_SIGMA", "huber", "huber_delta", "mad_sigma"]

MAD_TO_SIGMA = 1.4826
"""Makes the median absolute value a standard deviation for zero-mean Gaussian data."""
HUBER_K = 1.345
"""Huber's tuning constant (95 % efficiency under Gaussian noise), in units of sigma."""


def _usable_abs(r: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Flat ``|r|`` of the entries that are valid and finite (detached)."""
    if not isinstance(r, torch.Tensor) or not r.is_floating_point():
        raise ShapeError(f"r must be a floating torch.Tensor, got {type(r).__name__}")
    a = r.detach().abs()
    ok = torch.isfinite(a)
    if valid is not None:
        if not isinstance(valid, torch.Tensor) or valid.shape != r.shape:
            got = tuple(valid.shape) if isinstance(valid, torch.Tensor) else type(valid).__name__
            raise ShapeError(f"valid must be a bool tensor of r's shape {tuple(r.shape)}, got {got}")
        ok = ok & valid.to(torch.bool)
    return a[ok]


def _lower_median(a: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if a.numel() == 0:
        return torch.full((), float("nan"), dtype=like.dtype, device=like.device)
    return a.median()


def mad_sigma(r: torch.Tensor, *, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Robust scale ``1.4826 * median(|r|)`` over the valid finite entries of ``r`` (any shape).

    Returns:
        detached 0-dim tensor of ``r``'s dtype; ``nan`` when no entry is usable.
    """
    return MAD_TO_SIGMA * _lower_median(_usable_abs(r, valid), r)


def huber_delta(
    r: torch.Tensor,
    *,
    drop_top: float = 0.0,
    valid: torch.Tensor | None = None,
    floor: float = 0.0,
) -> torch.Tensor:
    """Huber threshold ``1.345 * 1.4826 * median(|r|)`` after dropping the top ``drop_top`` share.

    Of the ``n`` usable entries the ``floor(drop_top * n)`` largest ``|r|`` are removed (at least
    one entry is always kept). ``floor`` is a lower bound on the result (same unit as ``r``),
    for callers that must avoid ``delta = 0`` (then ``H_delta`` is identically 0).

    Args:
        r: residuals, any shape.
        drop_top: share in ``[0, 1)`` of the largest ``|r|`` to ignore.
        valid: bool mask of ``r``'s shape.
        floor: minimum returned value, ``>= 0``.

    Returns:
        detached 0-dim tensor; ``nan`` when no entry is usable.
    """
    if not 0.0 <= drop_top < 1.0:
        raise ConfigError(f"huber_delta: drop_top must be in [0, 1), got {drop_top}")
    if floor < 0:
        raise ConfigError(f"huber_delta: floor must be >= 0, got {floor}")
    a = _usable_abs(r, valid)
    n_drop = int(drop_top * a.numel())
    if n_drop:
        a = torch.sort(a).values[: a.numel() - n_drop]
    delta = HUBER_K * MAD_TO_SIGMA * _lower_median(a, r)
    return delta.clamp_min(floor) if floor > 0 else delta


def huber(r: torch.Tensor, delta: torch.Tensor | float) -> torch.Tensor:
    """Huber loss ``H_delta(r)`` element-wise (same shape as ``r``; ``delta`` broadcasts).

    Differentiable everywhere: the gradient is ``r`` inside and ``delta * sign(r)`` outside.
    """
    if not isinstance(r, torch.Tensor) or not r.is_floating_point():
        raise ShapeError(f"r must be a floating torch.Tensor, got {type(r).__name__}")
    delta = torch.as_tensor(delta, dtype=r.dtype, device=r.device)
    if bool((delta < 0).any()):
        raise ConfigError(f"huber: delta must be >= 0, got {delta}")
    a = r.abs()
    return torch.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))
