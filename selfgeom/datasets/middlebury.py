"""Middlebury multi-view stereo (Seitz et al. 2006): images + one ``<name>_par.txt``.

``*_par.txt``: first line the number of views, then per view
``imgname k11..k33 r11..r33 t1 t2 t3`` with projection ``K [R | t]``, i.e. ``R, t`` are
``cam_from_world`` (OpenCV axes, image origin top-left), world units metres. ``K`` is used as
given. View order is the file's order. ``*_ang.txt`` (gantry angles) is not needed.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from selfgeom.datasets._scene import SamplingOptions, ViewCandidate, build_manifest, cam_from_world_tuple, check_K
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = ["MiddleburyView", "find_par_file", "load_middlebury", "read_par_file"]

logger = logging.getLogger(__name__)

MiddleburyView = tuple[str, np.ndarray, np.ndarray]
"""``(image name, K (3, 3), cam_from_world (4, 4))``."""


def find_par_file(scene_dir: str | Path, *, scene: str | None = None) -> Path:
    """The single ``*_par.txt`` in ``scene_dir``."""
    d = Path(scene_dir)
    found = sorted(d.glob("*_par.txt"))
    if not found:
        raise BadInputError("no *_par.txt calibration file", scene=scene, path=d, fix="point at a Middlebury scene")
    if len(found) > 1:
        raise BadInputError(
            f"several calibration files {[p.name for p in found]}", scene=scene, path=d, fix="pass par_file"
        )
    return found[0]


def read_par_file(path: str | Path, *, scene: str | None = None) -> list[MiddleburyView]:
    """Parse a ``*_par.txt``; the declared view count must match the number of view lines."""
    p = Path(path)
    try:
        lines = [ln.split() for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"cannot read calibration file: {exc}", scene=scene, path=p) from exc
    if not lines:
        raise BadInputError("empty calibration file", scene=scene, path=p)
    try:
        declared = int(lines[0][0])
    except ValueError as exc:
        raise BadInputError("first line must be the number of views", scene=scene, path=p) from exc
    rows = lines[1:]
    if declared != len(rows):
        raise BadInputError(
            f"header declares {declared} views but the file lists {len(rows)}",
            scene=scene,
            path=p,
            fix="repair the view count or restore the missing lines",
        )
    out = []
    for n, row in enumerate(rows, start=2):
        if len(row) != 22:
            raise BadInputError(
                f"line {n} has {len(row)} fields, expected 22 (name + 9 K + 9 R + 3 t)", scene=scene, path=p
            )
        try:
            vals = np.array([float(x) for x in row[1:]])
        except ValueError as exc:
            raise BadInputError(f"line {n}: non-numeric value ({exc})", scene=scene, path=p) from exc
        K = check_K(vals[:9].reshape(3, 3), scene=scene, path=p)
        T = np.eye(4)
        T[:3, :3] = vals[9:18].reshape(3, 3)
        T[:3, 3] = vals[18:21]
        cam_from_world_tuple(T, scene=scene, path=p, what=f"pose of {row[0]}")
        out.append((row[0], np.asarray(K), T))
    return out


def load_middlebury(
    scene_dir: str | Path,
    *,
    par_file: str | Path | None = None,
    scene_id: str | None = None,
    **sampling: Unpack[SamplingOptions],
) -> SceneManifest:
    """Scene of a Middlebury directory (images next to the ``*_par.txt``); every listed image must exist."""
    root = Path(scene_dir).resolve()
    sid = scene_id or root.name
    par = root / par_file if par_file is not None else find_par_file(root, scene=sid)
    entries = read_par_file(par, scene=sid)
    candidates = []
    for name, K, T in entries:
        img = par.parent / name
        if not img.is_file():
            raise BadInputError(
                f"image {name} listed in {par.name} is missing", scene=sid, path=img, fix="restore the image"
            )
        gt = ViewGT(K=tuple(map(tuple, K)), cam_from_world=cam_from_world_tuple(T, scene=sid, path=par))
        candidates.append(ViewCandidate(name=name, image_path=img, gt=gt, calib_path=par))
    return build_manifest(
        scene_id=sid,
        root=root,
        dataset="middlebury",
        candidates=candidates,
        provenance={"loader": "middlebury", "par_file": str(par)},
        **sampling,
        source=par,
    )
