"""Image files: listing, natural ordering, header probing and full decoding with clear errors.

Pixels are used in their stored order: EXIF orientation tags are ignored, as COLMAP and the DA3
benchmark do, so calibrations given for the stored pixel grid stay valid. Every failure raises
:class:`~selfgeom.errors.BadInputError` naming the file.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from selfgeom.errors import BadInputError

__all__ = [
    "IMAGE_SUFFIXES",
    "image_size",
    "is_image_file",
    "list_image_files",
    "natural_sort_key",
    "read_image_rgb",
    "validate_image",
]

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"})
"""File suffixes (lower case) treated as images by the folder-style loaders."""

_DIGITS = re.compile(r"(\d+)")
_DECODE_ERRORS = (OSError, ValueError, SyntaxError, Image.DecompressionBombError)


def is_image_file(path: str | Path) -> bool:
    """True for a regular, non-hidden file with an image suffix."""
    p = Path(path)
    return p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()


def natural_sort_key(name: str) -> tuple[tuple[object, ...], str]:
    """Sort key that orders embedded integers numerically: ``img2 < img10``.

    ``re.split`` with a capture group alternates text and digit runs, so the tuples compare
    str with str and int with int at every position; the raw name breaks ties.
    """
    parts = _DIGITS.split(name)
    key = tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts))
    return key, name


def list_image_files(directory: str | Path, *, scene: str | None = None) -> list[Path]:
    """Image files directly inside ``directory`` (not recursive), in natural order."""
    d = Path(directory)
    if not d.is_dir():
        raise BadInputError(
            "image directory does not exist", scene=scene, path=d, fix="point the loader at a folder of images"
        )
    files = [p for p in d.iterdir() if is_image_file(p)]
    return sorted(files, key=lambda p: natural_sort_key(p.name))


def _open(path: Path, scene: str | None) -> Image.Image:
    if not path.is_file():
        raise BadInputError("image file is missing", scene=scene, path=path, fix="restore the file or remove the view")
    try:
        return Image.open(path)
    except UnidentifiedImageError as exc:
        raise BadInputError(
            f"not a readable image ({exc})", scene=scene, path=path, fix="replace the file with a valid image"
        ) from exc
    except _DECODE_ERRORS as exc:
        raise BadInputError(f"cannot open image: {exc}", scene=scene, path=path, fix="check the file") from exc


def _check_size(size: tuple[int, int], expected: tuple[int, int] | None, path: Path, scene: str | None) -> None:
    if expected is not None and tuple(size) != tuple(expected):
        raise BadInputError(
            f"image is {size[0]}x{size[1]} but its calibration is for {expected[0]}x{expected[1]}",
            scene=scene,
            path=path,
            fix="use the original, unresized images that the calibration belongs to",
        )


def _decode(p: Path, scene: str | None) -> Image.Image:
    im = _open(p, scene)
    try:
        im.load()
    except _DECODE_ERRORS as exc:
        im.close()
        raise BadInputError(
            f"image is truncated or corrupt ({exc})", scene=scene, path=p, fix="re-copy or re-export the image"
        ) from exc
    return im


def _size(
    path: str | Path, scene: str | None, expected_size: tuple[int, int] | None, *, decode: bool
) -> tuple[int, int]:
    p = Path(path)
    with (_decode if decode else _open)(p, scene) as im:
        size = (int(im.width), int(im.height))
    _check_size(size, expected_size, p, scene)
    return size


def image_size(
    path: str | Path, *, scene: str | None = None, expected_size: tuple[int, int] | None = None
) -> tuple[int, int]:
    """``(width, height)`` from the file header only (fast; does not detect truncation)."""
    return _size(path, scene, expected_size, decode=False)


def validate_image(
    path: str | Path, *, scene: str | None = None, expected_size: tuple[int, int] | None = None
) -> tuple[int, int]:
    """Fully decode the image (detects truncated and corrupt files) and return ``(width, height)``."""
    return _size(path, scene, expected_size, decode=True)


def read_image_rgb(
    path: str | Path, *, scene: str | None = None, expected_size: tuple[int, int] | None = None
) -> np.ndarray:
    """Decode to RGB ``uint8`` ``(H, W, 3)``.

    Grey, palette and alpha images are converted to RGB (alpha dropped); 16-bit images are
    reduced to their high byte.
    """
    p = Path(path)
    with _decode(p, scene) as im:
        _check_size((int(im.width), int(im.height)), expected_size, p, scene)
        if im.mode in ("I;16", "I;16B", "I;16L", "I"):
            arr = np.asarray(im, dtype=np.uint32) >> 8
            arr = np.clip(arr, 0, 255).astype(np.uint8)
            return np.ascontiguousarray(np.repeat(arr[..., None], 3, axis=-1))
        return np.ascontiguousarray(np.asarray(im.convert("RGB"), dtype=np.uint8))
