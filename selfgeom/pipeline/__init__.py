"""selfgeom.pipeline: where artifacts live and how stages write them.

- :mod:`selfgeom.pipeline.layout`: ``RunLayout``, the only source of artifact paths.
- :mod:`selfgeom.pipeline.store`: content keys and atomic / resumable stage outputs.
- :mod:`selfgeom.pipeline.lock`: the per-scene lock.
"""
