"""DA3 benchmark frame sampling, reference view and model input resolution.

Frame sampling (``depth_anything_3/bench/evaluator.py:427-471``): with ``N > max_frames``,
``random.seed(42); idx = list(range(N)); random.shuffle(idx); sorted(idx[:max_frames])``. The
module-level ``random`` functions are bound methods of one hidden ``random.Random`` instance, so a
local ``random.Random(seed)`` produces the identical shuffle without touching global state (the
tests check this against the global recipe and the protocol's test vectors). The reference view is
the first frame of the sorted selection, i.e. ``manifest.views[0]``.

Input resolution (``depth_anything_3/utils/io/input_processor.py``, ``upper_bound_resize``): the
longest side goes to ``process_res`` (504) with ``int(round(side * scale))`` per side (Python's
round-half-even), then each side goes to the nearest multiple of the patch size (14), ties up.
Intrinsics follow with :func:`selfgeom.geometry.camera.scale_intrinsics`, i.e. the centre-origin
pixel convention ``c' = (c + 0.5) s - 0.5``. DA3 itself scales ``c' = c s``; the difference is
``0.5 (s - 1)`` px (-0.106 px for 640 -> 504).
"""

from __future__ import annotations

import dataclasses
import logging
import random

import cv2
import numpy as np
import torch

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.geometry.camera import scale_intrinsics
from selfgeom.schemas.manifest import SceneManifest, ViewRecord

__all__ = [
    "DA3_MAX_FRAMES",
    "DA3_PATCH_SIZE",
    "DA3_PROCESS_RES",
    "DA3_SEED",
    "da3_sample_indices",
    "model_input_intrinsics",
    "model_input_size",
    "nearest_multiple",
    "reference_view",
    "resize_for_model",
    "subsample_manifest",
]

logger = logging.getLogger(__name__)

DA3_MAX_FRAMES = 100
DA3_SEED = 42
DA3_PROCESS_RES = 504
DA3_PATCH_SIZE = 14


def da3_sample_indices(num_frames: int, max_frames: int | None = DA3_MAX_FRAMES, seed: int = DA3_SEED) -> list[int]:
    """Sorted frame indices selected by the DA3 recipe; all frames when ``num_frames <= max_frames``.

    ``max_frames=None`` keeps every frame.
    """
    if num_frames < 0:
        raise ConfigError(f"num_frames must be >= 0, got {num_frames}")
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1 or None, got {max_frames}")
    if max_frames is None or num_frames <= max_frames:
        return list(range(num_frames))
    idx = list(range(num_frames))
    random.Random(seed).shuffle(idx)
    return sorted(idx[:max_frames])


def subsample_manifest(
    manifest: SceneManifest, max_frames: int | None = DA3_MAX_FRAMES, seed: int = DA3_SEED
) -> SceneManifest:
    """The manifest restricted to the DA3 selection of its views (order kept).

    ``provenance["frame_indices"]`` is composed with any earlier selection, so it always indexes
    the dataset's original frame order.
    """
    sel = da3_sample_indices(len(manifest.views), max_frames, seed)
    if len(sel) == len(manifest.views):
        return manifest
    prov = dict(manifest.provenance)
    earlier = prov.get("frame_indices")
    base = (
        list(earlier)
        if earlier is not None and len(earlier) == len(manifest.views)
        else list(range(len(manifest.views)))
    )
    views = tuple(manifest.views[i] for i in sel)
    prov["num_frames_total"] = prov.get("num_frames_total", len(manifest.views))
    prov["frame_indices"] = [base[i] for i in sel]
    prov["sampling"] = {"recipe": "da3", "max_frames": max_frames, "seed": seed}
    prov["reference_view"] = views[0].name
    return dataclasses.replace(manifest, views=views, provenance=prov)


def reference_view(manifest: SceneManifest) -> ViewRecord:
    """The DA3 reference view (``ref_view_strategy="first"``): the first view of the manifest."""
    if not manifest.views:
        raise ConfigError(f"scene {manifest.scene_id!r} has no views")
    return manifest.views[0]


def nearest_multiple(x: int, multiple: int) -> int:
    """Nearest multiple of ``multiple`` to ``x``, ties rounding up; at least ``multiple``."""
    down = (x // multiple) * multiple
    up = down + multiple
    return max(multiple, up if up - x <= x - down else down)


def _check_res(process_res: int, patch_size: int) -> None:
    if process_res < 1 or patch_size < 1:
        raise ConfigError(f"process_res and patch_size must be >= 1, got {process_res}, {patch_size}")


def _bounded_size(width: int, height: int, process_res: int) -> tuple[int, int]:
    if width < 1 or height < 1:
        raise ShapeError(f"image size must be positive, got {width}x{height}")
    longest = max(width, height)
    if longest == process_res:
        return width, height
    scale = process_res / float(longest)
    return max(1, round(width * scale)), max(1, round(height * scale))


def model_input_size(
    width: int, height: int, *, process_res: int = DA3_PROCESS_RES, patch_size: int = DA3_PATCH_SIZE
) -> tuple[int, int]:
    """``(width, height)`` fed to the model for an image of ``width x height``.

    Examples: 640x480 -> (504, 378); 6048x4032 -> (504, 336); 1920x1080 -> (504, 280).
    DA3 lets a side below ``patch_size / 2`` collapse to 1; here it becomes ``patch_size``.
    """
    _check_res(process_res, patch_size)
    w1, h1 = _bounded_size(width, height, process_res)
    return nearest_multiple(w1, patch_size), nearest_multiple(h1, patch_size)


def model_input_intrinsics(
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    process_res: int = DA3_PROCESS_RES,
    patch_size: int = DA3_PATCH_SIZE,
) -> torch.Tensor:
    """Intrinsics ``(*B, 3, 3)`` of the model input, centre-origin pixel convention.

    The two DA3 resizes compose to one resize from ``(height, width)`` to the final size, so a
    single :func:`scale_intrinsics` call is exact.
    """
    w2, h2 = model_input_size(width, height, process_res=process_res, patch_size=patch_size)
    return scale_intrinsics(K, (height, width), (h2, w2))


def resize_for_model(
    image: np.ndarray, *, process_res: int = DA3_PROCESS_RES, patch_size: int = DA3_PATCH_SIZE
) -> np.ndarray:
    """Resize an ``(H, W, C)`` image exactly as DA3's ``upper_bound_resize`` input processor.

    Step 1 scales the longest side to ``process_res`` (``INTER_AREA`` when shrinking,
    ``INTER_CUBIC`` when enlarging); step 2 rounds each side to a multiple of ``patch_size``
    (``INTER_CUBIC`` if either side grows, else ``INTER_AREA``).
    """
    if image.ndim not in (2, 3):
        raise ShapeError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    _check_res(process_res, patch_size)
    h0, w0 = image.shape[:2]
    w1, h1 = _bounded_size(w0, h0, process_res)
    out = image
    if (w1, h1) != (w0, h0):
        interp = cv2.INTER_CUBIC if process_res / float(max(w0, h0)) > 1.0 else cv2.INTER_AREA
        out = cv2.resize(out, (w1, h1), interpolation=interp)
    w2, h2 = nearest_multiple(w1, patch_size), nearest_multiple(h1, patch_size)
    if (w2, h2) != (w1, h1):
        interp = cv2.INTER_CUBIC if (w2 > w1 or h2 > h1) else cv2.INTER_AREA
        out = cv2.resize(out, (w2, h2), interpolation=interp)
    return out
