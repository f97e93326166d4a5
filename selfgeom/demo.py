"""The main command: environment report, geometry self-check, then the whole pipeline on the embedded scene.

The demo runs every stage on the shipped synthetic scene (exact GT) with sg-tiny and ALIKED + LightGlue
matches (the packaged weights; SIFT with the reason logged where they are missing) at the ``demo``
preset's settings for small renders, on the CPU: ingest → baseline → match → filter →
select_views → adapt (Self-Geometry TTA) → predict (with the no-regression guard) → export
(COLMAP + PLY) → colmap_reference (SIFT SfM) → evaluate (baseline, adapted and COLMAP against
GT), then writes the HTML report and prints the paper-style table. A second run finds every
stage's key unchanged and skips it. This module is the CLI-facing layer and prints with ``rich``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from selfgeom.matching.base import MatcherConfig
from selfgeom.pipeline.config import (
    AdaptConfig,
    BaselineConfig,
    ColmapReferenceConfig,
    EvaluateConfig,
    ExportConfig,
    FilterStageConfig,
    IngestConfig,
    PredictConfig,
    RunConfig,
    SelectViewsConfig,
)
from selfgeom.pipeline.scene import SceneRunReport
from selfgeom.pipeline.stages import STAGE_ORDER
from selfgeom.schemas.config import StageConfig

__all__ = [
    "DemoConfig",
    "EnvConfig",
    "SelfCheckConfig",
    "run_demo",
    "run_demo_stages",
    "run_env",
    "run_selfcheck_command",
]

logger = logging.getLogger(__name__)

_DEMO = RunConfig.preset("demo")


@dataclasses.dataclass(frozen=True, kw_only=True)
class EnvConfig(StageConfig):
    """No options: the report describes the machine."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SelfCheckConfig(StageConfig):
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of the random two-view set-up"})


@dataclasses.dataclass(frozen=True, kw_only=True)
class DemoConfig(StageConfig):
    """The demo run: the ``demo`` preset of :class:`~selfgeom.pipeline.config.RunConfig` on one scene
    (each stage config defaults to that preset's)."""

    work_dir: str = dataclasses.field(default="runs/demo", metadata={"help": "where the demo writes its artifacts"})
    scene_dir: str | None = dataclasses.field(
        default=None, metadata={"help": "a synthetic scene folder (default: the shipped sample scene)"}
    )
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of the self-check"})
    stages: tuple[str, ...] = dataclasses.field(default=STAGE_ORDER, metadata={"help": "stages to run"})
    report: bool = dataclasses.field(default=True, metadata={"help": "write the scene's HTML report"})
    torch_threads: int | None = dataclasses.field(
        default=_DEMO.torch_threads,
        metadata={
            "help": "torch threads (1: as the benchmarks whose figures the demo reproduces; None: torch's default)"
        },
    )
    ingest: IngestConfig = dataclasses.field(default_factory=lambda: _DEMO.ingest)
    baseline: BaselineConfig = dataclasses.field(default_factory=lambda: _DEMO.baseline)
    matcher: MatcherConfig = dataclasses.field(default_factory=lambda: _DEMO.matcher)
    filter: FilterStageConfig = dataclasses.field(default_factory=lambda: _DEMO.filter)
    select_views: SelectViewsConfig = dataclasses.field(default_factory=lambda: _DEMO.select_views)
    adapt: AdaptConfig = dataclasses.field(default_factory=lambda: _DEMO.adapt)
    predict: PredictConfig = dataclasses.field(default_factory=lambda: _DEMO.predict)
    export: ExportConfig = dataclasses.field(default_factory=lambda: _DEMO.export)
    colmap_reference: ColmapReferenceConfig = dataclasses.field(default_factory=lambda: _DEMO.colmap_reference)
    evaluate: EvaluateConfig = dataclasses.field(default_factory=lambda: _DEMO.evaluate)

    def run_config(self) -> RunConfig:
        """The equivalent :class:`RunConfig` (no dataset: the demo passes its one manifest).

        ``adapt`` adapts the network ``baseline`` names (its model and weights)."""
        fields = {f.name for f in dataclasses.fields(RunConfig)}
        nested = {k: v for k, v in self.to_dict(shallow=True).items() if k in fields and k != "work_dir"}
        model = {"model": self.baseline.model, "weights": self.baseline.weights}
        return _DEMO.replace(work_dir=self.work_dir, **nested, **model)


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
        table.add_row(
            r.name, f"{r.max_error:.3g} {r.unit}", f"{r.tolerance:.1g}", "[green]ok" if r.passed else "[red]FAIL"
        )
    console.print(table)
    return all(r.passed for r in results)


