"""The stage registry: every pipeline stage's :class:`~selfgeom.pipeline.spec.StageSpec`, in dependency order.

Each stage declares itself once, in its module (``SPEC``, :mod:`selfgeom.pipeline.spec`); this
module collects the specs, plans runs from their upstreams and calls the stages.
"""

from __future__ import annotations

import dataclasses
import gc
from collections.abc import Collection, Iterable, Mapping

from selfgeom.errors import ConfigError
from selfgeom.pipeline.layout import STAGES, RunLayout, StageName, check_stage
from selfgeom.pipeline.memory import peak_memory
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest
from selfgeom.stages import (
    adapt,
    baseline,
    colmap_reference,
    evaluate,
    export,
    ingest,
    match,
    predict,
    select_views,
)
from selfgeom.stages import filter as filter_stage

__all__ = ["STAGE_ORDER", "call_stage", "get_spec", "narrow_config", "plan_stages", "specs"]

_SPECS: tuple[StageSpec, ...] = (
    ingest.SPEC,
    baseline.SPEC,
    match.SPEC,
    filter_stage.SPEC,
    select_views.SPEC,
    adapt.SPEC,
    colmap_reference.SPEC,
    predict.SPEC,
    export.SPEC,
    evaluate.SPEC,
)
_BY_NAME = {s.name: s for s in _SPECS}
STAGE_ORDER: tuple[StageName, ...] = tuple(s.name for s in _SPECS)
"""Stages in an order where every stage comes after its upstreams (hard and optional)."""

if set(STAGE_ORDER) != set(STAGES):  # pragma: no cover - guards edits to layout.STAGES
    raise ImportError(f"stage registry {STAGE_ORDER} does not cover layout.STAGES {STAGES}")


def specs() -> tuple[StageSpec, ...]:
    """Every stage spec, in :data:`STAGE_ORDER`."""
    return _SPECS


def get_spec(stage: str) -> StageSpec:
    return _BY_NAME[check_stage(stage)]


def plan_stages(
    requested: Iterable[str],
    configs: Mapping[str, StageConfig] | None = None,
    *,
    with_upstream: bool = True,
) -> list[StageSpec]:
    """The specs to run for ``requested`` stages, in dependency order.

    ``with_upstream`` adds every stage the requested ones (transitively) read, under ``configs``
    (stage name -> its config, for config-dependent upstreams); those are skipped cheaply when
    their outputs are current. Optional upstreams are not added.
    """
    configs = configs or {}
    wanted = {check_stage(s) for s in requested}
    if with_upstream:
        stack = list(wanted)
        while stack:
            name = stack.pop()
            for up in _BY_NAME[name].upstream_for(configs.get(name)):
                if up not in wanted:
                    wanted.add(up)
                    stack.append(up)
    return [s for s in _SPECS if s.name in wanted]


def narrow_config(spec: StageSpec, config: StageConfig, usable: Collection[str]) -> StageConfig:
    """``config`` restricted to the optional upstreams that are ``usable`` (done in this run or current),
    by the spec's ``narrow`` (``evaluate`` drops unavailable ``sources``; ``predict`` guards on the
    held-out residuals without a COLMAP reference)."""
    if not spec.optional_upstream or spec.narrow is None:
        return config
    narrowed: StageConfig = spec.narrow(config, usable)
    return narrowed


def call_stage(
    spec: StageSpec, config: StageConfig, layout: RunLayout, scene: str, manifest: SceneManifest | None
) -> StageResult:
    """Run one stage (it skips itself when its key is current); the result carries its peak memory."""
    if spec.takes_manifest and manifest is None:
        raise ConfigError(f"stage {spec.name!r} needs the scene manifest")
    with peak_memory() as memory:
        result = spec.run(config, layout, manifest) if spec.takes_manifest else spec.run(config, layout, scene)
    if not result.skipped:
        gc.collect()  # what the stage left in reference cycles (a model) must not count as the next one's
    return dataclasses.replace(result, memory=dict(memory))
