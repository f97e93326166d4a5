"""The main command: environment report, geometry self-check, then the demo on the embedded scene.

The demo runs the cached stages ingest → baseline (sg-tiny) → match → evaluate on the shipped
synthetic scene (exact GT) and prints the DA3-protocol metrics. A second run finds every stage's
key unchanged and skips it. This module is the CLI-facing layer and prints with ``rich``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from selfgeom.matching.base import MatcherConfig
from selfgeom.schemas.config import StageConfig
from selfgeom.stages.baseline import BaselineConfig
from selfgeom.stages.evaluate import EvaluateConfig
from selfgeom.stages.ingest import IngestConfig

__all__ = ["DemoConfig", "EnvConfig", "SelfCheckConfig", "run_demo", "run_demo_stages", "run_env", "run_selfcheck_command"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EnvConfig(StageConfig):
    """No options: the report describes the machine."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SelfCheckConfig(StageConfig):
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of the random two-view set-up"})


@dataclasses.dataclass(frozen=True, kw_only=True)
class DemoConfig(StageConfig):
    work_dir: str = dataclasses.field(default="runs/demo", metadata={"help": "where the demo writes its artifacts"})
    scene_dir: str | None = dataclasses.field(
        default=None, metadata={"help": "a synthetic scene folder (default: the shipped sample scene)"}
    )
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of the self-check"})
    ingest: IngestConfig = dataclasses.field(default_factory=IngestConfig)
    baseline: BaselineConfig = dataclasses.field(default_factory=BaselineConfig)
    matcher: MatcherConfig = dataclasses.field(default_factory=MatcherConfig)
    evaluate: EvaluateConfig = dataclasses.field(default_factory=EvaluateConfig)


def _print_env(console: Console) -> None:
    from selfgeom.envreport import collect_env

    table = Table(title="selfgeom environment", show_header=False)
    for key, value in collect_env().rows():
        table.add_row(key, value)
    console.print(table)


def _print_selfcheck(console: Console, seed: int) -> bool:
    from selfgeom.selfcheck import run_selfcheck

    results = run_selfcheck(seed=seed)
    table = Table(title="geometry self-check")
    for col in ("check", "max error", "tolerance", "result"):
        table.add_column(col)
    for r in results:
        table.add_row(r.name, f"{r.max_error:.3g} {r.unit}", f"{r.tolerance:.1g}", "[green]ok" if r.passed else "[red]FAIL")
    console.print(table)
    return all(r.passed for r in results)


def run_demo_stages(config: DemoConfig) -> tuple[str, list[tuple[str, bool, float]]]:
    """Run the demo's stages; returns the scene id and (stage, skipped, seconds) per stage."""
    from selfgeom.datasets.registry import load_synthetic
    from selfgeom.pipeline.layout import RunLayout
    from selfgeom.resources import sample_scene_dir
    from selfgeom.stages.baseline import run_baseline
    from selfgeom.stages.evaluate import evaluate
    from selfgeom.stages.ingest import ingest
    from selfgeom.stages.match import match

    manifest = load_synthetic(Path(config.scene_dir) if config.scene_dir else sample_scene_dir())
    layout = RunLayout(Path(config.work_dir))
    scene = manifest.scene_id
    log: list[tuple[str, bool, float]] = []
    steps = (
        ("ingest", lambda: ingest(config.ingest, layout, manifest)),
        ("baseline", lambda: run_baseline(config.baseline, layout, scene)),
        ("match", lambda: match(config.matcher, layout, scene)),
        ("evaluate", lambda: evaluate(config.evaluate, layout, scene)),
    )
    for name, step in steps:
        t0 = time.monotonic()
        result = step()
        log.append((name, result.skipped, time.monotonic() - t0))
    return scene, log


def run_env(config: EnvConfig) -> int:
    _print_env(Console())
    return 0


def run_selfcheck_command(config: SelfCheckConfig) -> int:
    return 0 if _print_selfcheck(Console(), config.seed) else 1


def run_demo(config: DemoConfig) -> int:
    from selfgeom.eval.tables import print_summary
    from selfgeom.pipeline.layout import RunLayout
    from selfgeom.stages.evaluate import read_scene_metrics
    from selfgeom.stages.match import read_matches

    console = Console()
    _print_env(console)
    if not _print_selfcheck(console, config.seed):
        return 1
    scene, log = run_demo_stages(config)
    table = Table(title=f"stages of scene {scene} (work dir {config.work_dir})")
    for col in ("stage", "state", "seconds"):
        table.add_column(col)
    for name, skipped, seconds in log:
        table.add_row(name, "cached (key unchanged)" if skipped else "computed", f"{seconds:.2f}")
    console.print(table)
    layout = RunLayout(Path(config.work_dir))
    summary = read_matches(layout, scene).summary()
    console.print(
        f"matches: {summary['num_matches']} over {summary['num_usable_pairs']} of {summary['num_pairs']} pairs "
        f"({config.matcher.backend})"
    )
    rows, notes = read_scene_metrics(layout, scene)
    print_summary(rows, console, notes=notes)
    return 0
