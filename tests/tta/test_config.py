"""TTAConfig presets (paper values, ablations) and the learning-rate schedule."""

from __future__ import annotations

import itertools
import math

import pytest

from selfgeom.errors import ConfigError
from selfgeom.stages.adapt import AdaptConfig
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.schedule import learning_rate, warmup_iterations


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_paper_preset_has_the_paper_values() -> None:
    c = TTAConfig.preset("paper")
    assert (c.optim.iterations, c.optim.lr, c.optim.weight_decay, c.optim.warmup, c.optim.final_lr, c.optim.clip) == (
        50,
        5e-5,
        0.05,
        0.05,
        1e-8,
        5.0,
    )
    assert (c.lora.r, c.lora.alpha, c.lora.dropout) == (64, 64.0, 0.1)
    assert c.losses.enabled() == ("mvc", "ec", "pc", "eds", "bdc")
    assert all(getattr(c.losses, f"lambda_{k}") == 1.0 for k in c.losses.enabled())
    assert c.losses.huber and c.losses.huber_drop_top == 0.1 and c.losses.bdc_q == 0.5 and c.losses.pc_alpha == 0.85
    assert (c.dwa.enabled, c.dwa.temperature, c.dwa.ratio_clamp) == (True, 1.0, (0.5, 2.0))
    assert c.gd == "ec_preserving" and c.gd_scope == "mvc" and c.refilter
    assert (c.fan.bin_width_deg, c.fan.target, c.fan.order, c.fan.views_per_bin) == (15.0, "grv", "sequential", 1)
    assert (c.filter.use_ec, c.filter.use_mvc) == (True, True)


@pytest.mark.parametrize(
    ("name", "changed"),
    [
        ("no-mvc", {"losses.use_mvc": False}),
        ("no-ec", {"losses.use_ec": False}),
        ("gd-none", {"gd": "none"}),
        ("gd-mvc-preserving", {"gd": "mvc_preserving"}),
        ("gd-bidirectional", {"gd": "bidirectional"}),
        ("fixed-target", {"fan.target": "fixed0"}),
        ("dynamic-target", {"fan.target": "dynamic"}),
        ("bin30", {"fan.bin_width_deg": 30.0}),
        ("bin45", {"fan.bin_width_deg": 45.0}),
        ("order-asc", {"fan.order": "asc_matches"}),
        ("order-desc", {"fan.order": "desc_matches"}),
        ("no-refilter", {"refilter": False}),
    ],
)
def test_ablation_presets_change_only_their_field(name: str, changed: dict) -> None:
    paper, ablation = _flat(TTAConfig.preset("paper").to_dict()), _flat(TTAConfig.preset(name).to_dict())
    diff = {k: ablation[k] for k in paper if paper[k] != ablation[k]}
    assert diff == changed


def test_smoke_and_sg_tiny_presets_build_and_adapt_config_mirrors_them() -> None:
    presets = TTAConfig.presets()
    assert presets["smoke"].optim.iterations <= 5
    sg = presets["sg-tiny"]
    assert sg.optim.iterations == 100 and sg.supervision == "all_pairs" and sg.select == "fixed_batch"
    assert sg.losses.delta_mode == "reestimate" and sg.fan.views_per_bin >= 12  # every view, every iteration
    paper = presets["paper"]  # the paper's choices
    assert (paper.supervision, paper.select, paper.losses.delta_mode) == ("target", "train_batch", "baseline")
    for name, cfg in presets.items():
        assert AdaptConfig.preset(name).tta == cfg
    assert TTAConfig.from_json(presets["sg-tiny"].to_json()) == presets["sg-tiny"]


def test_strict_parsing() -> None:
    with pytest.raises(ConfigError):
        TTAConfig.from_dict({"optim": {"iterations": 0}})
    with pytest.raises(ConfigError):
        TTAConfig.from_dict(
            {"losses": {"use_mvc": False, "use_ec": False, "use_pc": False, "use_eds": False, "use_bdc": False}}
        )
    with pytest.raises(ConfigError):
        TTAConfig.from_dict({"gd": "sideways"})
    with pytest.raises(ConfigError):
        TTAConfig.from_dict({"unknown": 1})


def test_schedule_warmup_then_cosine_to_final() -> None:
    o = TTAConfig.preset("paper").optim
    assert warmup_iterations(o) == 3  # ceil(0.05 * 50)
    lrs = [learning_rate(t, o) for t in range(o.iterations)]
    assert lrs[:3] == pytest.approx([o.lr / 3, 2 * o.lr / 3, o.lr])
    assert lrs[3] == pytest.approx(o.lr) and lrs[-1] == pytest.approx(o.final_lr)
    mid = 3 + (o.iterations - 4) / 2
    assert learning_rate(int(mid), o) == pytest.approx(
        o.final_lr + (o.lr - o.final_lr) * 0.5 * (1 + math.cos(math.pi * 0.5))
    )
    assert all(a >= b for a, b in itertools.pairwise(lrs[3:]))
    with pytest.raises(ConfigError):
        learning_rate(o.iterations, o)
    one = o.replace(iterations=1, warmup=0.0)
    assert learning_rate(0, one) == o.lr
