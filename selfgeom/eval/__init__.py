"""selfgeom.eval: the DA3 benchmark protocol (``../shared/docs/da3-benchmark-protocol.md``) and its extensions.

Modules (imported on demand; nothing heavy loads with the package):

- :mod:`selfgeom.eval.pose`: pairwise pose errors and AUC, bitwise as DA3's ``compute_pose``.
- :mod:`selfgeom.eval.recon`: depth preparation, Open3D TSDF fusion, seeded mesh sampling, voxel
  down-sampling, accuracy / completeness / F-score.
- :mod:`selfgeom.eval.depth`: AbsRel and δ<1.25 after the Sim(3) scale (plus a median-scaled variant).
- :mod:`selfgeom.eval.presets`: per-dataset constants (7scenes, eth3d, scannetpp, hiroom, synthetic).
- :mod:`selfgeom.eval.scene`: :func:`~selfgeom.eval.scene.evaluate_scene`, all metrics of one scene from arrays.
- :mod:`selfgeom.eval.tables`: Parquet metric tables and the paper-layout summary.

The Sim(3) alignment lives in :mod:`selfgeom.geometry.sim3`.
"""
