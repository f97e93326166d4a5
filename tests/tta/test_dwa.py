"""Dynamic Weight Averaging against the formula, by hand."""

from __future__ import annotations

import json
import math

import pytest

from selfgeom.errors import ConfigError
from selfgeom.tta.dwa import DynamicWeightAveraging

# Reported losses of iterations 1..4 (a drops, then b grows; b's 3/1 ratio is clamped to 2).
LOSSES = [{"a": 4.0, "b": 1.0}, {"a": 2.0, "b": 1.0}, {"a": 1.0, "b": 3.0}, {"a": 0.9, "b": 3.0}]
# w_a = 2 e^{r_a} / (e^{r_a} + e^{r_b}) = 2 / (1 + e^{r_b - r_a}), computed by hand:
# iteration 3: r = (0.5, 1.0) -> 2 / (1 + e^0.5) = 0.755081
# iteration 4: r = (0.5, 2.0) -> 2 / (1 + e^1.5) = 0.364851
# iteration 5: r = (0.9, 1.0) -> 2 / (1 + e^0.1) = 0.950042
EXPECTED_W_A = [1.0, 1.0, 0.755081, 0.364851, 0.950042]


def test_weights_follow_the_formula_for_four_iterations() -> None:
    dwa = DynamicWeightAveraging(["a", "b"])
    for t, w_a in enumerate(EXPECTED_W_A):
        w = dwa.weights()
        assert w["a"] == pytest.approx(w_a, abs=1e-6), f"iteration {t + 1}"
        assert w["a"] + w["b"] == pytest.approx(2.0)
        if t < len(LOSSES):
            dwa.update(LOSSES[t])
    assert dwa.ratios() == pytest.approx({"a": 0.9, "b": 1.0})


def test_temperature_and_three_losses() -> None:
    dwa = DynamicWeightAveraging(["a", "b", "c"], temperature=2.0)
    dwa.update({"a": 1.0, "b": 1.0, "c": 1.0})
    dwa.update({"a": 0.5, "b": 1.0, "c": 2.0})  # r = 0.5, 1, 2
    e = [math.exp(0.25), math.exp(0.5), math.exp(1.0)]
    w = dwa.weights()
    for name, ek in zip("abc", e, strict=True):
        assert w[name] == pytest.approx(3 * ek / sum(e))


def test_unusable_history_keeps_ratio_one() -> None:
    dwa = DynamicWeightAveraging(["a", "b", "c"])
    dwa.update({"a": 1.0, "b": float("nan"), "c": 0.0})
    dwa.update({"a": 0.5, "b": 1.0, "c": 1.0})
    assert dwa.ratios() == {"a": 0.5, "b": 1.0, "c": 1.0}
    dwa.update({"a": 0.5, "b": float("nan"), "c": 0.0})
    assert dwa.ratios() == {"a": 1.0, "b": 1.0, "c": 1.0}
    assert dwa.weights() == pytest.approx({"a": 1.0, "b": 1.0, "c": 1.0})


def test_disabled_is_always_one() -> None:
    dwa = DynamicWeightAveraging(["a", "b"], enabled=False)
    for losses in LOSSES:
        dwa.update(losses)
        assert dwa.weights() == {"a": 1.0, "b": 1.0}


def test_state_dict_resumes_identically() -> None:
    full = DynamicWeightAveraging(["a", "b"])
    for losses in LOSSES[:3]:
        full.update(losses)
    state = json.loads(json.dumps(full.state_dict()))
    resumed = DynamicWeightAveraging(["a", "b"])
    resumed.load_state_dict(state)
    assert resumed.weights() == full.weights()
    resumed.update(LOSSES[3])
    full.update(LOSSES[3])
    assert resumed.weights() == full.weights()
    with pytest.raises(ConfigError):
        DynamicWeightAveraging(["a", "c"]).load_state_dict(state)
    with pytest.raises(ConfigError):
        DynamicWeightAveraging(["a", "b"], temperature=2.0).load_state_dict(state)


def test_validation() -> None:
    with pytest.raises(ConfigError):
        DynamicWeightAveraging([])
    with pytest.raises(ConfigError):
        DynamicWeightAveraging(["a", "a"])
    with pytest.raises(ConfigError):
        DynamicWeightAveraging(["a"], temperature=0.0)
    with pytest.raises(ConfigError):
        DynamicWeightAveraging(["a"], ratio_clamp=(2.0, 0.5))
    dwa = DynamicWeightAveraging(["a", "b"])
    with pytest.raises(ConfigError):
        dwa.update({"a": 1.0})
    with pytest.raises(ConfigError):
        dwa.update({"a": 1.0, "b": 1.0, "c": 1.0})
