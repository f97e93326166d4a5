"""selfgeom.pipeline: where artifacts live, how stages write them, and how scenes are run.

- :mod:`selfgeom.pipeline.layout`: ``RunLayout``, the only source of artifact paths.
- :mod:`selfgeom.pipeline.store`: content keys and atomic / resumable stage outputs.
- :mod:`selfgeom.pipeline.lock`: the per-scene lock.
- :mod:`selfgeom.pipeline.spec`: ``StageSpec``, the declaration each stage module makes once (``SPEC``).
- :mod:`selfgeom.pipeline.stages`: the stage registry (the specs in dependency order), planning, calls.
- :mod:`selfgeom.pipeline.config`: ``RunConfig``, every stage's config plus the engine settings.
- :mod:`selfgeom.pipeline.scene`: the plain runner (one scene, a batch) and its run records.
- :mod:`selfgeom.pipeline.status`: per scene, per stage: done / failed (why) / pending.
- :mod:`selfgeom.pipeline.flows`: Prefect scene and batch flows over the same stage calls.
- :mod:`selfgeom.pipeline.dask`: Dask task runners (local cluster or a scheduler address, GPU pinning).
- :mod:`selfgeom.pipeline.deploy`: the cron deployment of the batch flow.
"""
