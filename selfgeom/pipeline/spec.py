"""A stage's one declaration (:class:`StageSpec`): each stage module sets ``SPEC`` beside its function.

A spec names the stage, the :class:`~selfgeom.pipeline.config.RunConfig` field and type of its
config, its function, the stages whose outputs it reads, and what it writes. The registry
(:mod:`selfgeom.pipeline.stages`) collects the specs; the runners plan and block from ``upstream``,
and the stage keys on :meth:`StageSpec.upstream_keys` of the same declaration.
``ingest`` takes the scene manifest, every other stage takes ``(config, layout, scene_id)``.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Collection, Iterable
from typing import Any

from selfgeom.errors import ConfigError
from selfgeom.pipeline.layout import RunLayout, StageName, check_stage
from selfgeom.pipeline.store import StageResult, upstream_key
from selfgeom.schemas.config import StageConfig

__all__ = ["StageSpec"]


@dataclasses.dataclass(frozen=True)
class StageSpec:
    """One stage. ``upstream``: stages it reads (a failed or missing one blocks it);
    ``optional_upstream``: read when present (``evaluate`` scores the adapted, exported and COLMAP
    predictions only when those stages succeeded; ``predict``'s reference guard reads the COLMAP
    reference); ``narrow`` restricts a config to the optional upstreams that are usable
    (:func:`selfgeom.pipeline.stages.narrow_config`)."""

    name: StageName
    config_field: str
    """Field of :class:`~selfgeom.pipeline.config.RunConfig` that holds this stage's config."""
    function: Callable[..., StageResult]
    config_type: type[StageConfig]
    upstream: tuple[StageName, ...] = ()
    optional_upstream: tuple[StageName, ...] = ()
    narrow: Callable[[Any, Collection[str]], Any] | None = None
    """``(config, usable stage names) -> config`` reading only usable optional upstreams."""
    source_field: str | None = None
    """Config field naming one more upstream stage (export's ``source``: ``predict`` or ``baseline``)."""
    takes_manifest: bool = False
    outputs: tuple[str, ...] = ()
    """What a successful run writes in the stage directory besides its marker (files or folders)."""
    long: bool = False
    """Minutes rather than seconds on a CPU (progress displays say so)."""

    @property
    def module(self) -> str:
        """The stage's module (it holds ``CODE_VERSION``)."""
        return self.function.__module__

    @property
    def run(self) -> Callable[..., StageResult]:
        """The stage function as its module holds it now (a patched module attribute is what runs)."""
        function: Callable[..., StageResult] = getattr(importlib.import_module(self.module), self.function.__name__)
        return function

    def upstream_for(self, config: StageConfig | None) -> tuple[StageName, ...]:
        """``upstream`` plus the stage the config's ``source_field`` names (``None``: the default config)."""
        if self.source_field is None:
            return self.upstream
        if config is None:
            config = self.config_type()
        extra = check_stage(getattr(config, self.source_field))
        return self.upstream if extra in self.upstream else (*self.upstream, extra)

    def upstream_keys(
        self, layout: RunLayout, scene: str, config: StageConfig | None = None, *, stages: Iterable[str] | None = None
    ) -> list[str]:
        """The keys of :meth:`upstream_for` ``(config)``, or of ``stages`` (each a declared upstream,
        hard or optional); :class:`~selfgeom.errors.MissingUpstreamError` at the first one without output."""
        names: tuple[Any, ...] = self.upstream_for(config) if stages is None else tuple(stages)
        undeclared = [s for s in names if s not in (*self.upstream_for(config), *self.optional_upstream)]
        if undeclared:
            raise ConfigError(f"stage {self.name!r} reads {undeclared}, which its spec does not declare")
        return [upstream_key(layout, scene, s) for s in names]
