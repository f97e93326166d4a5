"""Loaders for the DA3 benchmark layouts (``depth-anything-3==0.1.1``), exactly as the protocol reads them.

Scene lists, frame order, GT depth formats, masks and scales, GT geometry and evaluation preset
per dataset are documented in each module. Common to all:

- Scene ids are ``<dataset>-<scene>`` (``7scenes-office`` vs ``eth3d-office``), sanitised.
- The manifest root is the dataset root, view paths are relative to it.
- Frames go through the DA3 sampling (at most 100, ``random.seed(42)`` recipe); the first view
  is the reference view.
- ``provenance["da3_principal_point_offset_px"]``: the official code's ``K`` equals ours with this
  offset added to ``cx, cy`` (0.5 for ETH3D, whose COLMAP-convention calibration DA3 uses
  unconverted; 0 elsewhere).
"""

from __future__ import annotations

from selfgeom.datasets.da3 import eth3d, hiroom, scannetpp, sevenscenes
from selfgeom.datasets.da3.eth3d import load_eth3d
from selfgeom.datasets.da3.hiroom import load_hiroom
from selfgeom.datasets.da3.scannetpp import load_scannetpp
from selfgeom.datasets.da3.sevenscenes import load_sevenscenes

__all__ = [
    "DA3_DEFAULT_ROOTS",
    "DA3_EVAL_PRESETS",
    "ETH3D_FILTER_KEYS",
    "ETH3D_SCENES",
    "SCANNETPP_SCENES",
    "SEVENSCENES_SCENES",
    "load_eth3d",
    "load_hiroom",
    "load_scannetpp",
    "load_sevenscenes",
]

DA3_DEFAULT_ROOTS = {
    "7scenes": "workspace/benchmark_dataset/7scenes",
    "eth3d": "workspace/benchmark_dataset/eth3d",
    "scannetpp": "workspace/benchmark_dataset/scannetpp",
    "hiroom": "workspace/benchmark_dataset/hiroom",
}
"""DA3's roots, relative to the working directory (HiRoom: the directory holding ``data/``,
``fused_pcd/`` and the scene list)."""

DA3_EVAL_PRESETS = {
    "7scenes": sevenscenes.EVAL_PRESET,
    "eth3d": eth3d.EVAL_PRESET,
    "scannetpp": scannetpp.EVAL_PRESET,
    "hiroom": hiroom.EVAL_PRESET,
}

SEVENSCENES_SCENES = sevenscenes.SCENES
ETH3D_SCENES = eth3d.SCENES
ETH3D_FILTER_KEYS = eth3d.FILTER_KEYS
SCANNETPP_SCENES = scannetpp.SCENES
