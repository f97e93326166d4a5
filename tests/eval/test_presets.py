"""Per-dataset constants (selfgeom.eval.presets) against the protocol table §3.3."""

from __future__ import annotations

import pytest

from selfgeom.errors import ConfigError
from selfgeom.eval.presets import DATASETS, EvalPreset, get_preset

# dataset: (voxel_length, sdf_trunc, depth_trunc, F threshold, eval voxel, fusion_hw, crop margin)
PROTOCOL = {
    "7scenes": (0.0078125, 0.04, 1e6, 0.05, 0.0078125, None, None),
    "eth3d": (0.0390625, 0.20, 1e5, 0.25, 0.0390625, None, None),
    "scannetpp": (0.02, 0.15, 5.0, 0.05, 0.02, (768, 1024), 0.1),
    "hiroom": (0.0078125, 0.04, 1e4, 0.05, 0.0078125, None, None),
}


@pytest.mark.parametrize("name", sorted(PROTOCOL))
def test_protocol_constants(name: str) -> None:
    p = get_preset(name)
    got = (
        p.tsdf_voxel_length_m,
        p.tsdf_sdf_trunc_m,
        p.tsdf_depth_trunc_m,
        p.fscore_threshold_m,
        p.eval_voxel_m,
        p.fusion_hw,
        p.crop_margin_m,
    )
    for value, expected in zip(got, PROTOCOL[name]):
        assert value == pytest.approx(expected, rel=1e-12) if isinstance(expected, float) else value == expected
    assert p.dataset == name and p.num_sample_points == 1_000_000 and p.sample_seed == 42


def test_synthetic_and_registry() -> None:
    s = get_preset("synthetic")
    assert s == EvalPreset() and s.dataset == "synthetic"
    assert s.tsdf_sdf_trunc_m == pytest.approx(5 * s.tsdf_voxel_length_m) and s.eval_voxel_m == s.tsdf_voxel_length_m
    assert set(DATASETS) == set(EvalPreset.PRESETS)
    assert get_preset("7scenes", num_sample_points=1000).num_sample_points == 1000
    assert get_preset("hiroom").key() == get_preset("hiroom").key() != get_preset("7scenes").key()


def test_invalid() -> None:
    with pytest.raises(ConfigError):
        get_preset("dtu")
    with pytest.raises(ConfigError):
        get_preset("synthetic", eval_voxel_m=0.0)
    with pytest.raises(ConfigError):
        get_preset("synthetic", num_sample_points=0)
    with pytest.raises(ConfigError):
        EvalPreset.from_dict({"voxel": 0.1})
