"""The CLI is generated from the config types: every field reaches the config, nothing drifts."""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Literal

import pytest

from selfgeom.cli import build_parser, main
from selfgeom.cli.configargs import (
    add_config_arguments,
    bool_values_as_flags,
    config_from_args,
    config_to_args,
    field_help,
)
from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig
from tests.schemas.toy_configs import Inner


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
        [
            "--name",
            "x",
            "--mode",
            "b",
            "--flag",
            "--sizes",
            "3",
            "4",
            "5",
            "--limit",
            "7",
            "--inner.lr",
            "0.5",
            "--inner.steps",
            "3",
        ]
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


# ---- help text, bool values, tuples of Literal: every field type of every command -----------


@dataclasses.dataclass(frozen=True, kw_only=True)
class Documented(StageConfig):
    """Every field type the generator maps, each documented by an attribute docstring."""

    sources: tuple[Literal["baseline", "predict", "colmap_reference"], ...] = ("baseline",)
    """Prediction sets to score."""
    guard: bool = True
    """Keep the baseline if the held-out residuals get worse.

    A second paragraph is left out of the help."""
    clamp: tuple[float, float] = (0.5, 2.0)
    """Lower and upper ratio."""
    ids: tuple[int, ...] = ()
    """Some ids; empty by default."""
    scale: float | None = None
    """An optional number (``none`` unsets it)."""
    label: str | None = "x"
    """An optional text."""
    mode: Literal[0, 1] = 0
    """An int choice."""
    with_help: int = dataclasses.field(default=3, metadata={"help": "metadata help wins"})
    """Not shown."""


def _documented(argv: list[str]) -> Documented:
    parser = argparse.ArgumentParser()
    parser.add_argument("source", nargs="?")
    add_config_arguments(parser, Documented)
    args = parser.parse_args(bool_values_as_flags(argv, parser))
    args.__dict__.pop("source")
    return config_from_args(args, Documented)  # type: ignore[return-value]


def test_help_comes_from_attribute_docstrings() -> None:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, Documented)
    text = " ".join(parser.format_help().split())
    assert "Prediction sets to score. (default: ('baseline',))" in text
    assert "Keep the baseline if the held-out residuals get worse." in text and "second paragraph" not in text
    assert "metadata help wins" in text and "Not shown" not in text
    assert field_help(Documented, next(f for f in dataclasses.fields(Documented) if f.name == "ids")) == (
        "Some ids; empty by default."
    )


def test_tuple_of_literal_bool_values_and_optional_fields_parse() -> None:
    cfg = _documented(
        ["--sources", "baseline", "colmap_reference", "--guard", "false", "--clamp", "0.25", "4",
         "--ids", "--scale", "1.5", "--label", "none", "--mode", "1"]
    )  # fmt: skip
    assert cfg == Documented(
        sources=("baseline", "colmap_reference"), guard=False, clamp=(0.25, 4.0), ids=(), scale=1.5, label=None, mode=1
    )
    assert _documented(["--guard=no"]).guard is False and _documented(["--no-guard", "--guard", "yes"]).guard is True
    with pytest.raises(SystemExit):
        _documented(["--sources", "baseline", "adapted"])  # not a choice
    with pytest.raises(ConfigError, match="expected true or false"):
        _documented(["--guard=maybe"])


def test_a_bool_flag_does_not_swallow_the_positional(tmp_path) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("source", nargs="?")
    add_config_arguments(parser, Documented)
    for argv in (["--guard", "data/dir"], ["data/dir", "--guard"], ["--no-guard", "data/dir"]):
        args = parser.parse_args(bool_values_as_flags(argv, parser))
        assert args.source == "data/dir", argv


@pytest.mark.parametrize(
    "cfg",
    [
        Documented(),
        Documented(sources=("predict", "baseline"), guard=False, clamp=(1.0, 3.0), ids=(4, 5), scale=0.5,
                   label=None, mode=1, with_help=7),
        Documented(ids=(), scale=None, label="ünïcode text"),
    ],
)  # fmt: skip
def test_every_field_type_round_trips(cfg: Documented) -> None:
    assert _documented(config_to_args(cfg, Documented())) == cfg
    # against a non-default base: parse the base's options first, then the difference
    base = Documented(sources=("colmap_reference",), ids=(1,), scale=2.0, label="y", mode=1, guard=False)
    assert _documented([*config_to_args(base, Documented()), *config_to_args(cfg, base)]) == cfg


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    return build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr,return-value]


def _leaf_fields(cls: type[StageConfig], prefix: str = "") -> list[tuple[str, type[StageConfig], dataclasses.Field]]:
    from typing import get_type_hints

    from selfgeom.cli.configargs import _strip_optional

    out = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, _ = _strip_optional(hints[f.name])
        if isinstance(tp, type) and issubclass(tp, StageConfig):
            out += _leaf_fields(tp, prefix + f.name + ".")
        else:
            out.append((prefix + f.name, cls, f))
    return out


def test_help_of_every_command_parses_and_documents_its_own_fields(capsys) -> None:
    from selfgeom.cli import _commands

    for name, cmd in _commands().items():
        with pytest.raises(SystemExit) as exit_info:
            main([name, "--help"])
        assert exit_info.value.code == 0
        text = capsys.readouterr().out
        assert text.startswith(f"usage: selfgeom {name}")
        for dotted, cls, f in _leaf_fields(cmd.config):
            flag = "--" + dotted.replace("_", "-")
            assert flag in text, (name, flag)
            assert field_help(cls, f), f"{cls.__module__}.{cls.__name__}.{f.name} has no help text"


def test_every_preset_of_every_command_round_trips_through_the_command_line() -> None:
    from selfgeom.cli import _commands

    subs = _subparsers()
    for name, cmd in _commands().items():
        for preset in [cmd.config(), *cmd.config.presets().values()]:
            lead = [str(getattr(preset, cmd.positional))] if cmd.positional else []
            argv = bool_values_as_flags(lead + config_to_args(preset, cmd.config()), subs[name])
            args = subs[name].parse_args(argv)
            args.__dict__.pop("source", None)  # run's dataset argument: not a config field
            assert config_from_args(args, cmd.config) == preset, (name, argv)


def test_the_issue_examples_parse() -> None:
    subs = _subparsers()
    run = subs["run"]
    args = run.parse_args(bool_values_as_flags(["--evaluate.sources", "baseline", "--predict.guard", "false"], run))
    args.__dict__.pop("source")
    from selfgeom.pipeline.config import RunConfig

    cfg = config_from_args(args, RunConfig)
    assert cfg.evaluate.sources == ("baseline",) and cfg.predict.guard is False  # type: ignore[attr-defined]
    args = run.parse_args(bool_values_as_flags(["--predict.guard", "data/scenes"], run))
    assert args.source == "data/scenes" and args.predict__guard is True
    text = " ".join(run.format_help().split())
    for documented in ("fewest that constrain a fundamental matrix", "Rank of the update"):
        assert documented in text  # FilterStageConfig.min_matches, LoRAConfig.r: attribute docstrings
