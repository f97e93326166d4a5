"""The stage graph as the stages declare it (``SPEC`` in each stage module): acyclic, complete, and
the one list a stage keys on."""

from __future__ import annotations

import dataclasses
import graphlib
import importlib
import typing

import pytest

from selfgeom.errors import ConfigError, MissingUpstreamError
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.layout import STAGES, PredictionStage, RunLayout
from selfgeom.pipeline.stages import STAGE_ORDER, specs


def _edges() -> dict[str, set[str]]:
    """Each stage -> every stage it may read: hard, optional and any its source field may name."""
    graph = {}
    for spec in specs():
        ups = {*spec.upstream, *spec.optional_upstream}
        if spec.source_field is not None:
            ups |= set(typing.get_args(PredictionStage))
        graph[spec.name] = ups
    return graph


def test_the_stage_graph_is_acyclic_and_the_order_topological() -> None:
    order = tuple(graphlib.TopologicalSorter(_edges()).static_order())  # raises CycleError on a cycle
    assert set(order) == set(STAGES) == set(STAGE_ORDER)
    for name, ups in _edges().items():
        assert ups <= set(STAGE_ORDER[: STAGE_ORDER.index(name)]), name


def test_each_stage_declares_itself_once_in_its_module() -> None:
    cfg = RunConfig()
    assert len({s.name for s in specs()}) == len({s.module for s in specs()}) == len(specs()) == len(STAGES)
    for spec in specs():
        module = importlib.import_module(spec.module)
        assert module.SPEC is spec
        assert spec.run is getattr(module, spec.function.__name__)
        assert isinstance(cfg.stage_config(spec.name), spec.config_type)
        assert isinstance(getattr(cfg, spec.config_field), spec.config_type)
        assert spec.outputs, f"{spec.name} declares no outputs"  # tests/test_demo.py checks they are what it writes


def test_upstream_keys_follow_the_declaration(tmp_path) -> None:
    layout = RunLayout(tmp_path)
    by_name = {s.name: s for s in specs()}
    with pytest.raises(MissingUpstreamError) as missing:
        by_name["filter"].upstream_keys(layout, "a")
    assert missing.value.stage == "match"  # the first declared upstream
    export = by_name["export"]
    assert export.upstream_for(RunConfig().export.replace(source="baseline"))[-1] == "baseline"
    with pytest.raises(ConfigError, match="does not declare"):
        by_name["evaluate"].upstream_keys(layout, "a", stages=["ingest", "adapt"])
    with pytest.raises(ConfigError, match="does not declare"):
        dataclasses.replace(by_name["predict"], upstream=("adapt",)).upstream_keys(layout, "a", stages=["filter"])
