"""Shared preprocessing: resize rule, normalisation, and clear errors for bad images."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfgeom.datasets.sampling import resize_for_model
from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.models.base import InputRule, ModelInput, VFMAdapter, VFMOutput
from selfgeom.models.pi3 import Pi3Adapter, pi3_input_rule
from selfgeom.models.preprocess import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    check_rgb_uint8,
    model_input_hw,
    preprocess_images,
    validate_model_input,
)
from selfgeom.models.vggt import vggt_input_rule

DA3_RULE = InputRule(long_side=504, multiple=14, normalisation="imagenet")
UNIT_RULE = InputRule(long_side=140, multiple=14, normalisation="unit")


def _images(n: int, h: int = 480, w: int = 640, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_imagenet_rule_matches_da3_resize_and_normalisation() -> None:
    imgs = _images(2)
    out = preprocess_images(imgs, DA3_RULE)
    assert out.images.shape == (1, 2, 3, 378, 504)
    assert out.images.dtype == torch.float32
    assert out.input_hw == (378, 504)
    assert out.original_hw == ((480, 640), (480, 640))
    assert out.n_views == 2
    ref = torch.from_numpy(resize_for_model(imgs[1], process_res=504, patch_size=14)).permute(2, 0, 1).float() / 255
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    torch.testing.assert_close(out.images[0, 1], (ref - mean) / std, rtol=0, atol=1e-6)


def test_unit_rule_keeps_rgb_in_unit_range_and_tensor_input_equals_numpy() -> None:
    imgs = _images(3, 300, 200)
    out = preprocess_images(imgs, UNIT_RULE)
    # 200x300 -> long side 140 -> 93x140 -> nearest multiples of 14: 98x140 (w x h)
    assert out.input_hw == (140, 98)
    ref = torch.from_numpy(resize_for_model(imgs[0], process_res=140, patch_size=14)).permute(2, 0, 1).float() / 255
    assert torch.equal(out.images[0, 0], ref)
    assert 0.0 <= float(out.images.min()) and float(out.images.max()) <= 1.0
    again = preprocess_images([torch.from_numpy(a) for a in imgs], UNIT_RULE)
    assert torch.equal(again.images, out.images)


def test_views_of_slightly_different_size_that_map_to_one_model_size_are_accepted() -> None:
    out = preprocess_images(_images(1, 480, 640) + _images(1, 482, 642, seed=1), DA3_RULE)
    assert out.input_hw == (378, 504)
    assert out.original_hw == ((480, 640), (482, 642))


@pytest.mark.parametrize(
    ("image", "needle"),
    [
        (np.zeros((32, 48), np.uint8), "grayscale"),
        (np.zeros((32, 48, 1), np.uint8), "grayscale"),
        (np.zeros((32, 48, 4), np.uint8), "RGBA"),
        (np.zeros((3, 32, 48), np.uint8), "channel-first"),
        (np.zeros((32, 48, 3), np.float32), "dtype float32"),
        (np.zeros((32, 48, 3), np.uint16), "dtype uint16"),
        (np.zeros((0, 48, 3), np.uint8), "empty"),
        (np.zeros((32, 48, 2), np.uint8), "shape"),
        ([[1, 2, 3]], "list"),
    ],
)
def test_bad_images_are_refused_with_a_clear_error(image: object, needle: str) -> None:
    with pytest.raises(BadInputError, match=needle) as info:
        preprocess_images([_images(1, 32, 48)[0], image], UNIT_RULE)  # type: ignore[list-item]
    assert "image 1" in str(info.value)
    assert "read_image_rgb" in str(info.value)


def test_rgba_tensor_is_refused_too() -> None:
    with pytest.raises(BadInputError, match="RGBA"):
        check_rgb_uint8(torch.zeros(8, 8, 4, dtype=torch.uint8))


def test_no_images_is_an_error() -> None:
    with pytest.raises(BadInputError, match="no images"):
        preprocess_images([], UNIT_RULE)


def test_views_mapping_to_different_model_sizes_are_refused() -> None:
    with pytest.raises(BadInputError, match="different model input sizes") as info:
        preprocess_images(_images(1, 480, 640) + _images(1, 640, 480), DA3_RULE)
    assert "640x480->504x378" in str(info.value) and "480x640->378x504" in str(info.value)


def test_extreme_aspect_ratio_is_refused() -> None:
    with pytest.raises(BadInputError, match="distorting its aspect ratio"):
        preprocess_images(_images(1, 30, 2000), DA3_RULE)


def test_preprocessing_is_deterministic() -> None:
    imgs = _images(2)
    assert torch.equal(preprocess_images(imgs, DA3_RULE).images, preprocess_images(imgs, DA3_RULE).images)


def test_validate_model_input_refuses_what_the_model_cannot_take() -> None:
    good = ModelInput(images=torch.zeros(1, 2, 3, 28, 42), original_hw=((28, 42),) * 2, input_hw=(28, 42))
    validate_model_input(good, UNIT_RULE, model="m")
    odd = ModelInput(images=torch.zeros(1, 1, 3, 30, 42), original_hw=((30, 42),), input_hw=(30, 42))
    with pytest.raises(BadInputError, match="multiples of 14, got 30x42"):
        validate_model_input(odd, UNIT_RULE, model="m")
    f64 = ModelInput(images=torch.zeros(1, 1, 3, 28, 42, dtype=torch.float64), original_hw=((28, 42),),
                     input_hw=(28, 42))
    with pytest.raises(BadInputError, match="float32"):
        validate_model_input(f64, UNIT_RULE, model="m")
    nan = good.images.clone()
    nan[0, 1, 0, 3, 4] = float("nan")
    with pytest.raises(BadInputError, match="NaN or inf"):
        validate_model_input(ModelInput(images=nan, original_hw=good.original_hw, input_hw=(28, 42)), UNIT_RULE,
                             model="m")


def test_model_input_and_input_rule_check_themselves() -> None:
    with pytest.raises(ShapeError, match=r"\(1, N, 3, h, w\)"):
        ModelInput(images=torch.zeros(2, 3, 28, 42), original_hw=((28, 42),) * 2, input_hw=(28, 42))
    with pytest.raises(ShapeError, match="input_hw"):
        ModelInput(images=torch.zeros(1, 1, 3, 28, 42), original_hw=((28, 42),), input_hw=(42, 28))
    with pytest.raises(ShapeError, match="original sizes"):
        ModelInput(images=torch.zeros(1, 2, 3, 28, 42), original_hw=((28, 42),), input_hw=(28, 42))
    with pytest.raises(ConfigError):
        InputRule(long_side=10, multiple=14, normalisation="unit")
    with pytest.raises(ConfigError):
        InputRule(long_side=504, multiple=14, normalisation="bgr")  # type: ignore[arg-type]


def _output(n: int = 2, h: int = 4, w: int = 6) -> dict[str, torch.Tensor]:
    return {
        "cam_from_world": torch.eye(4).repeat(n, 1, 1),
        "K": torch.eye(3).repeat(n, 1, 1),
        "depth": torch.ones(n, h, w),
        "depth_conf": torch.ones(n, h, w),
    }


def test_vfm_output_checks_shapes_and_reports_non_finite_values() -> None:
    out = VFMOutput(**_output())
    assert out.n_views == 2 and out.input_hw == (4, 6)
    out.check_finite("m")
    for key, shape in (("cam_from_world", (2, 3, 4)), ("K", (3, 3, 3)), ("depth", (2, 4)), ("depth_conf", (2, 4, 5))):
        bad = _output()
        bad[key] = torch.ones(shape)
        with pytest.raises(ShapeError, match="VFMOutput expects"):
            VFMOutput(**bad)
    for key, value in (("K", float("inf")), ("cam_from_world", float("nan")), ("depth_conf", float("-inf"))):
        bad = _output()
        bad[key] = bad[key].clone()
        bad[key].view(-1)[1] = value
        with pytest.raises(BadInputError, match=rf"model output {key} has 1 non-finite values") as info:
            VFMOutput(**bad).check_finite("m")
        assert "learning rate" in str(info.value)


def test_calling_an_adapter_rejects_non_finite_outputs() -> None:
    class Fixed(VFMAdapter):
        name = "fixed"
        reference_view_is_first = True
        qkv_target_regex = r"^qkv$"
        input_rule = UNIT_RULE

        def __init__(self, depth_value: float) -> None:
            self.depth_value = depth_value

        @property
        def module(self) -> torch.nn.Module:
            return torch.nn.Linear(1, 1)

        def forward(self, inputs: ModelInput) -> VFMOutput:
            o = _output(inputs.n_views, *inputs.input_hw)
            o["depth"] = torch.full_like(o["depth"], self.depth_value)
            return VFMOutput(**o)

        def load_weights(self, path: object) -> None:
            raise NotImplementedError

    inputs = Fixed(1.0).preprocess(_images(2, 28, 42))
    assert inputs.input_hw == (98, 140) and inputs.images.shape == (1, 2, 3, 98, 140)  # upsampled to 140
    assert torch.equal(Fixed(1.0)(inputs).depth, torch.ones(2, 98, 140))
    with pytest.raises(BadInputError, match="depth has 27440 non-finite"):
        Fixed(float("nan"))(inputs)


# ---- parity with each official loader's size arithmetic and resampling ------------------------


@pytest.mark.parametrize(
    ("rule", "hw", "expected"),
    [
        # π3 load_images_as_tensor, PIXEL_LIMIT=255000: 4:3 and 16:9 (w x h 574x434, 672x378)
        (pi3_input_rule(), (480, 640), (434, 574)),
        (pi3_input_rule(), (1080, 1920), (378, 672)),
        (pi3_input_rule(), (640, 480), (574, 434)),
        (pi3_input_rule(), (1000, 1000), (504, 504)),  # 36 x 36 patches = 254,016 px
        # VGGT load_and_preprocess_images: width 518, height round(h 518 / w / 14) 14
        (vggt_input_rule(), (480, 640), (392, 518)),
        (vggt_input_rule(), (1080, 1920), (294, 518)),
        (vggt_input_rule(), (640, 480), (518, 392)),  # portrait: long side 518, never cropped
        (vggt_input_rule(252), (480, 640), (196, 252)),
        # DA3 upper_bound_resize (unchanged)
        (DA3_RULE, (480, 640), (378, 504)),
        (DA3_RULE, (1080, 1920), (280, 504)),
    ],
)
def test_model_input_size_follows_the_official_loaders(rule: InputRule, hw: tuple[int, int], expected) -> None:
    assert model_input_hw(*hw, rule) == expected
    h, w = expected
    assert h % 14 == 0 and w % 14 == 0
    if rule.pixel_limit is not None:
        assert h * w <= rule.pixel_limit


def test_pi3_size_is_the_largest_under_the_pixel_limit_for_many_aspects() -> None:
    rule = pi3_input_rule()
    for w in range(300, 2400, 97):
        for h in (w * 3 // 4, w * 9 // 16, w):
            oh, ow = model_input_hw(h, w, rule)
            assert oh * ow <= 255_000
            # one more patch row or column would either pass the limit or move away from the aspect
            assert (oh + 14) * ow > 255_000 or abs((oh + 14) / ow - h / w) > abs(oh / ow - h / w)


def test_vggt_and_pi3_resample_once_with_pil() -> None:
    from PIL import Image

    img = _images(1, 480, 640)[0]
    for rule, method, hw in (
        (vggt_input_rule(), Image.Resampling.BICUBIC, (392, 518)),
        (pi3_input_rule(), Image.Resampling.LANCZOS, (434, 574)),
    ):
        out = preprocess_images([img], rule)
        assert out.input_hw == hw
        ref = np.array(Image.fromarray(img).resize((hw[1], hw[0]), method))
        assert torch.equal(out.images[0, 0], torch.from_numpy(ref).permute(2, 0, 1).float() / 255)


def test_adapters_use_the_official_rules() -> None:
    if _have("pi3"):
        assert Pi3Adapter("pi3", device="meta").input_rule == pi3_input_rule()
        assert Pi3Adapter("pi3", device="meta", long_side=252).input_rule == pi3_input_rule(long_side=252)
    assert pi3_input_rule(long_side=252) == InputRule(
        long_side=252, multiple=14, normalisation="unit", resample="pil-lanczos"
    )
    with pytest.raises(ConfigError, match="multiple of 14"):
        vggt_input_rule(250)
    with pytest.raises(ConfigError, match="cv2-da3"):
        InputRule(long_side=518, multiple=14, normalisation="unit", sizing="vggt")


def _have(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None
