"""The model registry: names, lazy construction, errors."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from selfgeom.errors import ConfigError
from selfgeom.models.base import VFMAdapter
from selfgeom.models.registry import DEFAULT_MODEL, get_adapter, list_models, model_code_version

HAVE_DA3 = importlib.util.find_spec("depth_anything_3") is not None


def test_list_models() -> None:
    assert list_models() == ("sg-tiny", "da3-small", "da3-base", "da3-large", "da3-giant", "vggt", "pi3", "pi3x")
    assert list_models()[0] == DEFAULT_MODEL


def test_unknown_name_suggests_the_closest() -> None:
    with pytest.raises(ConfigError, match=r"unknown model 'da3-smal' \(did you mean 'da3-small'\?\); known models: sg"):
        get_adapter("da3-smal")
    with pytest.raises(ConfigError, match="unknown model 'dust3r'; known"):
        get_adapter("dust3r")


@pytest.mark.skipif(not HAVE_DA3, reason="depth-anything-3 is not installed")
@pytest.mark.parametrize("name", ["da3-small", "da3-giant"])
def test_da3_by_name_on_the_meta_device(name: str) -> None:
    adapter = get_adapter(name, device="meta")
    assert isinstance(adapter, VFMAdapter) and adapter.name == name
    assert adapter.input_rule.long_side == 504 and adapter.input_rule.multiple == 14
    assert adapter.input_rule.normalisation == "imagenet"
    assert adapter.qkv_target_regex.startswith("^") and adapter.qkv_target_regex.endswith("$")
    assert all(p.is_meta for p in adapter.module.parameters())


@pytest.mark.skipif(not HAVE_DA3, reason="depth-anything-3 is not installed")
def test_options_reach_the_adapter() -> None:
    adapter = get_adapter("da3-small", device="meta", long_side=140)
    assert adapter.input_rule.long_side == 140


@pytest.mark.parametrize("name", ["da3-base", "vggt", "pi3", "pi3x"])
def test_external_models_need_weights_or_random_init(name: str) -> None:
    with pytest.raises(ConfigError, match=r"needs weights=PATH .* or random_init=True"):
        get_adapter(name)


def test_sg_tiny_by_name() -> None:
    pytest.importorskip("selfgeom.models.sg_tiny.adapter", reason="sg-tiny adapter not present yet")
    adapter = get_adapter("sg-tiny", random_init=True)
    assert isinstance(adapter, VFMAdapter) and adapter.name == "sg-tiny"
    assert all(p.device == torch.device("cpu") for p in adapter.module.parameters())
    with pytest.raises(ConfigError, match="not both"):
        get_adapter("sg-tiny", weights="x", random_init=True)


def test_sg_tiny_default_uses_the_shipped_weights() -> None:
    tiny = pytest.importorskip("selfgeom.models.sg_tiny.adapter", reason="sg-tiny adapter not present yet")
    if not tiny.default_weights_path().is_file():
        pytest.skip("shipped sg-tiny weights not present yet")
    adapter = get_adapter()
    reference = tiny.SGTinyAdapter(weights=tiny.default_weights_path())
    a, b = adapter.module.state_dict(), reference.module.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_every_model_has_a_code_version_and_unknown_names_fail() -> None:
    assert all(model_code_version(name).startswith(f"{name}-") for name in list_models())
    with pytest.raises(ConfigError, match="unknown model 'sg-huge'"):
        model_code_version("sg-huge")
