"""Procedural synthetic scenes with exact ground truth (the embedded demo data, sg-tiny's training set).

The most used names are re-exported here (importing this package imports torch; nothing else
happens at import):

- :mod:`.config`: :class:`SyntheticSceneConfig` (presets ``demo``, ``train``, ``eval-indoor``,
  ``eval-outdoor``).
- :mod:`.scene`: :func:`generate_scene`, :func:`write_scene`, :func:`load_or_generate`,
  :func:`generate_sample`, :func:`read_scene_manifest`.
- :mod:`.correspondences`: :func:`gt_correspondences`, :func:`reproject_to_view`.
- :mod:`.render`, :mod:`.primitives`, :mod:`.textures`, :mod:`.trajectories`, :mod:`.layout`,
  :mod:`.ply`: the renderer and its parts.
"""

from selfgeom.datasets.synthetic.config import GENERATOR_VERSION, SyntheticSceneConfig
from selfgeom.datasets.synthetic.correspondences import GTCorrespondences, gt_correspondences, reproject_to_view
from selfgeom.datasets.synthetic.scene import (
    SyntheticScene,
    generate_sample,
    generate_scene,
    load_or_generate,
    read_scene_manifest,
    write_scene,
)

__all__ = [
    "GENERATOR_VERSION",
    "GTCorrespondences",
    "SyntheticScene",
    "SyntheticSceneConfig",
    "generate_sample",
    "generate_scene",
    "gt_correspondences",
    "load_or_generate",
    "read_scene_manifest",
    "reproject_to_view",
    "write_scene",
]
