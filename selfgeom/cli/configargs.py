"""Generate argparse options from a :class:`StageConfig` so the CLI cannot drift from the configs.

Each field ``name`` becomes ``--name`` (underscores become dashes); nested configs become
``--outer.inner``. Bools get ``--x/--no-x``; ``Literal`` fields get ``choices``; tuples take several
values. Only options given on the command line override the preset (or defaults), so the config
type itself stays the single source of defaults and validation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig

__all__ = ["add_config_arguments", "config_from_args", "config_to_args"]

_UNSET = object()


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _flag(prefix: str, name: str) -> str:
    return "--" + (prefix + name).replace("_", "-")


def _help(f: dataclasses.Field) -> str:
    return str(f.metadata.get("help", ""))


def _add_fields(parser: argparse._ActionsContainer, cls: type[StageConfig], prefix: str) -> None:
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, optional = _strip_optional(hints[f.name])
        dest = (prefix + f.name).replace(".", "__")
        flag = _flag(prefix, f.name)
        default_note = f" (default: {f.default!r})" if f.default is not dataclasses.MISSING else ""
        helptext = _help(f) + default_note
        if isinstance(tp, type) and issubclass(tp, StageConfig):
            _add_fields(parser, tp, prefix + f.name + ".")
        elif tp is bool:
            parser.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=_UNSET, help=helptext)
        elif get_origin(tp) is Literal:
            choices = list(get_args(tp))
            parser.add_argument(flag, dest=dest, choices=choices, type=type(choices[0]), default=_UNSET, help=helptext)
        elif get_origin(tp) is tuple:
            inner = get_args(tp)[0]
            parser.add_argument(flag, dest=dest, nargs="+", type=inner, default=_UNSET, help=helptext)
        elif tp in (int, float, str):
            conv: Any = tp
            if optional:
                conv = _nullable(tp)
            parser.add_argument(flag, dest=dest, type=conv, default=_UNSET, help=helptext)
        else:
            raise ConfigError(f"{cls.__name__}.{f.name}: field type {tp!r} has no CLI mapping")


def _nullable(tp: type) -> Any:
    def convert(text: str) -> Any:
        return None if text.lower() in ("none", "null") else tp(text)

    convert.__name__ = tp.__name__
    return convert


def add_config_arguments(parser: argparse.ArgumentParser, cls: type[StageConfig]) -> None:
    """Add ``--preset``, ``--config FILE.json`` and one option per field of ``cls``."""
    if cls.PRESETS:
        parser.add_argument("--preset", choices=sorted(cls.PRESETS), default=None, help="named preset to start from")
    parser.add_argument("--config", type=Path, default=None, help="JSON file with config values")
    group = parser.add_argument_group(f"{cls.__name__} fields")
    _add_fields(group, cls, "")


def _set_nested(target: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split("__")
    for k in keys[:-1]:
        target = target.setdefault(k, {})
    target[keys[-1]] = value


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def config_from_args(args: argparse.Namespace, cls: type[StageConfig]) -> StageConfig:
    """Build the config: defaults, then preset, then ``--config`` file, then explicit options."""
    preset = getattr(args, "preset", None)
    data = cls.preset(preset).to_dict() if preset else cls().to_dict()
    if args.config is not None:
        try:
            data = _merge(data, json.loads(Path(args.config).read_text(encoding="utf-8")))
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"cannot read config file {args.config}: {exc}") from exc
    overrides: dict[str, Any] = {}
    for dest, value in vars(args).items():
        if value is _UNSET or dest in ("preset", "config", "command", "func"):
            continue
        _set_nested(overrides, dest, value)
    return cls.from_dict(_merge(data, overrides))


def config_to_args(config: StageConfig, base: StageConfig, *, skip: frozenset[str] = frozenset()) -> list[str]:
    """The options that turn ``base`` into ``config`` (inverse of :func:`config_from_args`).

    Only fields that differ are listed, nested configs as ``--outer.inner``; ``skip`` names
    top-level fields to leave out (for example paths that do not change a result).
    """
    if type(config) is not type(base):
        raise ConfigError(f"config_to_args: {type(config).__name__} against a {type(base).__name__}")
    out: list[str] = []

    def walk(cfg: StageConfig, ref: StageConfig, prefix: str) -> None:
        for f in dataclasses.fields(cfg):
            if not prefix and f.name in skip:
                continue
            value, other = getattr(cfg, f.name), getattr(ref, f.name)
            if value == other:
                continue
            if isinstance(value, StageConfig):
                walk(value, other, prefix + f.name + ".")
            elif isinstance(value, bool):
                out.append(_flag(prefix, f.name) if value else "--no-" + _flag(prefix, f.name)[2:])
            elif isinstance(value, tuple):
                out.extend([_flag(prefix, f.name), *(str(v) for v in value)])
            else:
                out.extend([_flag(prefix, f.name), "none" if value is None else str(value)])

    walk(config, base, "")
    return out
