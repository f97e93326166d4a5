"""Strict checkpoint reading and loading on a small network."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.models.loading import (
    build_network,
    check_weights_choice,
    load_state_dict_strict,
    meta_device_init,
    read_checkpoint,
    sniff_format,
)


class Net(nn.Module):
    def __init__(self, width: int = 8) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(4, width), nn.LayerNorm(width))
        self.head = nn.Linear(width, 2)
        self.register_buffer("scale", torch.ones(2))


def _net(seed: int, width: int = 8) -> Net:
    torch.manual_seed(seed)
    return Net(width)


def _same(a: nn.Module, b: nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _load(module: nn.Module, state: dict[str, torch.Tensor], **kw: object) -> object:
    return load_state_dict_strict(module, state, model_name="net", source="mem", **kw)  # type: ignore[arg-type]


def test_safetensors_file_round_trip_loads_every_tensor(tmp_path: Path) -> None:
    src, dst = _net(0), _net(1)
    save_file(src.state_dict(), str(tmp_path / "w.safetensors"))
    ckpt = read_checkpoint(tmp_path / "w.safetensors", require_safetensors=True)
    assert ckpt.format == "safetensors" and ckpt.config is None
    report = _load(dst, ckpt.state_dict)
    assert _same(src, dst)
    assert report.loaded == len(src.state_dict())  # type: ignore[attr-defined]


def test_directory_with_config_and_prefixed_keys(tmp_path: Path) -> None:
    src, dst = _net(0), _net(1)
    save_file({f"model.{k}": v for k, v in src.state_dict().items()}, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "net-a"}))
    ckpt = read_checkpoint(tmp_path, require_safetensors=True)
    assert ckpt.config == {"model_name": "net-a"}
    _load(dst, ckpt.state_dict, strip_prefix="model.")
    assert _same(src, dst)


def test_sharded_directory(tmp_path: Path) -> None:
    src, dst = _net(0), _net(1)
    sd = src.state_dict()
    keys = sorted(sd)
    parts = {"model-1.safetensors": keys[:3], "model-2.safetensors": keys[3:]}
    for name, ks in parts.items():
        save_file({k: sd[k] for k in ks}, str(tmp_path / name))
    index = {"weight_map": {k: name for name, ks in parts.items() for k in ks}}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    _load(dst, read_checkpoint(tmp_path).state_dict)
    assert _same(src, dst)
    index["weight_map"][keys[0]] = "model-2.safetensors"
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(BadInputError, match="shard keys disagree"):
        read_checkpoint(tmp_path)


def test_torch_checkpoint_with_weights_only_and_nested_state_dict(tmp_path: Path) -> None:
    src, dst = _net(0), _net(1)
    torch.save({"state_dict": src.state_dict()}, tmp_path / "w.pth")
    assert sniff_format(tmp_path / "w.pth") == "torch-zip"
    ckpt = read_checkpoint(tmp_path / "w.pth")
    assert ckpt.format == "torch"
    _load(dst, ckpt.state_dict)
    assert _same(src, dst)


def test_safetensors_whose_header_length_starts_with_the_pickle_byte(tmp_path: Path) -> None:
    # the 8-byte little-endian header length may begin with 0x80, pickle's first byte
    for pad in range(200):
        path = tmp_path / "w.safetensors"
        save_file({"w": torch.zeros(2)}, str(path), metadata={"pad": "x" * pad})
        if path.read_bytes()[:1] == b"\x80":
            break
    else:
        pytest.fail("no padding gave a header length with low byte 0x80")
    assert sniff_format(path) == "safetensors"
    assert torch.equal(read_checkpoint(path, require_safetensors=True).state_dict["w"], torch.zeros(2))


class _Payload:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ("this must never run",))


def test_pickle_with_python_objects_is_refused_by_weights_only(tmp_path: Path) -> None:
    torch.save({"w": torch.zeros(2), "obj": _Payload()}, tmp_path / "evil.pt")
    with pytest.raises(BadInputError, match="weights_only=True"):
        read_checkpoint(tmp_path / "evil.pt")


def test_pickle_where_safetensors_is_required(tmp_path: Path) -> None:
    torch.save(_net(0).state_dict(), tmp_path / "w.pth")
    with pytest.raises(BadInputError, match="safetensors weights are required") as info:
        read_checkpoint(tmp_path / "w.pth", require_safetensors=True)
    assert "st.save_file" in str(info.value)
    # a pickle renamed to .safetensors is still a pickle
    (tmp_path / "fake.safetensors").write_bytes((tmp_path / "w.pth").read_bytes())
    with pytest.raises(BadInputError, match="torch pickle/zip checkpoint"):
        read_checkpoint(tmp_path / "fake.safetensors")
    # a legacy (non-zip) pickle is recognised too
    with (tmp_path / "legacy.bin").open("wb") as fh:
        pickle.dump({"a": 1}, fh, protocol=2)
    assert sniff_format(tmp_path / "legacy.bin") == "pickle"
    # a directory holding only a pickle checkpoint
    d = tmp_path / "dir"
    d.mkdir()
    (d / "pytorch_model.bin").write_bytes((tmp_path / "w.pth").read_bytes())
    with pytest.raises(BadInputError, match=r"no model\.safetensors.*pytorch_model\.bin"):
        read_checkpoint(d, require_safetensors=True)


def test_missing_path_and_corrupt_file(tmp_path: Path) -> None:
    with pytest.raises(BadInputError, match="does not exist"):
        read_checkpoint(tmp_path / "nope.safetensors")
    save_file(_net(0).state_dict(), str(tmp_path / "w.safetensors"))
    data = (tmp_path / "w.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInputError, match="cannot read safetensors"):
        read_checkpoint(tmp_path / "cut.safetensors")


def test_missing_and_unexpected_keys_are_listed() -> None:
    sd = _net(0).state_dict()
    del sd["head.bias"]
    sd["head.extra"] = torch.zeros(1)
    with pytest.raises(BadInputError) as info:
        _load(_net(1), sd)
    msg = str(info.value)
    assert "missing 1: head.bias" in msg and "unexpected 1: head.extra" in msg
    assert "unmodified checkpoint" in msg


def test_long_key_lists_are_truncated() -> None:
    big = nn.Sequential(*[nn.Linear(2, 2) for _ in range(20)])
    with pytest.raises(BadInputError, match=r"missing 40: .*… \(32 more\)"):
        load_state_dict_strict(big, {}, model_name="big", source="mem")


def test_weights_of_another_model_are_recognised() -> None:
    with pytest.raises(BadInputError, match="another model") as info:
        _load(_net(1, width=8), _net(0, width=16).state_dict())
    assert "wrong shape" in str(info.value) and "(16, 4) vs (8, 4)" in str(info.value)
    foreign = {"blocks.0.attn.qkv.weight": torch.zeros(3, 1), "blocks.0.attn.qkv.bias": torch.zeros(3)}
    with pytest.raises(BadInputError, match=r"0 of 7 expected tensors match.*another model"):
        _load(_net(1), foreign)


def test_declared_exceptions_apply_and_are_reported() -> None:
    src, dst = _net(0), _net(1)
    sd = src.state_dict()
    del sd["scale"]
    sd["unbuilt_head.weight"] = torch.zeros(3)
    report = _load(dst, sd, allowed_missing={"scale"}, ignore_unexpected=r"^unbuilt_head\..+$")
    assert report.allowed_missing == ("scale",)  # type: ignore[attr-defined]
    assert report.ignored_unexpected == ("unbuilt_head.weight",)  # type: ignore[attr-defined]
    assert torch.equal(dst.head.weight, src.head.weight)


def test_loading_after_lora_injection_or_into_meta_is_refused() -> None:
    from selfgeom.models.lora import LoRAConfig, inject_lora

    net = _net(0)
    sd = net.state_dict()
    inject_lora(net, r"^head$", LoRAConfig(r=2))
    with pytest.raises(ConfigError, match="before injecting LoRA"):
        _load(net, sd)
    with meta_device_init():
        meta = Net()
    with pytest.raises(ConfigError, match="meta-device"):
        _load(meta, sd)


def test_assign_fills_a_meta_built_network_with_the_given_tensors(tmp_path: Path) -> None:
    ref = _net(0)
    save_file({k: v.to(torch.float16) for k, v in ref.state_dict().items()}, str(tmp_path / "half.safetensors"))
    with meta_device_init():
        meta = Net()
    ckpt = read_checkpoint(tmp_path / "half.safetensors", device="cpu")
    _load(meta, ckpt.state_dict, assign=True)
    assert not any(t.is_meta for t in meta.state_dict().values())
    for k, v in meta.state_dict().items():  # cast to the module's dtype (fp32), values from the file
        assert v.dtype == torch.float32 and torch.equal(v, ref.state_dict()[k].to(torch.float16).float()), k
    assert all(p.requires_grad for p in meta.parameters())  # the module's flags are kept
    # the tensors the checkpoint read are the parameters: no second copy of the model
    same = {k: v for k, v in ref.state_dict().items()}
    with meta_device_init():
        shared = Net()
    _load(shared, same, assign=True)
    assert shared.head.weight.data_ptr() == same["head.weight"].data_ptr()
    # an allowed-missing key that is not tied to a loaded tensor stays on the meta device: refused
    with meta_device_init():
        partial = Net()
    sd = dict(ref.state_dict())
    del sd["head.bias"]
    with pytest.raises(BadInputError, match="stay unloaded: head.bias"):
        _load(partial, sd, assign=True, allowed_missing={"head.bias"})


def test_build_network_is_seeded_and_leaves_global_rng_alone() -> None:
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = build_network(Net, device=torch.device("cpu"), seed=7)
    assert torch.equal(torch.get_rng_state(), before)
    b = build_network(Net, device=torch.device("cpu"), seed=7)
    c = build_network(Net, device=torch.device("cpu"), seed=8)
    assert _same(a, b) and not _same(a, c)
    meta = build_network(Net, device=torch.device("meta"), seed=7)
    assert all(p.is_meta for p in meta.parameters())


def test_check_weights_choice() -> None:
    cpu, meta = torch.device("cpu"), torch.device("meta")
    with pytest.raises(ConfigError, match=r"needs weights=PATH \(a copy of x\) or random_init=True"):
        check_weights_choice("m", weights=None, random_init=False, device=cpu, where="a copy of x")
    with pytest.raises(ConfigError, match="not both"):
        check_weights_choice("m", weights="w", random_init=True, device=cpu, where="")
    with pytest.raises(ConfigError, match="meta-device"):
        check_weights_choice("m", weights="w", random_init=False, device=meta, where="")
    check_weights_choice("m", weights=None, random_init=False, device=meta, where="")
    check_weights_choice("m", weights="w", random_init=False, device=cpu, where="")
