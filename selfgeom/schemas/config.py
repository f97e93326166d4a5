"""Frozen, typed stage configs with strict parsing, presets and a canonical JSON hash.

A stage config is a ``@dataclass(frozen=True, kw_only=True)`` subclass of :class:`StageConfig`.
Field values are primitives (``bool``, ``int``, finite ``float``, ``str``), ``None``, tuples,
``Literal`` choices or nested ``StageConfig`` s, so the canonical JSON (sorted keys, no whitespace,
floats via ``repr``, UTF-8) is identical across processes and its sha256 is a stable content key.

Presets: ``PRESETS`` maps a name to a mapping of overrides on the defaults (nested mappings are
merged into nested configs) or to a ready instance of the class.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, Literal, TypeVar, get_args, get_origin, get_type_hints

from selfgeom.errors import ConfigError

__all__ = ["StageConfig", "canonical_json", "config_hash", "config_to_args", "option_flag"]

C = TypeVar("C", bound="StageConfig")


def canonical_json(obj: Any) -> str:
    """Serialise ``obj`` (a config, dict, list or primitive) to canonical JSON.

    Raises :class:`ConfigError` for values JSON cannot represent exactly (NaN, inf, non-str keys).
    """
    if isinstance(obj, StageConfig):
        obj = obj.to_dict()
    try:
        return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"value cannot be serialised to canonical JSON: {exc}") from exc


def config_hash(obj: Any) -> str:
    """sha256 hex digest of :func:`canonical_json`."""
    return hashlib.sha256(canonical_json(obj).encode("utf-8")).hexdigest()


def _literal_ok(value: Any, choices: tuple[Any, ...]) -> bool:
    # ``True == 1`` in Python, so compare types too: Literal[0, 1] must reject True.
    return any(value == c and type(value) is type(c) for c in choices)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert a JSON-like ``value`` to the annotated type ``tp``; raise ConfigError."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        choices = get_args(tp)
        if not _literal_ok(value, choices):
            raise ConfigError(f"{where}: {value!r} is not one of {list(choices)}")
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in get_args(tp):
            if arg is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} does not match {tp}: {'; '.join(errors)}")
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if isinstance(tp, type) and issubclass(tp, StageConfig):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return tp.from_dict(value, _where=where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected bool, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected int, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected float, got {value!r}")
        out = float(value)
        if not math.isfinite(out):
            raise ConfigError(f"{where}: {value!r} is not finite (canonical JSON has no NaN/inf)")
        return out + 0.0  # -0.0 -> 0.0, so equal configs hash equally
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected str, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config field type {tp!r}")


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    """Resolved field annotations of a config class (checked to really be a dataclass)."""
    if "__dataclass_fields__" not in cls.__dict__:
        raise ConfigError(f"{cls.__name__} must be decorated with @dataclasses.dataclass(frozen=True, kw_only=True)")
    hints = get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        old = out.get(k)
        if isinstance(old, StageConfig):
            old = old.to_dict()
        out[k] = _deep_merge(old, v) if isinstance(v, Mapping) and isinstance(old, Mapping) else v
    return out


@dataclasses.dataclass(frozen=True, kw_only=True)
class StageConfig:
    """Base of all stage configs. Subclasses are frozen, keyword-only dataclasses.

    ``PRESETS`` maps a preset name to a mapping of overrides on the defaults, or to an instance.
    """

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any] | StageConfig]] = {}

    def __post_init__(self) -> None:
        for name, tp in _field_types(type(self)).items():
            value = getattr(self, name)
            coerced = _coerce(value, tp, f"{type(self).__name__}.{name}")
            if coerced is not value:
                object.__setattr__(self, name, coerced)
        self.validate()

    def validate(self) -> None:
        """Check cross-field constraints; raise :class:`ConfigError`. Override in subclasses."""

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any], *, _where: str | None = None) -> C:
        """Build from a mapping; unknown keys and missing required keys are errors."""
        where = _where or cls.__name__
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
        fields = dataclasses.fields(cls)
        names = {f.name for f in fields}
        unknown = sorted(set(data) - names, key=str)
        if unknown:
            raise ConfigError(f"{where}: unknown keys {unknown}; valid keys are {sorted(names)}")
        missing = sorted(
            f.name
            for f in fields
            if f.name not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        )
        if missing:
            raise ConfigError(f"{where}: missing required keys {missing}")
        return cls(**dict(data))

    @classmethod
    def preset(cls: type[C], name: str, /, **overrides: Any) -> C:
        """The named preset with optional field overrides (nested mappings merge into nested configs)."""
        if name not in cls.PRESETS:
            raise ConfigError(f"{cls.__name__}: unknown preset {name!r}; choose from {sorted(cls.PRESETS)}")
        base = cls.PRESETS[name]
        if isinstance(base, StageConfig):
            if type(base) is not cls:
                raise ConfigError(f"{cls.__name__}: preset {name!r} is a {type(base).__name__}")
            base = base.to_dict()
        return cls.from_dict(_deep_merge(base, overrides))

    @classmethod
    def presets(cls: type[C]) -> dict[str, C]:
        """Every preset, built and validated (a bad preset raises here, not at use)."""
        return {name: cls.preset(name) for name in sorted(cls.PRESETS)}

    def replace(self: C, **changes: Any) -> C:
        """A copy with fields changed (validated; nested mappings merge into nested configs)."""
        return self.from_dict(_deep_merge(self.to_dict(shallow=True), changes))

    def to_dict(self, *, shallow: bool = False) -> dict[str, Any]:
        """Plain JSON-ready dict (tuples become lists, nested configs dicts) unless ``shallow``."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = value if shallow else _to_plain(value)
        return out

    def to_json(self) -> str:
        """Canonical JSON."""
        return canonical_json(self)

    @classmethod
    def from_json(cls: type[C], text: str) -> C:
        """Inverse of :meth:`to_json`."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{cls.__name__}: invalid JSON: {exc}") from exc
        return cls.from_dict(data)

    def key(self) -> str:
        """Content hash of the canonical JSON, including the class name."""
        return config_hash({"type": type(self).__name__, "config": self.to_dict()})


def _to_plain(value: Any) -> Any:
    if isinstance(value, StageConfig):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_to_plain(v) for v in value]
    return value


def option_flag(prefix: str, name: str) -> str:
    """The command-line option of field ``name`` under ``prefix`` (``"outer."``): ``--outer.inner-name``."""
    return "--" + (prefix + name).replace("_", "-")


_NO_FIELD = object()


def config_to_args(config: StageConfig, base: StageConfig, *, skip: frozenset[str] = frozenset()) -> list[str]:
    """The command-line options that turn ``base`` into ``config`` (what the CLI parses back).

    Only fields that differ are listed, nested configs as ``--outer.inner``; ``skip`` names
    top-level fields to leave out (for example paths that do not change a result).
    """
    if type(config) is not type(base):
        raise ConfigError(f"config_to_args: {type(config).__name__} against a {type(base).__name__}")
    out: list[str] = []

    def walk(cfg: StageConfig, ref: StageConfig | None, prefix: str) -> None:
        for f in dataclasses.fields(cfg):
            if not prefix and f.name in skip:
                continue
            value = getattr(cfg, f.name)
            other = getattr(ref, f.name) if ref is not None else _NO_FIELD
            if value == other:
                continue
            if isinstance(value, StageConfig):
                walk(value, other if isinstance(other, StageConfig) else None, prefix + f.name + ".")
            elif isinstance(value, bool):
                out.append(option_flag(prefix, f.name) if value else "--no-" + option_flag(prefix, f.name)[2:])
            elif isinstance(value, tuple):
                out.extend([option_flag(prefix, f.name), *(_option_text(v) for v in value)])
            else:
                out.extend([option_flag(prefix, f.name), _option_text(value)])

    walk(config, base, "")
    return out


def _option_text(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)
