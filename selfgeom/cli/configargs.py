"""Generate argparse options from a :class:`StageConfig` so the CLI cannot drift from the configs.

Each field ``name`` becomes ``--name`` (underscores become dashes); nested configs become
``--outer.inner``. The help text is the field's ``metadata["help"]``, else its attribute docstring
(the string literal under the field, read from the class source with :mod:`ast`). Bools get
``--x/--no-x`` and also take ``--x true|false`` (:func:`bool_values_as_flags` rewrites those before
parsing, so a bool flag never swallows a positional argument); ``Literal`` fields get ``choices``,
tuples of them too; tuples take several values, ``none`` stands for ``None`` in optional fields.
Only options given on the command line override the preset (or defaults), so the config type
itself stays the single source of defaults and validation.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import json
import textwrap
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig, config_to_args, option_flag

__all__ = ["add_config_arguments", "bool_values_as_flags", "config_from_args", "config_to_args", "field_help"]

_UNSET = object()
_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


@functools.cache
def _attribute_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of ``cls`` and its dataclass bases: ``{field: first paragraph}``."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):  # no source (built in a REPL, frozen app)
            continue
        body = next((n.body for n in tree.body if isinstance(n, ast.ClassDef)), [])
        for node, after in itertools.pairwise(body):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                first = inspect.cleandoc(after.value.value).split("\n\n")[0]
                docs[node.target.id] = " ".join(first.split())
    return docs


def field_help(cls: type[StageConfig], f: dataclasses.Field) -> str:
    """A field's help: ``metadata["help"]``, else its attribute docstring ('' if it has neither)."""
    return str(f.metadata.get("help") or _attribute_docs(cls).get(f.name, ""))


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in _TRUE:
        return True
    if low in _FALSE:
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _scalar(tp: Any, optional: bool) -> tuple[Any, list[Any] | None]:
    """argparse ``type`` and ``choices`` of one value of type ``tp``."""
    if get_origin(tp) is Literal:
        choices = list(get_args(tp))
        kinds = {type(c) for c in choices}
        conv = kinds.pop() if len(kinds) == 1 else str
        return (_nullable(conv) if optional else conv), choices + ([None] if optional else [])
    if tp is bool:
        return _parse_bool, None
    if tp in (int, float, str):
        return (_nullable(tp) if optional else tp), None
    raise TypeError(tp)


def _nullable(tp: Any) -> Any:
    def convert(text: str) -> Any:
        return None if text.lower() in ("none", "null") else tp(text)

    convert.__name__ = getattr(tp, "__name__", "value")
    return convert


def _add_fields(parser: argparse._ActionsContainer, cls: type[StageConfig], prefix: str) -> None:
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, optional = _strip_optional(hints[f.name])
        dest = (prefix + f.name).replace(".", "__")
        flag = option_flag(prefix, f.name)
        default_note = f" (default: {f.default!r})" if f.default is not dataclasses.MISSING else ""
        helptext = (field_help(cls, f) + default_note).replace("%", "%%")
        try:
            if isinstance(tp, type) and issubclass(tp, StageConfig):
                _add_fields(parser, tp, prefix + f.name + ".")
            elif tp is bool:
                parser.add_argument(
                    flag, dest=dest, action=argparse.BooleanOptionalAction, default=_UNSET,
                    help=helptext,
                )  # fmt: skip
            elif get_origin(tp) is tuple:
                args = get_args(tp)
                variable = len(args) == 2 and args[1] is Ellipsis
                if not variable and len(set(args)) != 1:
                    raise TypeError(tp)
                conv, choices = _scalar(args[0], optional)
                nargs: Any = "*" if variable else len(args)
                if optional:
                    nargs = "+"
                parser.add_argument(
                    flag, dest=dest, nargs=nargs, type=conv, choices=choices, default=_UNSET, help=helptext,
                    metavar=_metavar(args[0], choices, f.name),
                )  # fmt: skip
            else:
                conv, choices = _scalar(tp, optional)
                parser.add_argument(
                    flag, dest=dest, type=conv, choices=choices, default=_UNSET, help=helptext,
                    metavar=_metavar(tp, choices, f.name),
                )  # fmt: skip
        except TypeError:
            raise ConfigError(f"{cls.__name__}.{f.name}: field type {hints[f.name]!r} has no CLI mapping") from None


def _metavar(tp: Any, choices: list[Any] | None, name: str) -> str:
    if choices is not None:
        return "{" + ",".join("none" if c is None else str(c) for c in choices) + "}"
    return name.upper() if tp is str else getattr(tp, "__name__", "VALUE")


def add_config_arguments(parser: argparse.ArgumentParser, cls: type[StageConfig]) -> None:
    """Add ``--preset``, ``--config FILE.json`` and one option per field of ``cls``."""
    if cls.PRESETS:
        parser.add_argument("--preset", choices=sorted(cls.PRESETS), default=None, help="named preset to start from")
    parser.add_argument("--config", type=Path, default=None, help="JSON file with config values")
    group = parser.add_argument_group(f"{cls.__name__} fields")
    _add_fields(group, cls, "")


def _bool_flags(parser: argparse.ArgumentParser) -> set[str]:
    out: set[str] = set()
    for action in parser._actions:
        if isinstance(action, argparse.BooleanOptionalAction):
            out.update(s for s in action.option_strings if not s.startswith("--no-"))
        elif isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _bool_flags(sub)
    return out


def bool_values_as_flags(argv: Sequence[str], parser: argparse.ArgumentParser) -> list[str]:
    """``--x true`` / ``--x=false`` (a bool option of ``parser`` or its sub-commands) -> ``--x`` / ``--no-x``.

    Only a following ``true/false/yes/no/on/off/1/0`` is taken as the value; anything else stays an
    argument of its own (a positional dataset path after ``--predict.guard``, say).
    """
    flags = _bool_flags(parser)
    out: list[str] = []
    tokens = list(argv)
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        name, eq, value = tok.partition("=")
        if name in flags:
            if eq:
                i += 1
            elif i + 1 < len(tokens) and tokens[i + 1].lower() in _TRUE + _FALSE:
                value = tokens[i + 1]
                i += 2
            else:
                out.append(tok)
                i += 1
                continue
            try:
                on = _parse_bool(value)
            except argparse.ArgumentTypeError as exc:
                raise ConfigError(f"{name}: {exc}") from None
            out.append(name if on else "--no-" + name[2:])
            continue
        if tok == "--":
            out.extend(tokens[i:])
            break
        out.append(tok)
        i += 1
    return out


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
        if isinstance(value, list) and None in value:  # an optional tuple given as ``none``
            if value != [None]:
                raise ConfigError(f"--{dest.replace('__', '.').replace('_', '-')}: 'none' stands alone")
            value = None
        _set_nested(overrides, dest, value)
    return cls.from_dict(_merge(data, overrides))
