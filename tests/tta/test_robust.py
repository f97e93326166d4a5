"""Huber robustification: MAD scale, threshold rule, piecewise loss."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.tta.robust import huber, huber_delta, mad_sigma


def test_mad_sigma_hand_computation() -> None:
    r = torch.tensor([3.0, -1.0, 2.0, -5.0, 0.5])  # |r| sorted: 0.5 1 2 3 5 -> median 2
    assert mad_sigma(r).item() == pytest.approx(1.4826 * 2.0)
    # even count: torch's lower median (1, 2, 3, 5 -> 2)
    assert mad_sigma(torch.tensor([1.0, -2.0, 3.0, 5.0])).item() == pytest.approx(1.4826 * 2.0)


def test_mad_sigma_ignores_masked_and_non_finite_entries() -> None:
    r = torch.tensor([[1.0, 2.0, float("nan")], [float("inf"), 3.0, 100.0]])
    valid = torch.tensor([[True, True, True], [True, True, False]])
    assert mad_sigma(r, valid=valid).item() == pytest.approx(1.4826 * 2.0)
    assert math.isnan(mad_sigma(r, valid=torch.zeros_like(valid)).item())


def test_huber_delta_drop_top_hand_computation() -> None:
    r = torch.arange(1.0, 11.0)  # 1..10
    k = 1.345 * 1.4826
    assert huber_delta(r).item() == pytest.approx(k * 5.0)  # lower median of 1..10
    assert huber_delta(r, drop_top=0.1).item() == pytest.approx(k * 5.0)  # 1..9 -> 5
    assert huber_delta(r, drop_top=0.25).item() == pytest.approx(k * 4.0)  # drop 2: 1..8 -> 4
    assert huber_delta(-r, drop_top=0.5).item() == pytest.approx(k * 3.0)  # |r|: 1..5 -> 3
    assert huber_delta(torch.zeros(4), floor=0.5).item() == 0.5


def test_huber_delta_is_detached_and_validates() -> None:
    r = torch.rand(20, requires_grad=True)
    assert not huber_delta(r, drop_top=0.1).requires_grad
    assert not mad_sigma(r).requires_grad
    with pytest.raises(ConfigError):
        huber_delta(r, drop_top=1.0)
    with pytest.raises(ShapeError):
        huber_delta(r, valid=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ShapeError):
        mad_sigma(torch.arange(3))


def test_huber_piecewise_values() -> None:
    r = torch.tensor([-3.0, -1.0, 0.0, 0.5, 2.0, 4.0], dtype=torch.float64)
    expected = torch.tensor([2 * (3 - 1), 0.5, 0.0, 0.125, 2 * (2 - 1), 2 * (4 - 1)], dtype=torch.float64)
    torch.testing.assert_close(huber(r, 2.0), expected)
    torch.testing.assert_close(huber(r, torch.tensor(2.0, dtype=torch.float64)), expected)
    with pytest.raises(ConfigError):
        huber(r, -1.0)


def test_huber_gradcheck() -> None:
    r = torch.tensor([-3.1, -0.7, 0.3, 1.2, 2.6], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: huber(x, 1.5), (r,))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=1, max_size=30),
    st.floats(0.0, 100.0, allow_nan=False),
)
def test_huber_properties(values: list[float], delta: float) -> None:
    r = torch.tensor(values, dtype=torch.float64, requires_grad=True)
    h = huber(r, delta)
    a = r.detach().abs()
    assert bool((h >= 0).all())
    assert bool((h <= 0.5 * a * a + 1e-9).all())  # never above the quadratic
    inside = a <= delta
    torch.testing.assert_close(h[inside], 0.5 * a[inside] ** 2)
    (g,) = torch.autograd.grad(h.sum(), r)
    assert bool((g.abs() <= max(delta, 0.0) + 1e-9).all())  # bounded influence
    assert bool(torch.isfinite(g).all())