def run_demo_stages(config: DemoConfig, *, observer: Any = None) -> tuple[str, SceneRunReport]:
    """Run the demo's stages on its scene; returns the scene id and the run report."""
    from selfgeom.datasets.registry import load_synthetic
    from selfgeom.pipeline.scene import run_scene
    from selfgeom.resources import sample_scene_dir

    manifest = load_synthetic(Path(config.scene_dir) if config.scene_dir else sample_scene_dir())
    run = config.run_config()
    report = run_scene(run, run.layout(), manifest, observer=observer)
    return manifest.scene_id, report


def run_env(config: EnvConfig) -> int:
    _print_env(Console())
    return 0


def run_selfcheck_command(config: SelfCheckConfig) -> int:
    return 0 if _print_selfcheck(Console(), config.seed) else 1


def _print_stages(console: Console, report: SceneRunReport, work_dir: str) -> None:
    table = Table(title=f"stages of scene {report.scene} (work dir {work_dir})")
    for col in ("stage", "state", "seconds"):
        table.add_column(col)
    state_text = {
        "done": "computed",
        "skipped": "cached (key unchanged)",
        "failed": "[red]FAILED",
        "blocked": "[yellow]blocked",
    }
    for name, rec in report.stages.items():
        table.add_row(name, state_text.get(rec.state, rec.state), "" if rec.seconds is None else f"{rec.seconds:.2f}")
    console.print(table)
    for rec in report.failed():
        console.print(f"[red]{rec.stage} failed[/red]: {rec.error_type}: {rec.message}")
    for rec in report.stages.values():
        if rec.state == "blocked":
            console.print(f"[yellow]{rec.stage} not run[/yellow]: it reads the failed {', '.join(rec.blocked_by)}")


def _guard_line(layout: Any, scene: str) -> str | None:
    path = layout.guard(scene)
    if not path.is_file():
        return None
    info = json.loads(path.read_text(encoding="utf-8"))
    verdict = "kept the adapted model" if info.get("accepted") else "kept the BASELINE (adapted rows = baseline)"
    return f"no-regression guard: {verdict}; {info.get('reason', '')}"


def run_demo(config: DemoConfig) -> int:
    from selfgeom.artifacts.evaluate import read_scene_metrics
    from selfgeom.cli.commands import stage_progress
    from selfgeom.eval.tables import print_summary

    console = Console()
    _print_env(console)
    if not _print_selfcheck(console, config.seed):
        return 1
    with stage_progress(console) as observe:
        scene, report = run_demo_stages(config, observer=observe)
    _print_stages(console, report, config.work_dir)
    layout = config.run_config().layout()
    if layout.marker(scene, "evaluate").is_file() and report.stages.get("evaluate", None) is not None:
        rows, notes = read_scene_metrics(layout, scene)
        points = config.evaluate.num_sample_points
        if points is not None:
            notes = [*notes, f"F1 uses {points:,} sampled surface points (protocol: 1,000,000) to keep the demo fast"]
        guard = _guard_line(layout, scene)
        print_summary(rows, console, baseline_method="baseline", notes=[*notes, *([guard] if guard else [])])
    from selfgeom.artifacts.export import EXPORT_FILES, model_dir

    outputs = [
        ("COLMAP model (pycolmap.Reconstruction opens it)", model_dir(layout, scene)),
        ("fused point cloud", layout.export_dir(scene) / EXPORT_FILES["ply"]),
        ("LoRA", layout.lora_dir(scene)),
    ]
    if config.report and "evaluate" in report.stages:
        from selfgeom.report import build_scene_report

        outputs.append(("HTML report", build_scene_report(layout, scene)))
    for label, path in outputs:
        if Path(path).exists():
            console.print(f"{label}: {path}")
    return 0 if report.ok else 1
