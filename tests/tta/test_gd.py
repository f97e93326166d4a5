"""Gradient Disentanglement projections and per-loss gradients."""

from __future__ import annotations

import logging
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.tta import gd
from selfgeom.tta.gd import disentangle, flatten_grads, per_loss_gradients, unflatten

G_MVC = torch.tensor([1.0, 2.0, -1.0], dtype=torch.float64)
G_EC = torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)  # <g_mvc, g_ec> = -2, |g_ec|^2 = 2, |g_mvc|^2 = 6


def test_ec_preserving_is_the_paper_projection() -> None:
    m, e, cos = disentangle(G_MVC, G_EC, "ec_preserving")
    torch.testing.assert_close(m, torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64))  # g_mvc + g_ec
    torch.testing.assert_close(e, G_EC)
    assert abs(float(m @ G_EC)) < 1e-12
    assert cos == pytest.approx(-2.0 / math.sqrt(12.0))


def test_mvc_preserving_and_bidirectional_use_the_original_gradients() -> None:
    m, e, _ = disentangle(G_MVC, G_EC, "mvc_preserving")
    torch.testing.assert_close(m, G_MVC)
    torch.testing.assert_close(e, G_EC + G_MVC / 3.0)  # g_ec - (-2 / 6) g_mvc
    assert abs(float(e @ G_MVC)) < 1e-12
    m2, e2, _ = disentangle(G_MVC, G_EC, "bidirectional")
    torch.testing.assert_close(m2, G_MVC + G_EC)
    torch.testing.assert_close(e2, G_EC + G_MVC / 3.0)
    m3, e3, cos = disentangle(G_MVC, G_EC, "none")
    torch.testing.assert_close(m3, G_MVC)
    torch.testing.assert_close(e3, G_EC)
    assert cos == pytest.approx(-2.0 / math.sqrt(12.0))
    assert m3 is not G_MVC  # new tensors, inputs untouched
    torch.testing.assert_close(G_MVC, torch.tensor([1.0, 2.0, -1.0], dtype=torch.float64))


def test_on_conflict_only_projects_obtuse_pairs_only() -> None:
    m, _, _ = disentangle(G_MVC, -G_EC, "ec_preserving", on_conflict_only=True)  # acute: kept
    torch.testing.assert_close(m, G_MVC)
    m, _, _ = disentangle(G_MVC, -G_EC, "ec_preserving")  # the paper projects always
    assert abs(float(m @ G_EC)) < 1e-12
    m, _, _ = disentangle(G_MVC, G_EC, "ec_preserving", on_conflict_only=True)  # obtuse: projected
    torch.testing.assert_close(m, G_MVC + G_EC)


def test_zero_norm_skips_the_projection() -> None:
    z = torch.zeros(3, dtype=torch.float64)
    m, e, cos = disentangle(G_MVC, z, "bidirectional")
    torch.testing.assert_close(m, G_MVC)
    torch.testing.assert_close(e, z)
    assert math.isnan(cos)
    m, e, cos = disentangle(z, G_EC, "bidirectional")
    torch.testing.assert_close(m, z)
    torch.testing.assert_close(e, G_EC)
    assert math.isnan(cos)


def test_disentangle_validates() -> None:
    with pytest.raises(ConfigError):
        disentangle(G_MVC, G_EC, "pcgrad")  # type: ignore[arg-type]
    with pytest.raises(ShapeError):
        disentangle(G_MVC, G_EC[:2], "ec_preserving")
    with pytest.raises(ShapeError):
        disentangle(G_MVC[None], G_EC[None], "ec_preserving")
    with pytest.raises(ShapeError):
        disentangle(G_MVC, G_EC.float(), "ec_preserving")


vectors = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=8, max_size=8)


