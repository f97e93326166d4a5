"""Readers and writers of what each stage stores, one module per stage (named after it), with the
record types they return. Stages write through them and read their upstreams' outputs through
them; the report, the CLI, the demo and the benchmarks read through them too, so nothing outside a
stage's own module needs that module to use its output. Paths come from
:class:`~selfgeom.pipeline.layout.RunLayout`; table and Zarr schemas from :mod:`selfgeom.schemas.artifacts`.
"""
