"""StageConfig: strict parsing, presets, canonical JSON and a key that is stable across processes."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Literal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.errors import ConfigError
from selfgeom.schemas.config import StageConfig, canonical_json, config_hash
from tests.schemas.toy_configs import Inner


@dataclasses.dataclass(frozen=True, kw_only=True)
class Outer(StageConfig):
    name: str = "default"
    mode: Literal["a", "b"] = "a"
    level: Literal[0, 1] = 0
    flag: bool = False
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[float, str] = (0.5, "x")
    limit: int | None = None
    inner: Inner = dataclasses.field(default_factory=Inner)

    def validate(self) -> None:
        if self.limit is not None and self.limit < 0:
            raise ConfigError("Outer.limit must be >= 0")


Outer.PRESETS = {
    "fast": {"name": "fast", "inner": {"steps": 2}},
    "frozen_b": Outer(name="b", mode="b"),
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class Twin(StageConfig):
    """Same fields as Inner: a different class must still give a different key."""

    lr: float = 1e-3
    steps: int = 10


@dataclasses.dataclass(frozen=True, kw_only=True)
class Required(StageConfig):
    path: str


@dataclasses.dataclass(frozen=True, kw_only=True)
class BadPreset(StageConfig):
    steps: int = 1


BadPreset.PRESETS = {"broken": {"steps": "many"}}


def test_defaults_and_frozen() -> None:
    cfg = Outer()
    assert cfg.inner == Inner() and cfg.sizes == (1, 2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "x"  # type: ignore[misc]


def test_unknown_keys_are_errors_top_level_and_nested() -> None:
    with pytest.raises(ConfigError, match=r"unknown keys \['nmae'\]"):
        Outer.from_dict({"nmae": "x"})
    with pytest.raises(ConfigError, match=r"Outer\.inner: unknown keys \['stpes'\]"):
        Outer.from_dict({"inner": {"stpes": 3}})


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        ({"name": 3}, "expected str"),
        ({"flag": 1}, "expected bool"),
        ({"inner": {"steps": 2.0}}, "expected int"),
        ({"inner": {"steps": True}}, "expected int"),
        ({"inner": {"lr": "0.1"}}, "expected float"),
        ({"inner": {"lr": float("nan")}}, "not finite"),
        ({"inner": {"lr": float("inf")}}, "not finite"),
        ({"sizes": 3}, "expected a list"),
        ({"sizes": [1, "2"]}, r"sizes\[1\]: expected int"),
        ({"pair": [1.0]}, "expected 2 items"),
        ({"limit": "3"}, "does not match"),
        ({"inner": 3}, "expected a mapping"),
        ({"mode": "c"}, r"not one of \['a', 'b'\]"),
        ({"level": True}, "not one of"),  # True == 1, but it is not the Literal 1
        ({"level": 1.0}, "not one of"),
        ({"limit": -1}, "must be >= 0"),
    ],
)
def test_wrong_values_are_rejected(data: dict, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        Outer.from_dict(data)


def test_missing_required_and_non_mapping() -> None:
    with pytest.raises(ConfigError, match=r"missing required keys \['path'\]"):
        Required.from_dict({})
    with pytest.raises(ConfigError, match="expected a mapping"):
        Outer.from_dict([("name", "x")])  # type: ignore[arg-type]
    assert Required.from_dict({"path": "p"}).path == "p"


def test_undecorated_subclass_is_an_error() -> None:
    class Forgot(Inner):
        extra: int = 3

    with pytest.raises(ConfigError, match="must be decorated"):
        Forgot()


def test_coercions_are_canonical() -> None:
    a = Outer.from_dict({"inner": {"lr": 1}, "sizes": (3, 4), "pair": [2, "y"]})
    assert isinstance(a.inner.lr, float) and a.inner.lr == 1.0
    assert a.sizes == (3, 4) and a.pair == (2.0, "y")
    b = Outer.from_dict({"inner": {"lr": 1.0}, "sizes": [3, 4], "pair": (2.0, "y")})
    assert a == b and a.to_json() == b.to_json() and a.key() == b.key()
    # -0.0 and 0.0 are equal configs and must hash equally.
    assert Inner(lr=-0.0).key() == Inner(lr=0.0).key()


def test_canonical_json_format_is_pinned() -> None:
    # Changing this format silently invalidates every cached artifact: it must be deliberate.
    assert Inner(lr=0.25, steps=3).to_json() == '{"lr":0.25,"steps":3}'
    assert canonical_json({"b": [1, 2], "a": "é"}) == '{"a":"é","b":[1,2]}'
    assert config_hash({"a": 1}) == "015abd7f5cc57a2dd94b7590f04ad8084273905ee33ec5cebeae62276a97f862"
    with pytest.raises(ConfigError):
        canonical_json({"x": float("nan")})


def test_json_round_trip_including_nested() -> None:
    cfg = Outer(name="é✓", mode="b", flag=True, sizes=(5,), limit=7, inner=Inner(lr=0.1, steps=3))
    text = cfg.to_json()
    assert json.loads(text)["inner"] == {"lr": 0.1, "steps": 3}
    assert Outer.from_json(text) == cfg
    with pytest.raises(ConfigError, match="invalid JSON"):
        Outer.from_json("{nope")


def test_presets_deep_merge_and_instances() -> None:
    fast = Outer.preset("fast")
    assert fast.name == "fast" and fast.inner.steps == 2 and fast.inner.lr == 1e-3
    # Overriding one nested field keeps the preset's other nested values.
    tuned = Outer.preset("fast", inner={"lr": 0.5})
    assert tuned.inner == Inner(lr=0.5, steps=2)
    assert Outer.preset("frozen_b", flag=True) == Outer(name="b", mode="b", flag=True)
    assert set(Outer.presets()) == {"fast", "frozen_b"}
    with pytest.raises(ConfigError, match="unknown preset 'slow'"):
        Outer.preset("slow")
    with pytest.raises(ConfigError, match="unknown keys"):
        Outer.preset("fast", bogus=1)
    with pytest.raises(ConfigError, match="expected int"):
        BadPreset.presets()


def test_replace_validates_and_merges_nested() -> None:
    cfg = Outer.preset("fast")
    assert cfg.replace(inner={"lr": 0.2}).inner == Inner(lr=0.2, steps=2)
    assert cfg.replace(inner=Inner(steps=9)).inner == Inner(steps=9)
    with pytest.raises(ConfigError):
        cfg.replace(mode="z")


def test_key_changes_with_every_field_and_with_the_class() -> None:
    base = Outer()
    variants = [
        base.replace(name="x"),
        base.replace(mode="b"),
        base.replace(level=1),
        base.replace(flag=True),
        base.replace(sizes=(1, 2, 3)),
        base.replace(pair=(0.5, "y")),
        base.replace(limit=0),
        base.replace(inner={"lr": 2e-3}),
        base.replace(inner={"steps": 11}),
    ]
    keys = {base.key(), *(v.key() for v in variants)}
    assert len(keys) == len(variants) + 1
    assert Inner().to_json() == Twin().to_json() and Inner().key() != Twin().key()


@settings(max_examples=60, deadline=None)
@given(
    name=st.text(max_size=20),
    lr=st.floats(allow_nan=False, allow_infinity=False, width=64),
    steps=st.integers(-(2**40), 2**40),
    sizes=st.lists(st.integers(-1000, 1000), max_size=5),
)
def test_round_trip_property(name: str, lr: float, steps: int, sizes: list[int]) -> None:
    cfg = Outer(name=name, sizes=tuple(sizes), inner=Inner(lr=lr, steps=steps))
    again = Outer.from_json(cfg.to_json())
    assert again == cfg and again.key() == cfg.key()


def test_key_is_stable_across_processes() -> None:
    here = Path(__file__).resolve()
    code = (
        "import importlib.util, sys;"
        f"spec = importlib.util.spec_from_file_location('cfgmod', {str(here)!r});"
        "m = importlib.util.module_from_spec(spec); sys.modules['cfgmod'] = m; spec.loader.exec_module(m);"
        "c = m.Outer.preset('fast', sizes=[3, 1], name='ü', inner={'lr': 0.1});"
        "print(c.key()); print(c.to_json())"
    )
    cfg = Outer.preset("fast", sizes=[3, 1], name="ü", inner={"lr": 0.1})
    env = {**os.environ, "PYTHONHASHSEED": "4242"}  # this process uses another (random) hash seed
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    key, text = out.stdout.splitlines()
    assert key == cfg.key()
    assert text == cfg.to_json()
