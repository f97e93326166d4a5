"""Frozen, typed stage configs with strict parsing, presets and a canonical JSON hash.

A stage config is a ``@dataclass(frozen=True, kw_only=True)`` subclass of :class:`StageConfig`.
Field values are primitives, tuples, ``Literal`` choices or nested ``StageConfig`` s, so the
canonical JSON (sorted keys, no whitespace, floats via ``repr``) is identical across processes and
its sha256 is a stable content key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, Literal, TypeVar, get_args, get_origin, get_type_hints

from selfgeom.errors import ConfigError

__all__ = ["StageConfig", "canonical_json", "config_hash"]

C = TypeVar("C", bound="StageConfig")


def canonical_json(obj: Any) -> str:
    """Serialise ``obj`` (a config, dict, list or primitive) to canonical JSON."""
    if isinstance(obj, StageConfig):
        obj = obj.to_dict()
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def config_hash(obj: Any) -> str:
    """sha256 hex digest of :func:`canonical_json`."""
    return hashlib.sha256(canonical_json(obj).encode("utf-8")).hexdigest()


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert a JSON-like ``value`` to the annotated type ``tp``; raise ConfigError."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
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
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(args, value)))
    if isinstance(tp, type) and issubclass(tp, StageConfig):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}")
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
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected str, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config field type {tp!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class StageConfig:
    """Base of all stage configs. Subclasses are frozen, keyword-only dataclasses.

    ``PRESETS`` maps a preset name to a dict of overrides applied on the defaults.
    """

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {}

    def __post_init__(self) -> None:
        hints = get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            coerced = _coerce(value, hints[f.name], f"{type(self).__name__}.{f.name}")
            if coerced is not value:
                object.__setattr__(self, f.name, coerced)
        self.validate()

    def validate(self) -> None:
        """Check cross-field constraints; raise :class:`ConfigError`. Override in subclasses."""

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any], *, _where: str | None = None) -> C:
        """Build from a mapping; unknown keys are an error."""
        where = _where or cls.__name__
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{where}: unknown keys {unknown}; valid keys are {sorted(names)}")
        return cls(**dict(data))

    @classmethod
    def preset(cls: type[C], name: str, **overrides: Any) -> C:
        """The named preset with optional field overrides."""
        if name not in cls.PRESETS:
            raise ConfigError(f"{cls.__name__}: unknown preset {name!r}; choose from {sorted(cls.PRESETS)}")
        merged = {**cls.PRESETS[name], **overrides}
        return cls.from_dict(merged)

    def replace(self: C, **changes: Any) -> C:
        """A copy with fields changed (validated)."""
        return self.from_dict({**self.to_dict(shallow=True), **changes})

    def to_dict(self, *, shallow: bool = False) -> dict[str, Any]:
        """Plain JSON-ready dict (tuples become lists unless ``shallow``)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if shallow:
                out[f.name] = value
            else:
                out[f.name] = _to_plain(value)
        return out

    def to_json(self) -> str:
        """Canonical JSON."""
        return canonical_json(self)

    @classmethod
    def from_json(cls: type[C], text: str) -> C:
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))

    def key(self) -> str:
        """Content hash of the canonical JSON, including the class name."""
        return config_hash({"type": type(self).__name__, "config": self.to_dict()})


def _to_plain(value: Any) -> Any:
    if isinstance(value, StageConfig):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_to_plain(v) for v in value]
    return value
