"""Shape and dtype checks shared by the geometry modules.

Every public geometry function validates its tensor arguments with these helpers, so a wrong
shape fails early with a :class:`~selfgeom.errors.ShapeError` that names the argument, the
expected trailing shape and the shape received, instead of an opaque broadcasting error deep
inside a matmul.
"""

from __future__ import annotations

import torch

from selfgeom.errors import ShapeError

__all__ = ["broadcast_batch", "check_pose", "check_same_dtype", "check_tensor"]


def _fmt(shape: tuple[int | None, ...]) -> str:
    return "(*B, " + ", ".join("?" if d is None else str(d) for d in shape) + ")"


def check_tensor(
    name: str, x: object, trailing: tuple[int | None, ...]
) -> torch.Tensor:
    """Require a floating-point tensor whose last dims equal ``trailing`` (``None`` = any size).

    Returns ``x`` unchanged so the call can be used inline.
    """
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ShapeError(f"{name} must have a floating dtype, got {x.dtype}")
    n = len(trailing)
    if x.ndim < n or any(
        want is not None and got != want
        for want, got in zip(trailing, x.shape[x.ndim - n :], strict=True)
    ):
        raise ShapeError(
            f"{name} must have shape {_fmt(trailing)}, got {tuple(x.shape)}"
        )
    return x


def check_pose(name: str, x: object) -> torch.Tensor:
    """Require a rigid transform of shape ``(*B, 3, 4)`` or ``(*B, 4, 4)``."""
    if (
        isinstance(x, torch.Tensor)
        and x.ndim >= 2
        and tuple(x.shape[-2:]) in ((3, 4), (4, 4))
    ):
        return check_tensor(name, x, tuple(x.shape[-2:]))
    t = check_tensor(name, x, ())
    raise ShapeError(
        f"{name} must have shape (*B, 3, 4) or (*B, 4, 4), got {tuple(t.shape)}"
    )


def check_same_dtype(**tensors: torch.Tensor) -> torch.dtype:
    """Require all tensors to share one dtype (no silent float32/float64 promotion)."""
    dtypes = {name: t.dtype for name, t in tensors.items()}
    if len(set(dtypes.values())) > 1:
        listing = ", ".join(f"{n}={d}" for n, d in dtypes.items())
        raise ShapeError(f"arguments must share one dtype, got {listing}")
    return next(iter(dtypes.values()))


def broadcast_batch(**batch_shapes: tuple[int, ...]) -> tuple[int, ...]:
    """Broadcast the leading (batch) shapes of several arguments, as torch would.

    Raises:
        ShapeError: when the batch shapes do not broadcast; the message lists every shape.
    """
    try:
        return tuple(torch.broadcast_shapes(*batch_shapes.values()))
    except RuntimeError as exc:
        listing = ", ".join(f"{n}={tuple(s)}" for n, s in batch_shapes.items())
        raise ShapeError(f"batch dimensions do not broadcast: {listing}") from exc