@settings(max_examples=80, deadline=None)
@given(vectors, vectors, st.sampled_from(["ec_preserving", "mvc_preserving", "bidirectional", "none"]))
def test_projection_properties(a: list[float], b: list[float], mode: str) -> None:
    g_mvc, g_ec = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)
    m, e, cos = disentangle(g_mvc, g_ec, mode)  # type: ignore[arg-type]
    n_mvc, n_ec = float(g_mvc.norm()), float(g_ec.norm())
    scale = max(n_mvc, 1.0) * max(n_ec, 1.0)
    if mode in ("ec_preserving", "bidirectional") and n_ec > 0:
        assert abs(float(m @ g_ec)) <= 1e-9 * scale
    if mode in ("mvc_preserving", "bidirectional") and n_mvc > 0:
        assert abs(float(e @ g_mvc)) <= 1e-9 * scale
    if mode in ("ec_preserving", "none"):
        torch.testing.assert_close(e, g_ec)
    if mode in ("mvc_preserving", "none"):
        torch.testing.assert_close(m, g_mvc)
    # a projection never lengthens a vector, and removes only the other vector's direction
    assert float(m.norm()) <= n_mvc * (1 + 1e-12) + 1e-12
    assert float(e.norm()) <= n_ec * (1 + 1e-12) + 1e-12
    if n_mvc > 0 and n_ec > 0:
        assert -1.0 - 1e-12 <= cos <= 1.0 + 1e-12
    else:
        assert math.isnan(cos)


def test_flatten_unflatten_roundtrip() -> None:
    params = [torch.zeros(2, 3), torch.zeros(4), torch.zeros(1, 1, 2)]
    grads = [torch.arange(6.0).reshape(2, 3), None, torch.tensor([[[7.0, 8.0]]])]
    vec = flatten_grads(grads, params)
    torch.testing.assert_close(vec, torch.tensor([0, 1, 2, 3, 4, 5, 0, 0, 0, 0, 7, 8], dtype=torch.float32))
    parts = unflatten(vec, params)
    assert [p.shape for p in parts] == [p.shape for p in params]
    torch.testing.assert_close(parts[2], grads[2])
    with pytest.raises(ShapeError):
        unflatten(vec[:-1], params)
    with pytest.raises(ShapeError):
        flatten_grads(grads[:2], params)
    with pytest.raises(ShapeError):
        flatten_grads([torch.zeros(6), None, None], params)


def _two_losses() -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
    gen = torch.Generator().manual_seed(0)
    w1 = torch.randn(4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    w2 = torch.randn(3, generator=gen, dtype=torch.float64, requires_grad=True)
    unused = torch.randn(2, generator=gen, dtype=torch.float64, requires_grad=True)
    x = torch.randn(5, 4, generator=gen, dtype=torch.float64)
    h = torch.tanh(x @ w1)
    losses = {"mvc": (h @ w2).pow(2).mean(), "ec": h.abs().sum() + w2.sin().sum(), "aux": (w1**3).sum()}
    return losses, [w1, w2, unused]


@pytest.mark.parametrize("batched", [True, False])
def test_per_loss_gradients_match_autograd(batched: bool, caplog: pytest.LogCaptureFixture) -> None:
    losses, params = _two_losses()
    expected = {
        n: flatten_grads(torch.autograd.grad(v, params, retain_graph=True, allow_unused=True), params)
        for n, v in losses.items()
    }
    with caplog.at_level(logging.WARNING, logger="selfgeom.tta.gd"):
        got = per_loss_gradients(losses, params, batched=batched)
    assert not caplog.records  # the batched path works (no fallback)
    assert list(got) == ["mvc", "ec", "aux"]
    for n in losses:
        torch.testing.assert_close(got[n], expected[n])
        assert bool((got[n][-2:] == 0).all())  # the unused parameter


def test_per_loss_gradients_fall_back_when_batching_fails(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    losses, params = _two_losses()
    expected = per_loss_gradients(losses, params, retain_graph=True, batched=False)

    def no_batching_rule(*args: object, **kwargs: object) -> torch.Tensor:
        raise RuntimeError("Batching rule not implemented for aten::fake")

    monkeypatch.setattr(gd, "_batched", no_batching_rule)
    with caplog.at_level(logging.WARNING, logger="selfgeom.tta.gd"):
        got = per_loss_gradients(losses, params, retain_graph=True, batched=True)
    assert "falling back" in caplog.text
    for n in losses:
        torch.testing.assert_close(got[n], expected[n])
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="selfgeom.tta.gd"):
        got = per_loss_gradients(losses, params)  # CPU default: sequential, never tries batching
    assert not caplog.records
    for n in losses:
        torch.testing.assert_close(got[n], expected[n])
    with pytest.raises(ShapeError):
        per_loss_gradients({"x": torch.ones(2, requires_grad=True)}, params)
