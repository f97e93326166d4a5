"""RunConfig.objective: one switch selects the TTA method with its own preset."""

from __future__ import annotations

import argparse

import pytest

from selfgeom.cli.configargs import add_config_arguments, config_from_args
from selfgeom.errors import ConfigError
from selfgeom.pipeline.config import RunConfig
from selfgeom.tta.config import TTAConfig


@pytest.mark.parametrize("objective", ["tco", "free-geometry"])
def test_a_peer_objective_brings_its_own_preset(objective: str) -> None:
    adapt = RunConfig.preset("demo", objective=objective).stage_config("adapt")
    assert adapt.tta == TTAConfig.preset(objective)
    assert adapt.tta.objective == objective and adapt.tta.lora != TTAConfig.preset("sg-tiny").lora


def test_self_geometry_keeps_the_configured_tta_and_none_changes_nothing() -> None:
    demo = RunConfig.preset("demo")
    assert RunConfig.preset("demo", objective="self-geometry").stage_config("adapt") == demo.stage_config("adapt")
    assert demo.stage_config("adapt").tta.objective == "self-geometry"
    with pytest.raises(ConfigError, match="objective"):
        RunConfig(objective="pcgrad")


def test_the_cli_option_sets_it() -> None:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, RunConfig)
    cfg = config_from_args(parser.parse_args(["--preset", "demo", "--objective", "tco"]), RunConfig)
    assert cfg.objective == "tco" and cfg.stage_config("adapt").tta.objective == "tco"
