"""Ground-truth depth maps and validity masks, as the DA3 benchmark defines them per dataset.

A view's GT depth is described by its :class:`~selfgeom.schemas.manifest.ViewGT`:

- ``depth_format``: ``npy`` (float array), ``png_u16`` (16-bit PNG), ``raw_f32`` (headerless
  float32 H×W, ETH3D);
- raw values equal to ``depth_invalid_value`` (compared *before* scaling, e.g. 7Scenes' 65535) are
  invalid; metres = raw × ``depth_scale``;
- a pixel is valid iff its depth is finite and > 0, it is not the invalid value, and the optional
  mask passes ``mask_rule`` (``valid_if_ne_1``: ETH3D, value 1 = invalid; ``valid_if_eq_0``:
  HiRoom aliasing mask, any non-zero = invalid).

This contains every per-dataset rule of the protocol (7Scenes ``>0 and != 65535``, ETH3D
``mask != 1 and depth not in {0, inf}``, HiRoom ``depth > 0 and aliasing == 0``, ScanNet++
``> 0`` at the raw resolution; its 1024×768 resize is in :mod:`selfgeom.datasets.da3.scannetpp`).
It is a superset for ETH3D: NaN and negative depths are invalid too (ETH3D stores neither).

Unit check (catches e.g. millimetres declared as metres): the median of the valid depths must
lie in ``plausible_median_m`` (default 0.01 m to 200 m), else :class:`BadInputError`. Indoor
scenes in mm read as m give medians of ~1000-5000 "m"; metres read as mm give ~0.002 m.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT, ViewRecord

__all__ = ["PLAUSIBLE_MEDIAN_DEPTH_M", "read_depth_file", "read_gt_depth", "read_gt_valid_mask", "read_mask_file"]

logger = logging.getLogger(__name__)

PLAUSIBLE_MEDIAN_DEPTH_M: tuple[float, float] = (0.01, 200.0)


def _view(manifest: SceneManifest, view: ViewRecord | str | int) -> ViewRecord:
    if isinstance(view, ViewRecord):
        return view
    if isinstance(view, int):
        return manifest.views[view]
    for v in manifest.views:
        if v.name == view:
            return v
    raise BadInputError(f"no view named {view!r}", scene=manifest.scene_id)


def _gt(manifest: SceneManifest, view: ViewRecord) -> ViewGT:
    if view.gt is None:
        raise BadInputError(f"view {view.name!r} has no ground truth", scene=manifest.scene_id, path=view.image_path)
    return view.gt


def read_depth_file(
    path: str | Path, depth_format: str, height: int, width: int, *, scene: str | None = None
) -> np.ndarray:
    """Raw depth values ``(H, W)`` (float64 for floats, uint16 for PNG), shape checked."""
    p = Path(path)
    if not p.is_file():
        raise BadInputError(
            "GT depth file is missing", scene=scene, path=p, fix="restore it or drop depth from the view"
        )
    if depth_format == "npy":
        try:
            raw = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise BadInputError(f"unreadable .npy depth: {exc}", scene=scene, path=p) from exc
        if raw.ndim == 3 and raw.shape[-1] == 1:
            raw = raw[..., 0]
        elif raw.ndim == 3 and raw.shape[0] == 1:
            raw = raw[0]
        if not np.issubdtype(raw.dtype, np.number) or np.issubdtype(raw.dtype, np.complexfloating):
            raise BadInputError(f"depth array has dtype {raw.dtype}", scene=scene, path=p)
    elif depth_format == "png_u16":
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise BadInputError("unreadable or truncated depth PNG", scene=scene, path=p, fix="re-copy the file")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise BadInputError(
                f"depth PNG must be single-channel uint16, got {raw.dtype} with shape {raw.shape}",
                scene=scene,
                path=p,
                fix="store depth as a 16-bit grey PNG",
            )
    elif depth_format == "raw_f32":
        raw = np.fromfile(p, dtype=np.float32)
        if raw.size != height * width:
            raise BadInputError(
                f"raw float32 depth has {raw.size} values, expected {height}x{width} = {height * width}",
                scene=scene,
                path=p,
                fix="the depth must belong to the full-resolution image",
            )
        raw = raw.reshape(height, width)
    else:
        raise BadInputError(f"unknown depth format {depth_format!r}", scene=scene, path=p)
    if raw.ndim != 2:
        raise BadInputError(f"depth must be a 2-D map, got shape {raw.shape}", scene=scene, path=p)
    if raw.shape != (height, width):
        raise BadInputError(
            f"depth is {raw.shape[1]}x{raw.shape[0]} but the image is {width}x{height}",
            scene=scene,
            path=p,
            fix="GT depth must have the image's resolution",
        )
    return raw


def read_mask_file(path: str | Path, rule: str, height: int, width: int, *, scene: str | None = None) -> np.ndarray:
    """Boolean validity ``(H, W)`` from a mask image under ``rule``.

    ``valid_if_ne_1`` reads the mask as grey (DA3: ``IMREAD_GRAYSCALE``); ``valid_if_eq_0`` marks a
    pixel invalid when any channel is non-zero.
    """
    p = Path(path)
    if not p.is_file():
        raise BadInputError("GT mask file is missing", scene=scene, path=p)
    flag = cv2.IMREAD_GRAYSCALE if rule == "valid_if_ne_1" else cv2.IMREAD_UNCHANGED
    m = cv2.imread(str(p), flag)
    if m is None:
        raise BadInputError("unreadable or truncated mask image", scene=scene, path=p, fix="re-copy the file")
    if m.shape[:2] != (height, width):
        raise BadInputError(f"mask is {m.shape[1]}x{m.shape[0]} but the image is {width}x{height}", scene=scene, path=p)
    if rule == "valid_if_ne_1":
        return m != 1
    if rule == "valid_if_eq_0":
        return ~(m.reshape(height, width, -1) != 0).any(axis=-1)
    raise BadInputError(f"unknown mask rule {rule!r}", scene=scene, path=p)


def _check_units(
    depth_m: np.ndarray, valid: np.ndarray, gt: ViewGT, plausible: tuple[float, float], path: Path, scene: str
) -> None:
    if not valid.any():
        logger.warning("scene %s: GT depth %s has no valid pixel", scene, path)
        return
    median = float(np.median(depth_m[valid]))
    lo, hi = plausible
    if not lo <= median <= hi:
        hint = "millimetres declared as metres?" if median > hi else "metres declared as millimetres?"
        raise BadInputError(
            f"implausible GT depth: median {median:.4g} m with depth_scale={gt.depth_scale} "
            f"(expected {lo} m to {hi} m; {hint})",
            scene=scene,
            path=path,
            fix="set depth_scale so that raw * depth_scale is in metres",
        )


def read_gt_depth(
    manifest: SceneManifest,
    view: ViewRecord | str | int,
    *,
    plausible_median_m: tuple[float, float] | None = PLAUSIBLE_MEDIAN_DEPTH_M,
) -> tuple[np.ndarray, np.ndarray]:
    """GT z-depth of one view in metres and its validity mask.

    Args:
        manifest: the scene.
        view: a view of it, its name or its index.
        plausible_median_m: unit check range (module docstring); ``None`` disables it.

    Returns:
        ``depth_m`` float32 ``(H, W)`` with 0 at invalid pixels, and ``valid`` bool ``(H, W)``.
    """
    v = _view(manifest, view)
    gt = _gt(manifest, v)
    if gt.depth_path is None:
        raise BadInputError(f"view {v.name!r} has no GT depth", scene=manifest.scene_id, path=v.image_path)
    path = manifest.resolve(gt.depth_path)
    raw = read_depth_file(path, gt.depth_format, v.height, v.width, scene=manifest.scene_id)
    invalid = np.zeros(raw.shape, dtype=bool)
    if gt.depth_invalid_value is not None:
        invalid |= raw == gt.depth_invalid_value
    depth = raw.astype(np.float64) * gt.depth_scale
    valid = np.isfinite(depth) & (depth > 0) & ~invalid
    if gt.mask_path is not None:
        valid &= read_mask_file(
            manifest.resolve(gt.mask_path), gt.mask_rule, v.height, v.width, scene=manifest.scene_id
        )
    depth_m = np.where(valid, depth, 0.0).astype(np.float32)
    if plausible_median_m is not None:
        _check_units(depth_m, valid, gt, plausible_median_m, path, manifest.scene_id)
    return depth_m, valid


def read_gt_valid_mask(manifest: SceneManifest, view: ViewRecord | str | int) -> np.ndarray | None:
    """The protocol's GT validity mask of a view, with its fallbacks for missing files.

    With GT depth: ``read_gt_depth(...)[1]``. Without: the mask alone when the view has one (DA3's
    ETH3D treats missing depth as valid everywhere), else ``None``, meaning "no GT mask: only
    NaN, inf and <= 0 predictions are dropped" (protocol §3.2).
    """
    v = _view(manifest, view)
    gt = v.gt
    if gt is None:
        return None
    if gt.depth_path is not None:
        return read_gt_depth(manifest, v, plausible_median_m=None)[1]
    if gt.mask_path is not None:
        return read_mask_file(manifest.resolve(gt.mask_path), gt.mask_rule, v.height, v.width, scene=manifest.scene_id)
    return None
