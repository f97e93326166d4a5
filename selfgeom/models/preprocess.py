"""Shared image preprocessing for every adapter: validation, resize rule, normalisation.

Images enter as uint8 RGB ``(H, W, 3)`` numpy arrays or tensors (what
:func:`selfgeom.datasets.images.read_image_rgb` returns). Anything else (grayscale, RGBA,
channel-first, float or 16-bit images) is refused with :class:`BadInputError`: a silent
conversion would hide a loader bug, and the caller knows best how to drop alpha or expand gray.

Resize (:class:`~selfgeom.models.inputs.InputRule`): each model's official loader's size
arithmetic (:func:`model_input_hw`) and resampling (DA3's two cv2 steps,
:func:`selfgeom.datasets.sampling.resize_for_model`; one PIL bicubic resize for VGGT, one PIL
LANCZOS resize for π3). Only resizes: every pipeline stage maps original pixels to model pixels by
a per-axis scale, so a loader's crop or pad (VGGT's crop mode on portrait images) is not copied.
All views of one call must map to the same model size; DA3's own processor would centre-crop
mismatched views silently, which changes their intrinsics, so it is an error here.

Pixel convention: ``*_px`` coordinates are centre-origin (the centre of the top-left pixel is
(0, 0)); intrinsics of the model input follow
:func:`selfgeom.datasets.sampling.model_input_intrinsics`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import torch

from selfgeom.datasets.sampling import model_input_size, resize_for_model
from selfgeom.errors import BadInputError
from selfgeom.models.inputs import InputRule, ModelInput

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "MAX_ASPECT_DISTORTION",
    "check_rgb_uint8",
    "model_input_hw",
    "preprocess_images",
    "resize_image",
    "validate_model_input",
]

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MAX_ASPECT_DISTORTION = 1.25
"""Largest ratio between the horizontal and vertical resize factors (extreme strips are refused)."""

_FIX_RGB = "load images with selfgeom.datasets.images.read_image_rgb (uint8 RGB, H x W x 3)"


def check_rgb_uint8(image: object, index: int = 0) -> np.ndarray:
    """``image`` as a contiguous uint8 ``(H, W, 3)`` array; BadInputError says what is wrong."""
    where = f"image {index}"
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    if not isinstance(image, np.ndarray):
        raise BadInputError(f"{where} is a {type(image).__name__}, not an array or tensor", fix=_FIX_RGB)
    shape = tuple(image.shape)
    if image.ndim == 2 or (image.ndim == 3 and shape[2] == 1):
        raise BadInputError(f"{where} is grayscale with shape {shape}; the models need RGB", fix=_FIX_RGB)
    if image.ndim == 3 and shape[2] == 4:
        raise BadInputError(f"{where} is RGBA with shape {shape}; the models need RGB without alpha", fix=_FIX_RGB)
    if image.ndim == 3 and shape[0] in (1, 3, 4) and shape[2] not in (1, 3, 4):
        raise BadInputError(f"{where} looks channel-first with shape {shape}; expected (H, W, 3)", fix=_FIX_RGB)
    if image.ndim != 3 or shape[2] != 3:
        raise BadInputError(f"{where} has shape {shape}; expected (H, W, 3) RGB", fix=_FIX_RGB)
    if image.dtype != np.uint8:
        raise BadInputError(f"{where} has dtype {image.dtype}; expected uint8 RGB in [0, 255]", fix=_FIX_RGB)
    if shape[0] == 0 or shape[1] == 0:
        raise BadInputError(f"{where} is empty (shape {shape})", fix=_FIX_RGB)
    return np.ascontiguousarray(image)


def model_input_hw(height: int, width: int, rule: InputRule) -> tuple[int, int]:
    """The model input ``(h, w)`` of a ``height x width`` image under ``rule`` (its ``sizing``).

    Examples (multiple 14): DA3 504: 640x480 -> 504x378; VGGT 518: 640x480 -> 518x392, 480x640 ->
    392x518; π3 255,000 px: 640x480 -> 574x434, 1920x1080 -> 672x378 (w x h).
    """
    m = rule.multiple
    if rule.sizing == "da3":
        assert rule.long_side is not None
        w2, h2 = model_input_size(width, height, process_res=rule.long_side, patch_size=m)
        return h2, w2
    if rule.sizing == "vggt":
        assert rule.long_side is not None
        long, short = max(width, height), min(width, height)
        other = max(m, round(short * (rule.long_side / long) / m) * m)
        return (other, rule.long_side) if width >= height else (rule.long_side, other)
    assert rule.pixel_limit is not None
    limit = rule.pixel_limit
    scale = math.sqrt(limit / (width * height))
    w_t, h_t = width * scale, height * scale
    k, n = max(1, round(w_t / m)), max(1, round(h_t / m))
    while (k * m) * (n * m) > limit:  # ends: pixel_limit >= multiple^2
        if (k / n > w_t / h_t and k > 1) or n == 1:
            k -= 1
        else:
            n -= 1
    return n * m, k * m


def resize_image(image: np.ndarray, hw: tuple[int, int], rule: InputRule) -> np.ndarray:
    """``image`` (H, W, 3) uint8 resized to ``hw`` with the rule's resampling."""
    if rule.resample == "cv2-da3":
        assert rule.long_side is not None and rule.sizing == "da3"
        return resize_for_model(image, process_res=rule.long_side, patch_size=rule.multiple)
    from PIL import Image

    method = Image.Resampling.BICUBIC if rule.resample == "pil-bicubic" else Image.Resampling.LANCZOS
    h, w = hw
    if tuple(image.shape[:2]) == (h, w):
        return image
    return np.asarray(Image.fromarray(image).resize((w, h), method))


