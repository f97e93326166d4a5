"""The stage registry: every pipeline stage by name, with its config type, function and upstreams.

A :class:`StageSpec` says how the runners call a stage: ``ingest`` takes the scene manifest, every
other stage takes ``(config, layout, scene_id)``. ``upstream`` are the stages whose outputs a
stage reads (a failed or missing upstream blocks it); ``optional_upstream`` are read when
present (``evaluate`` scores the adapted, exported and COLMAP predictions only when those stages
succeeded; its config is narrowed to what is there, see :func:`narrow_config`).

The stage modules are imported when a spec is first resolved, not when this module is imported.
"""

from __future__ import annotations

import dataclasses
import gc
import importlib
from collections.abc import Callable, Collection, Iterable, Mapping
from typing import Any

from selfgeom.errors import ConfigError
from selfgeom.pipeline.layout import STAGES, RunLayout, StageName, check_stage
from selfgeom.pipeline.memory import peak_memory
from selfgeom.pipeline.store import StageResult
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest

__all__ = ["STAGE_ORDER", "StageSpec", "call_stage", "get_spec", "narrow_config", "plan_stages", "specs"]


@dataclasses.dataclass(frozen=True)
class StageSpec:
    """One stage: ``run`` is ``"module:function"``, ``config_type`` is ``"module:Class"``."""

    name: StageName
    config_field: str
    """Field of :class:`~selfgeom.pipeline.config.RunConfig` that holds this stage's config."""
    run_ref: str
    config_ref: str
    upstream: tuple[StageName, ...] = ()
    optional_upstream: tuple[StageName, ...] = ()
    source_field: str | None = None
    """Config field naming one more upstream stage (export's ``source``: ``predict`` or ``baseline``)."""
    takes_manifest: bool = False
    long: bool = False
    """Minutes rather than seconds on a CPU (progress displays say so)."""

    @property
    def run(self) -> Callable[..., StageResult]:
        return _resolve(self.run_ref)

    @property
    def config_type(self) -> type[StageConfig]:
        return _resolve(self.config_ref)

    def upstream_for(self, config: StageConfig | None) -> tuple[StageName, ...]:
        """``upstream`` plus the stage the config's ``source_field`` names (``None``: the default config)."""
        if self.source_field is None:
            return self.upstream
        if config is None:
            config = self.config_type()
        extra = check_stage(getattr(config, self.source_field))
        return self.upstream if extra in self.upstream else (*self.upstream, extra)


def _resolve(ref: str) -> Any:
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


_S = "selfgeom.stages."
_SPECS: tuple[StageSpec, ...] = (
    StageSpec("ingest", "ingest", _S + "ingest:ingest", _S + "ingest:IngestConfig", takes_manifest=True),
    StageSpec("baseline", "baseline", _S + "baseline:run_baseline", _S + "baseline:BaselineConfig", ("ingest",)),
    StageSpec("match", "matcher", _S + "match:match", "selfgeom.matching.base:MatcherConfig", ("ingest",)),
    StageSpec("filter", "filter", _S + "filter:run_filter", _S + "filter:FilterStageConfig", ("match", "baseline")),
    StageSpec(
        "select_views",
        "select_views",
        _S + "select_views:run_select_views",
        _S + "select_views:SelectViewsConfig",
        ("baseline",),
    ),
    StageSpec(
        "adapt",
        "adapt",
        _S + "adapt:run_adapt",
        _S + "adapt:AdaptConfig",
        ("ingest", "baseline", "filter", "select_views"),
        long=True,
    ),
    StageSpec(
        "predict", "predict", _S + "predict:run_predict", _S + "predict:PredictConfig", ("adapt", "baseline", "filter")
    ),
    StageSpec(
        "export",
        "export",
        _S + "export:run_export",
        _S + "export:ExportConfig",
        ("ingest", "match", "filter"),
        source_field="source",
    ),
    StageSpec(
        "colmap_reference",
        "colmap_reference",
        _S + "colmap_reference:run_colmap_reference",
        _S + "colmap_reference:ColmapReferenceConfig",
        ("ingest",),
        long=True,
    ),
    StageSpec(
        "evaluate",
        "evaluate",
        _S + "evaluate:evaluate",
        _S + "evaluate:EvaluateConfig",
        ("ingest", "baseline"),
        optional_upstream=("predict", "export", "colmap_reference"),
    ),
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
    """``config`` restricted to the optional upstreams that are ``usable`` (done in this run or current).

    Only ``evaluate`` has optional upstreams: its ``sources`` (prediction sets to score) drop
    ``predict`` / ``export`` / ``colmap_reference`` when those stages failed or were not run.
    """
    if not spec.optional_upstream:
        return config
    sources = getattr(config, "sources", None)
    if sources is None:
        raise ConfigError(f"stage {spec.name!r} has optional upstreams but its config has no 'sources'")
    kept = tuple(s for s in sources if s not in spec.optional_upstream or s in usable)
    if not kept:
        raise ConfigError(f"stage {spec.name!r}: none of the sources {list(sources)} is available")
    return config if kept == tuple(sources) else config.replace(sources=kept)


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
