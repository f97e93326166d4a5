"""Minimal binary PLY point clouds (x, y, z and optional nx, ny, nz as float32).

Written in ``binary_little_endian 1.0``, readable by Open3D, plyfile and MeshLab. The reader
accepts what this writer produces plus other vertex-only binary little-endian files with float or
double x/y/z(/nx/ny/nz) properties.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from selfgeom.errors import BadInputError

logger = logging.getLogger(__name__)

__all__ = ["read_ply_points", "write_ply_points"]

_TYPES = {
    "float": "<f4",
    "float32": "<f4",
    "double": "<f8",
    "float64": "<f8",
    "uchar": "u1",
    "uint8": "u1",
    "int": "<i4",
    "int32": "<i4",
    "uint": "<u4",
    "uint32": "<u4",
    "short": "<i2",
    "ushort": "<u2",
}


def write_ply_points(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Write ``points`` ``(M, 3)`` (and ``normals`` ``(M, 3)``) as float32 binary PLY."""
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise BadInputError(f"points must have shape (M, 3), got {pts.shape}", path=path)
    names = ["x", "y", "z"]
    cols = [pts]
    if normals is not None:
        nrm = np.ascontiguousarray(normals, dtype="<f4")
        if nrm.shape != pts.shape:
            raise BadInputError(f"normals {nrm.shape} do not match points {pts.shape}", path=path)
        names += ["nx", "ny", "nz"]
        cols.append(nrm)
    body = np.concatenate(cols, axis=1)
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment selfgeom synthetic ground truth",
        f"element vertex {pts.shape[0]}",
    ]
    header += [f"property float {n}" for n in names]
    header.append("end_header")
    Path(path).write_bytes(("\n".join(header) + "\n").encode("ascii") + body.tobytes())


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a vertex-only binary little-endian PLY: ``points`` ``(M, 3)`` and ``normals`` or ``None``."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise BadInputError(f"cannot read PLY: {exc}", path=path) from exc
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise BadInputError("not a PLY file (missing 'ply' magic or 'end_header')", path=path)
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise BadInputError("only binary_little_endian PLY is supported", path=path, fix="convert the file with Open3D")
    count, fields, element = 0, [], None
    for line in lines:
        parts = line.split()
        if parts[:1] == ["element"]:
            element = parts[1]
            if element == "vertex":
                count = int(parts[2])
            elif int(parts[2]) > 0:
                raise BadInputError(f"PLY element {element!r} is not supported (points only)", path=path)
        elif parts[:1] == ["property"] and element == "vertex":
            if parts[1] == "list" or parts[1] not in _TYPES:
                raise BadInputError(f"unsupported PLY property {line!r}", path=path)
            fields.append((parts[2], _TYPES[parts[1]]))
    dtype = np.dtype(fields)
    body = data[end + len(b"end_header\n") :]
    if len(body) < count * dtype.itemsize:
        raise BadInputError(f"PLY is truncated: {len(body)} bytes for {count} vertices of {dtype.itemsize}", path=path)
    rec = np.frombuffer(body, dtype=dtype, count=count)
    names = set(rec.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise BadInputError("PLY vertices lack x/y/z", path=path)
    points = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    normals = None
    if {"nx", "ny", "nz"} <= names:
        normals = np.stack([rec["nx"], rec["ny"], rec["nz"]], axis=1).astype(np.float64)
    return points, normals
