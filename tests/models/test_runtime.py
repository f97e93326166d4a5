"""Device, precision and adapter options: resolution, what enters the stage keys, and that the
switches reach the model's forward."""

from __future__ import annotations

import pytest
import torch

from selfgeom.cli import build_parser
from selfgeom.cli.configargs import config_from_args
from selfgeom.errors import ConfigError
from selfgeom.models.registry import get_adapter
from selfgeom.models.runtime import (
    autocast_dtype,
    canonical_model_options,
    keyed_config,
    parse_model_options,
    resolve_device,
    runtime_key,
)
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.store import make_stage_key
from selfgeom.stages.adapt import AdaptConfig
from selfgeom.stages.baseline import BaselineConfig
from selfgeom.stages.predict import PredictConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CPU_ONLY = not torch.cuda.is_available()


def test_auto_device_is_cuda_when_present_else_cpu() -> None:
    assert resolve_device("auto").type == ("cpu" if CPU_ONLY else "cuda")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match="not a torch device"):
        resolve_device("gpu0")
    if CPU_ONLY:
        with pytest.raises(ConfigError, match="no CUDA device"):
            resolve_device("cuda:1")


def test_precision_auto_is_the_official_one() -> None:
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    for model in ("vggt", "pi3", "da3-giant", "sg-tiny"):
        assert autocast_dtype(model, "auto", cpu) is None  # fp32 on the CPU
        assert autocast_dtype(model, "fp32", cuda) is None
        assert autocast_dtype(model, "bf16", cpu) is torch.bfloat16
    assert autocast_dtype("sg-tiny", "auto", cuda) is None  # trained and shipped in fp32
    if not CPU_ONLY:
        assert autocast_dtype("vggt", "auto", cuda) in (torch.bfloat16, torch.float16)


@pytest.mark.skipif(not CPU_ONLY, reason="checks a machine without CUDA")
def test_auto_and_cpu_share_stage_keys_on_a_cpu_machine() -> None:
    for cls in (BaselineConfig, AdaptConfig, PredictConfig):
        auto, cpu = cls(), cls(device="cpu", precision="fp32")
        assert auto.device == "auto" and auto.precision == "auto"
        k_auto = make_stage_key("baseline", "v", keyed_config(auto, "da3-small"))
        k_cpu = make_stage_key("baseline", "v", keyed_config(cpu, "da3-small"))
        assert k_auto.digest == k_cpu.digest, cls
        bf16 = make_stage_key("baseline", "v", keyed_config(cls(precision="bf16"), "da3-small"))
        assert bf16.digest != k_cpu.digest
    assert runtime_key("vggt", "auto", "auto") == {"device": "cpu", "precision": "fp32", "model_options": []}


def test_model_options_parse_and_enter_keys_order_free() -> None:
    assert parse_model_options(["long_side=252", "ref_view_strategy=first", "checkpointing=false", "x=0.5"]) == {
        "long_side": 252, "ref_view_strategy": "first", "checkpointing": False, "x": 0.5,
    }  # fmt: skip
    assert canonical_model_options(["b=1", "a=first"]) == ['a="first"', "b=1"]
    for bad in (["long_side"], ["=3"], ["a=1", "a=2"]):
        with pytest.raises(ConfigError):
            parse_model_options(bad)
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        BaselineConfig(model_options=("long_side",))
    one = keyed_config(BaselineConfig(model_options=("long_side=252", "seed=1")), "da3-small")
    two = keyed_config(BaselineConfig(model_options=("seed=1", "long_side=252")), "da3-small")
    none = keyed_config(BaselineConfig(), "da3-small")
    assert one == two and one != none


def test_unknown_model_options_are_refused_with_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="takes no option long_sid.*long_side"):
        get_adapter("da3-small", device="meta", long_sid=252)
    with pytest.raises(ConfigError, match="its options are: seed"):
        get_adapter("sg-tiny", random_init=True, long_side=64)


def test_bf16_switch_reaches_the_forward_and_outputs_stay_float32() -> None:
    images = [torch.randint(0, 256, (96, 128, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(k))
              for k in range(2)]  # fmt: skip
    seen = {}
    for precision in ("auto", "bf16"):
        adapter = get_adapter("sg-tiny", random_init=True, precision=precision)  # seed 0: same weights
        linear = next(m for m in adapter.module.modules() if isinstance(m, torch.nn.Linear))
        dtypes: list[torch.dtype] = []
        hook = linear.register_forward_hook(lambda _m, _i, out, d=dtypes: d.append(out.dtype))
        with torch.no_grad():
            out = adapter(adapter.preprocess(images))
        hook.remove()
        seen[precision] = (dtypes[0], out)
        assert all(t.dtype == torch.float32 for t in (out.cam_from_world, out.K, out.depth, out.depth_conf))
    assert seen["auto"][0] == torch.float32  # fp32 on the CPU
    assert seen["bf16"][0] == torch.bfloat16
    assert not torch.equal(seen["auto"][1].depth, seen["bf16"][1].depth)


def test_run_options_reach_every_model_stage() -> None:
    parser = build_parser()
    args = parser.parse_args(
        ["run", "--device", "cpu", "--precision", "bf16", "--model-options", "long_side=252", "seed=3"]
    )
    del args.verbose
    args.__dict__.pop("source")
    cfg = config_from_args(args, RunConfig)
    assert isinstance(cfg, RunConfig) and cfg.model_options == ("long_side=252", "seed=3")
    for stage in ("baseline", "adapt", "predict"):
        sc = cfg.stage_config(stage)
        assert (sc.device, sc.precision) == ("cpu", "bf16"), stage
    assert cfg.stage_config("baseline").model_options == cfg.stage_config("adapt").model_options == (
        "long_side=252", "seed=3",
    )  # fmt: skip
    assert cfg.stage_config("match").device == "cpu"
    default = RunConfig()
    assert default.stage_config("baseline").device == "auto" and default.stage_config("match").device == "auto"
    with pytest.raises(ConfigError, match="model_options"):
        RunConfig(baseline=BaselineConfig(model_options=("long_side=252",)))
