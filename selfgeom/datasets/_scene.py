"""Shared loader plumbing: calibration checks, relative paths, frame sampling and manifest assembly.

Every loader lists its candidate views in the dataset's own frame order, then calls
:func:`build_manifest`, which applies the DA3 frame sampling, validates the selected images and
rejects scenes with fewer than two usable views.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, TypedDict

import numpy as np

from selfgeom.datasets.images import image_size, validate_image
from selfgeom.datasets.sampling import DA3_MAX_FRAMES, DA3_SEED, da3_sample_indices
from selfgeom.errors import BadInputError, ConfigError
from selfgeom.schemas.manifest import SceneGT, SceneManifest, ViewGT, ViewRecord, sanitize_scene_id

__all__ = [
    "MIN_VIEWS",
    "ROTATION_TOL",
    "ImageCheck",
    "SamplingOptions",
    "ViewCandidate",
    "build_manifest",
    "cam_from_world_tuple",
    "check_K",
    "gt_geometry",
    "intrinsics_tuple",
    "present_scenes",
    "relpath",
]

logger = logging.getLogger(__name__)

ImageCheck = Literal["decode", "header"]
"""``decode``: fully decode each selected image (detects truncation); ``header``: read sizes only."""


class SamplingOptions(TypedDict, total=False):
    """The frame sampling and image check every loader takes; defaults: :func:`build_manifest`'s
    (``max_frames=DA3_MAX_FRAMES``, ``seed=DA3_SEED``, ``check_images="decode"``)."""

    max_frames: int | None
    seed: int
    check_images: ImageCheck


MIN_VIEWS = 2
ROTATION_TOL = 1e-3
"""Max abs entry of ``R R^T - I`` (and ``|det R - 1|``) accepted for a GT rotation."""


@dataclasses.dataclass(frozen=True)
class ViewCandidate:
    """A view found by a loader, before sampling and image validation.

    ``expected_size`` is the ``(width, height)`` the calibration declares, checked against the
    image; ``calib_path`` names the file that declared it, for error messages.
    """

    name: str
    image_path: Path
    gt: ViewGT | None = None
    expected_size: tuple[int, int] | None = None
    calib_path: Path | None = None


def relpath(path: str | Path, root: str | Path) -> str:
    """``path`` relative to ``root`` in POSIX form, or absolute when it lies outside ``root``."""
    p, r = Path(path).resolve(), Path(root).resolve()
    try:
        return p.relative_to(r).as_posix()
    except ValueError:
        return p.as_posix()


def cam_from_world_tuple(
    matrix: Any, *, scene: str | None, path: str | Path | None, what: str = "pose"
) -> tuple[tuple[float, ...], ...]:
    """Validate a rigid ``cam_from_world`` (3x4 or 4x4) and return it as a 4x4 tuple of floats.

    Rejects non-finite entries, a last row other than ``[0, 0, 0, 1]`` and a rotation that is
    not orthonormal with ``det = +1`` within :data:`ROTATION_TOL`.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape not in ((3, 4), (4, 4)):
        raise BadInputError(f"{what} must be 3x4 or 4x4, got shape {m.shape}", scene=scene, path=path)
    if not np.all(np.isfinite(m)):
        raise BadInputError(f"{what} has non-finite entries", scene=scene, path=path, fix="repair the pose file")
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
        raise BadInputError(f"{what} last row is {m[3].tolist()}, not [0, 0, 0, 1]", scene=scene, path=path)
    R = m[:3, :3]
    ortho_err = float(np.max(np.abs(R @ R.T - np.eye(3))))
    det = float(np.linalg.det(R))
    if ortho_err > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise BadInputError(
            f"{what} rotation is not a rotation (max|RR^T-I| = {ortho_err:.2e}, det = {det:.6f})",
            scene=scene,
            path=path,
            fix="check the pose convention and file format",
        )
    return tuple(tuple(float(x) for x in row) for row in m)


def intrinsics_tuple(
    fx: float, fy: float, cx: float, cy: float, *, scene: str | None, path: str | Path | None
) -> tuple[tuple[float, ...], ...]:
    """``K`` as a 3x3 tuple; focal lengths must be positive and all values finite."""
    vals = np.array([fx, fy, cx, cy], dtype=np.float64)
    if not np.all(np.isfinite(vals)) or fx <= 0 or fy <= 0:
        raise BadInputError(
            f"invalid intrinsics fx={fx} fy={fy} cx={cx} cy={cy}", scene=scene, path=path, fix="check the calibration"
        )
    return ((float(fx), 0.0, float(cx)), (0.0, float(fy), float(cy)), (0.0, 0.0, 1.0))


