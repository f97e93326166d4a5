"""Optional heavy dependencies of the evaluation tests. Missing ones FAIL the test (never skip):
CI must install them (see the messages)."""

from __future__ import annotations

import importlib
import sys
import types
from types import ModuleType

import pytest

OPEN3D_INSTALL = "pip install open3d==0.19.0  (Debian: apt-get install -y libusb-1.0-0)"
DA3_INSTALL = (
    "pip install --no-deps depth-anything-3==0.1.1 evo==1.38.1 && pip install einops addict  (plus open3d, see above)"
)


def require_open3d() -> ModuleType:
    try:
        o3d = importlib.import_module("open3d")
    except ImportError as exc:
        pytest.fail(f"open3d is required for the reconstruction tests ({exc}); install: {OPEN3D_INSTALL}")
    if getattr(o3d, "SELFGEOM_TEST_STUB", False):
        pytest.fail(f"open3d is not installed (only the pose cross-check stub is); install: {OPEN3D_INSTALL}")
    return o3d


def _stub_open3d() -> None:
    """Enough of ``open3d`` for ``depth_anything_3.bench.utils`` to import (its signatures name
    Open3D types); only used when the real package is missing, for the pose cross-check."""
    o3d = types.ModuleType("open3d")
    o3d.SELFGEOM_TEST_STUB = True
    o3d.geometry = types.SimpleNamespace(
        PointCloud=type("PointCloud", (), {}), TriangleMesh=type("TriangleMesh", (), {})
    )
    o3d.pipelines = types.SimpleNamespace(
        integration=types.SimpleNamespace(ScalableTSDFVolume=type("ScalableTSDFVolume", (), {}))
    )
    sys.modules["open3d"] = o3d


def require_da3() -> tuple[ModuleType, ModuleType]:
    """``(depth_anything_3.bench.utils, depth_anything_3.utils.pose_align)``."""
    try:
        importlib.import_module("open3d")
    except ImportError:
        _stub_open3d()
    try:
        bench_utils = importlib.import_module("depth_anything_3.bench.utils")
        pose_align = importlib.import_module("depth_anything_3.utils.pose_align")
    except ImportError as exc:
        pytest.fail(f"the DA3 cross-check needs depth-anything-3==0.1.1 ({exc}); install: {DA3_INSTALL}")
    return bench_utils, pose_align
