"""selfgeom.schemas: what is configured and what is stored.

- :mod:`selfgeom.schemas.config`: ``StageConfig`` (frozen, strict, presets, canonical JSON key).
- :mod:`selfgeom.schemas.manifest`: ``SceneManifest`` and ``sanitize_scene_id``.
- :mod:`selfgeom.schemas.artifacts`: versioned Parquet table and Zarr view-array schemas with
  validating readers and atomic writers.

Submodules are imported on demand (``artifacts`` pulls in pyarrow and zarr).
"""
