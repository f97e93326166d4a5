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


def test_the_demo_runs_on_one_torch_thread_unless_told_otherwise() -> None:
    """The demo reproduces the benchmarks' figures, all measured on one thread (the adaptation lands elsewhere
    on another thread count); ``--torch-threads none`` leaves torch's default, as a plain run does."""
    from selfgeom.demo import DemoConfig

    assert RunConfig.preset("demo").torch_threads == RunConfig.preset("fast").torch_threads == 1
    assert RunConfig().torch_threads is None
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, DemoConfig)
    assert config_from_args(parser.parse_args([]), DemoConfig).run_config().torch_threads == 1
    told = config_from_args(parser.parse_args(["--torch-threads", "none"]), DemoConfig)
    assert told.run_config().torch_threads is None
    # the thread count is an execution field: the demo's stage configs (and keys) are those of any thread count
    assert told.run_config().stage_config("adapt") == DemoConfig().run_config().stage_config("adapt")
