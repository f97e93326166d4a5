"""The CLI is generated from the config types: every field reaches the config, nothing drifts."""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Literal

import pytest

from selfgeom.cli import build_parser, main
from selfgeom.cli.configargs import add_config_arguments, config_from_args, config_to_args
from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class Inner(StageConfig):
    lr: float = 1e-3
    steps: int = 10


@dataclasses.dataclass(frozen=True, kw_only=True)
class Outer(StageConfig):
    PRESETS = {"fast": {"name": "fast", "inner": {"steps": 2}}}
    name: str = "default"
    mode: Literal["a", "b"] = "a"
    flag: bool = False
    sizes: tuple[int, ...] = (1, 2)
    limit: int | None = None
    inner: Inner = dataclasses.field(default_factory=Inner)


def parse(argv: list[str]) -> Outer:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, Outer)
    return config_from_args(parser.parse_args(argv), Outer)


def test_defaults_equal_the_config_defaults() -> None:
    assert parse([]) == Outer()


def test_every_field_reaches_the_config() -> None:
    cfg = parse(
        ["--name", "x", "--mode", "b", "--flag", "--sizes", "3", "4", "5", "--limit", "7",
         "--inner.lr", "0.5", "--inner.steps", "3"]
    )
    assert cfg == Outer(name="x", mode="b", flag=True, sizes=(3, 4, 5), limit=7, inner=Inner(lr=0.5, steps=3))


def test_optional_none_and_negated_bool() -> None:
    cfg = parse(["--limit", "none", "--no-flag"])
    assert cfg.limit is None and cfg.flag is False


@pytest.mark.parametrize(
    "cfg",
    [
        Outer.preset("fast"),
        Outer(name="x", mode="b", flag=True, sizes=(3, 4, 5), limit=7, inner=Inner(lr=5e-5, steps=3)),
        Outer(limit=None, inner=Inner(lr=0.25)),
    ],
)
def test_config_to_args_round_trips(cfg: Outer) -> None:
    base = Outer.preset("fast", flag=True, limit=3)  # every kind of field, a negated bool included
    assert parse(["--preset", "fast", "--flag", "--limit", "3", *config_to_args(cfg, base)]) == cfg
    assert config_to_args(cfg, cfg) == []
    skipped = config_to_args(cfg, base, skip=frozenset({"limit"}))
    assert "--limit" not in skipped and ("--no-flag" in skipped) == (not cfg.flag)


def test_preset_then_overrides() -> None:
    cfg = parse(["--preset", "fast", "--inner.lr", "0.1"])
    assert cfg.name == "fast" and cfg.inner.steps == 2 and cfg.inner.lr == 0.1


def test_config_file_is_strict(tmp_path) -> None:
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"mode": "b", "inner": {"steps": 5}}))
    assert parse(["--config", str(good)]) == Outer(mode="b", inner=Inner(steps=5))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"typo": 1}))
    with pytest.raises(ConfigError, match="unknown keys"):
        parse(["--config", str(bad)])


def test_invalid_choice_is_rejected() -> None:
    with pytest.raises(SystemExit):
        parse(["--mode", "c"])


def test_real_parser_builds_and_env_runs(capsys) -> None:
    parser = build_parser()
    assert {"demo", "env", "selfcheck"} <= set(parser._subparsers._group_actions[0].choices)
    assert main(["env"]) == 0
    out = capsys.readouterr().out
    assert "torch" in out and "cpu cores" in out
