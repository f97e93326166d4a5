"""What a model is given: the rule that resizes images for it (:class:`InputRule`) and the
preprocessed views (:class:`ModelInput`). :mod:`selfgeom.models.preprocess` applies the rule;
:mod:`selfgeom.models.base` (which re-exports both) defines the adapters that take the input.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import torch

from selfgeom.errors import ConfigError, ShapeError

__all__ = ["InputRule", "ModelInput", "subset_inputs"]

Normalisation = Literal["imagenet", "unit"]
Sizing = Literal["da3", "vggt", "pi3"]
Resample = Literal["cv2-da3", "pil-bicubic", "pil-lanczos"]


@dataclasses.dataclass(frozen=True)
class InputRule:
    """How images are resized for the model (:func:`selfgeom.models.preprocess.model_input_hw`).

    ``sizing`` (each official loader's arithmetic; every rule only resizes, never crops or pads):

    - ``"da3"``: DA3's ``upper_bound_resize``: the long side to ``long_side`` (``round``), then
      each side to the nearest multiple of ``multiple``;
    - ``"vggt"``: VGGT's ``load_and_preprocess_images``: the long side to ``long_side`` (itself a
      multiple), the other side to ``round(side * long_side / long / multiple) * multiple``;
    - ``"pi3"``: π3's ``load_images_as_tensor``: sides ``k * multiple`` and ``m * multiple`` with
      ``k, m = round(side * sqrt(pixel_limit / (W H)) / multiple)``, the one that overshoots the
      aspect ratio decremented until ``k m multiple^2 <= pixel_limit`` (``long_side`` is None).

    ``resample``: ``"cv2-da3"`` DA3's two cv2 steps (``INTER_AREA`` shrinking, ``INTER_CUBIC``
    enlarging), ``"pil-bicubic"`` (VGGT) or ``"pil-lanczos"`` (π3): one PIL resize to the final size.
    ``normalisation``: ``"imagenet"`` (the preprocessing applies ImageNet mean/std: DA3) or
    ``"unit"`` (RGB in [0, 1]; sg-tiny, VGGT and π3 normalise inside their forward).
    """

    long_side: int | None
    multiple: int
    normalisation: Normalisation
    sizing: Sizing = "da3"
    resample: Resample = "cv2-da3"
    pixel_limit: int | None = None

    def __post_init__(self) -> None:
        if (self.long_side is None) != (self.sizing == "pi3"):
            raise ConfigError("InputRule: long_side is None exactly for sizing='pi3' (which uses pixel_limit)")
        if self.multiple < 1 or (self.long_side is not None and self.long_side < self.multiple):
            raise ConfigError(
                f"InputRule needs 1 <= multiple <= long_side, got long_side={self.long_side}, multiple={self.multiple}"
            )
        if self.normalisation not in ("imagenet", "unit"):
            raise ConfigError(f"InputRule.normalisation must be 'imagenet' or 'unit', got {self.normalisation!r}")
        if self.sizing not in ("da3", "vggt", "pi3") or self.resample not in ("cv2-da3", "pil-bicubic", "pil-lanczos"):
            raise ConfigError(f"InputRule: unknown sizing {self.sizing!r} or resample {self.resample!r}")
        if self.resample == "cv2-da3" and self.sizing != "da3":
            raise ConfigError("InputRule: resample='cv2-da3' is DA3's own two-step resize; it needs sizing='da3'")
        if self.sizing == "vggt" and self.long_side is not None and self.long_side % self.multiple:
            raise ConfigError(
                f"VGGT's sizing sets the long side to long_side itself: it must be a multiple of "
                f"{self.multiple}, got {self.long_side}"
            )
        if (self.sizing == "pi3") != (self.pixel_limit is not None):
            raise ConfigError("InputRule: pixel_limit is given exactly with sizing='pi3'")
        if self.pixel_limit is not None and self.pixel_limit < self.multiple**2:
            raise ConfigError(f"InputRule.pixel_limit must be >= {self.multiple**2}, got {self.pixel_limit}")


@dataclasses.dataclass(frozen=True)
class ModelInput:
    """Preprocessed views: ``images`` (1,N,3,h,w) float32 as the model expects them.

    ``original_hw`` is each view's (H, W) before resizing; ``input_hw`` is the model's (h, w).
    """

    images: torch.Tensor
    original_hw: tuple[tuple[int, int], ...]
    input_hw: tuple[int, int]

    def __post_init__(self) -> None:
        im = self.images
        if im.ndim != 5 or im.shape[0] != 1 or im.shape[2] != 3:
            raise ShapeError(f"ModelInput.images must be (1, N, 3, h, w), got {tuple(im.shape)}")
        if tuple(im.shape[-2:]) != tuple(self.input_hw):
            raise ShapeError(f"ModelInput.input_hw {self.input_hw} != images (h, w) {tuple(im.shape[-2:])}")
        if len(self.original_hw) != im.shape[1]:
            raise ShapeError(f"ModelInput has {im.shape[1]} views but {len(self.original_hw)} original sizes")

    @property
    def n_views(self) -> int:
        return int(self.images.shape[1])


def subset_inputs(inputs: ModelInput, views: Sequence[int]) -> ModelInput:
    """The model input of ``views`` (in that order)."""
    idx = torch.as_tensor(list(views), dtype=torch.long)
    return ModelInput(
        images=inputs.images.index_select(1, idx.to(inputs.images.device)),
        original_hw=tuple(inputs.original_hw[v] for v in views),
        input_hw=inputs.input_hw,
    )