def preprocess_images(
    images: Sequence[np.ndarray | torch.Tensor], rule: InputRule, *, scene: str | None = None
) -> ModelInput:
    """Validate, resize and normalise ``images`` into one ``ModelInput`` (1, N, 3, h, w) float32."""
    if len(images) == 0:
        raise BadInputError("no images given", scene=scene, fix="pass at least one view")
    arrays = [check_rgb_uint8(im, i) for i, im in enumerate(images)]
    original_hw = tuple((int(a.shape[0]), int(a.shape[1])) for a in arrays)
    sizes = []
    for i, (h, w) in enumerate(original_hw):
        h2, w2 = model_input_hw(h, w, rule)
        sx, sy = w2 / w, h2 / h
        if max(sx, sy) / min(sx, sy) > MAX_ASPECT_DISTORTION:
            raise BadInputError(
                f"image {i} ({w}x{h}) would be resized to {w2}x{h2}, distorting its aspect ratio by "
                f"{max(sx, sy) / min(sx, sy):.2f}x (limit {MAX_ASPECT_DISTORTION})",
                scene=scene, fix="crop the image to a less extreme aspect ratio or raise the model's long side",
            )
        sizes.append((h2, w2))
    if len(set(sizes)) > 1:
        listing = ", ".join(f"{w}x{h}->{w2}x{h2}" for (h, w), (h2, w2) in zip(original_hw, sizes, strict=True))
        raise BadInputError(
            f"views map to different model input sizes ({listing})", scene=scene,
            fix="give all views of a scene the same size (crop or resize them, and their intrinsics, first)",
        )
    resized = [resize_image(a, sizes[0], rule) for a in arrays]
    x = torch.from_numpy(np.stack(resized)).permute(0, 3, 1, 2).to(torch.float32).div_(255.0)
    if rule.normalisation == "imagenet":
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(1, 3, 1, 1)
        x = (x - mean) / std
    return ModelInput(images=x[None].contiguous(), original_hw=original_hw, input_hw=sizes[0])


def validate_model_input(inputs: ModelInput, rule: InputRule, *, model: str) -> None:
    """Refuse a ``ModelInput`` the model cannot take: sides not multiples of ``rule.multiple``,
    a dtype other than float32, or non-finite pixels."""
    h, w = inputs.input_hw
    if h % rule.multiple or w % rule.multiple:
        raise BadInputError(
            f"{model} needs image sides that are multiples of {rule.multiple}, got {h}x{w}",
            fix="build the input with the adapter's preprocess()",
        )
    if inputs.images.dtype != torch.float32:
        raise BadInputError(
            f"{model} input images must be float32, got {inputs.images.dtype}",
            fix="build the input with the adapter's preprocess()",
        )
    if not bool(torch.isfinite(inputs.images).all()):
        raise BadInputError(f"{model} input images contain NaN or inf", fix="check the image loader")