def check_K(K: Any, *, scene: str | None, path: str | Path | None) -> tuple[tuple[float, ...], ...]:
    """Validate a 3x3 pinhole ``K`` (skew allowed, positive focal lengths) and return it as a tuple."""
    m = np.asarray(K, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise BadInputError(f"K must be a finite 3x3 matrix, got {m.tolist()}", scene=scene, path=path)
    if np.max(np.abs(m[2] - [0.0, 0.0, 1.0])) > 1e-9 or abs(m[1, 0]) > 1e-9 or m[0, 0] <= 0 or m[1, 1] <= 0:
        raise BadInputError(
            f"K is not an upper-triangular pinhole matrix with positive focal lengths: {m.tolist()}",
            scene=scene,
            path=path,
            fix="check the calibration file",
        )
    return tuple(tuple(float(x) for x in row) for row in m)


def present_scenes(scenes: Sequence[str], marker: Callable[[str], Path], *, dataset: str, root: Path) -> list[str]:
    """The protocol ``scenes`` whose ``marker(scene)`` folder exists under ``root`` (missing ones logged)."""
    present = [s for s in scenes if marker(s).is_dir()]
    missing = sorted(set(scenes) - set(present))
    if missing:
        logger.warning("%s root %s lacks scenes %s", dataset, root, missing)
    return present


def gt_geometry(path: Path, root: Path, *, kind: Literal["mesh", "points"], eval_preset: str, scene: str) -> SceneGT:
    """The scene GT with its geometry file, or without one (logged: no reconstruction metrics)."""
    if not path.is_file():
        logger.warning("scene %s: GT %s %s is missing; reconstruction metrics unavailable", scene, kind, path)
        return SceneGT(eval_preset=eval_preset)
    return SceneGT(geometry_path=relpath(path, root), geometry_kind=kind, eval_preset=eval_preset)


def build_manifest(
    *,
    scene_id: str,
    root: str | Path,
    dataset: str,
    candidates: Sequence[ViewCandidate],
    scene_gt: SceneGT | None = None,
    provenance: dict[str, Any] | None = None,
    max_frames: int | None = DA3_MAX_FRAMES,
    seed: int = DA3_SEED,
    check_images: ImageCheck = "decode",
    source: str | Path | None = None,
) -> SceneManifest:
    """Sample (DA3 recipe), validate the selected images and assemble the manifest.

    ``candidates`` must be in the dataset's frame order. The manifest's first view is the
    reference view (the first frame of the sorted selection). ``source`` names the scene's
    directory or calibration file in the error raised for fewer than two usable views.
    """
    if check_images not in ("decode", "header"):
        raise ConfigError(f"check_images must be 'decode' or 'header', got {check_images!r}")
    scene_id = sanitize_scene_id(scene_id)
    root_p = Path(root).resolve()
    n = len(candidates)
    if n < MIN_VIEWS:
        raise BadInputError(
            f"scene has {n} usable view(s); at least {MIN_VIEWS} with images (and GT, for datasets with GT) are needed",
            scene=scene_id,
            path=source if source is not None else root_p,
            fix="check that image and pose files exist and match; see the log for skipped frames",
        )
    indices = da3_sample_indices(n, max_frames, seed)
    if len(indices) < n:
        logger.info("scene %s: sampled %d of %d frames (DA3 recipe, seed %d)", scene_id, len(indices), n, seed)
    probe = validate_image if check_images == "decode" else image_size
    views = []
    for i in indices:
        c = candidates[i]
        width, height = probe(c.image_path, scene=scene_id)
        if c.expected_size is not None and (width, height) != tuple(c.expected_size):
            where = f" ({c.calib_path})" if c.calib_path is not None else ""
            raise BadInputError(
                f"image is {width}x{height} but its calibration{where} is for "
                f"{c.expected_size[0]}x{c.expected_size[1]}",
                scene=scene_id,
                path=c.image_path,
                fix="use the original, unresized images that the calibration belongs to",
            )
        views.append(
            ViewRecord(name=c.name, image_path=relpath(c.image_path, root_p), width=width, height=height, gt=c.gt)
        )
    prov: dict[str, Any] = dict(provenance or {})
    prov.update(
        {
            "num_frames_total": n,
            "frame_indices": list(indices),
            "sampling": {"recipe": "da3", "max_frames": max_frames, "seed": seed},
            "reference_view": views[0].name,
            "image_check": check_images,
        }
    )
    return SceneManifest(
        scene_id=scene_id, root=str(root_p), views=tuple(views), gt=scene_gt, dataset=dataset, provenance=prov
    )
