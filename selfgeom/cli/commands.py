"""The pipeline sub-commands of ``selfgeom``: run, status, export, eval, report, deploy.

Each is a config type (options are generated from it) and a function ``config -> exit code``:
0 success, 1 some scene or stage failed (the output says which and why). Output goes to the
terminal through ``rich``; library code underneath only logs.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from selfgeom.errors import ConfigError
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import BatchReport, Observer, SceneRunReport, StageEvent, run_batch, run_scene
from selfgeom.pipeline.stages import STAGE_ORDER
from selfgeom.pipeline.status import SceneStatus, work_dir_status
from selfgeom.pipeline.store import read_stage_warnings
from selfgeom.report import ReportConfig
from selfgeom.schemas.config import StageConfig
from selfgeom.stages.evaluate import EvaluateConfig
from selfgeom.stages.export import ExportConfig, model_dir

__all__ = [
    "EvalCommandConfig",
    "ExportCommandConfig",
    "ReportCommandConfig",
    "StatusConfig",
    "print_batch",
    "print_status",
    "run_deploy_command",
    "run_eval_command",
    "run_export_command",
    "run_pipeline_command",
    "run_report_command",
    "run_status_command",
]

logger = logging.getLogger(__name__)

_STYLE = {
    "done": "[green]done",
    "warned": "[yellow]done (warn)",
    "skipped": "[green]cached",
    "failed": "[bold red]FAILED",
    "blocked": "[yellow]blocked",
    "running": "[cyan]running",
    "interrupted": "[magenta]interrupted",
    "pending": "[dim]pending",
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class StatusConfig(StageConfig):
    work_dir: str = dataclasses.field(default="runs/selfgeom", metadata={"help": "run root to inspect"})
    format: Literal["table", "json"] = dataclasses.field(default="table", metadata={"help": "output format"})


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExportCommandConfig(StageConfig):
    work_dir: str = dataclasses.field(default="runs/selfgeom", metadata={"help": "run root"})
    scenes: tuple[str, ...] = dataclasses.field(default=(), metadata={"help": "scene ids (default: all ingested)"})
    export: ExportConfig = dataclasses.field(default_factory=ExportConfig)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalCommandConfig(StageConfig):
    work_dir: str = dataclasses.field(default="runs/selfgeom", metadata={"help": "run root"})
    scenes: tuple[str, ...] = dataclasses.field(default=(), metadata={"help": "scene ids (default: all ingested)"})
    evaluate: EvaluateConfig = dataclasses.field(default_factory=EvaluateConfig)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReportCommandConfig(StageConfig):
    work_dir: str = dataclasses.field(default="runs/selfgeom", metadata={"help": "run root"})
    scenes: tuple[str, ...] = dataclasses.field(default=(), metadata={"help": "scene ids (default: all)"})
    out_dir: str | None = dataclasses.field(
        default=None, metadata={"help": "batch report directory (default: <work_dir>/_report)"}
    )
    report: ReportConfig = dataclasses.field(default_factory=ReportConfig)


# ---- printing ---------------------------------------------------------------------------------


def _state_table(title: str, rows: Sequence[tuple[str, Mapping[str, str]]]) -> Table:
    table = Table(title=title)
    table.add_column("scene", style="bold")
    for stage in STAGE_ORDER:
        table.add_column(stage)
    for scene, states in rows:
        table.add_row(scene, *[_STYLE.get(states.get(s, ""), "[dim]-") for s in STAGE_ORDER])
    return table


def _print_failures(console: Console, failures: Sequence[tuple[str, str, str | None, str | None, str | None]]) -> None:
    for scene, stage, error_type, message, fix in failures:
        console.print(f"[red]{scene} / {stage}[/red]: {error_type}: {message}")
        if fix and fix not in (message or ""):
            console.print(f"    fix: {fix}")


def _print_warnings(console: Console, warned: Sequence[tuple[str, str, Sequence[str]]]) -> None:
    for scene, stage, warnings in warned:
        for warning in warnings:
            console.print(f"[yellow]{scene} / {stage}[/yellow]: warning: {warning}")


def print_status(console: Console, layout: RunLayout, statuses: Sequence[SceneStatus]) -> None:
    """The status table of a work directory, then every failure with its reason and every warning."""
    rows = [
        (s.scene, {k: "warned" if v.state == "done" and v.warnings else v.state for k, v in s.stages.items()})
        for s in statuses
    ]
    console.print(_state_table(f"status of {layout.root}", rows))
    _print_failures(
        console,
        [(s.scene, f.stage, f.error_type, f.message, f.fix) for s in statuses for f in s.failed],
    )
    _print_warnings(console, [(s.scene, w.stage, w.warnings) for s in statuses for w in s.warned])
    blocked = [(s.scene, b.stage, b.blocked_by) for s in statuses for b in s.stages.values() if b.state == "blocked"]
    for scene, stage, by in blocked:
        console.print(f"[yellow]{scene} / {stage}[/yellow]: blocked by failed {', '.join(by)}")


def print_batch(console: Console, config: RunConfig, report: BatchReport) -> None:
    """This run's per-stage outcome per scene, failures, and where the outputs are."""
    rows = [(s.scene, s.states()) for s in report.scenes]
    console.print(_state_table(f"run into {config.layout().root}", rows))
    _print_failures(
        console,
        [(s.scene, r.stage, r.error_type, r.message, r.fix) for s in report.scenes for r in s.failed()],
    )
    layout = config.layout()
    warned = [
        (s.scene, r.stage, read_stage_warnings(layout, s.scene, r.stage))  # type: ignore[arg-type]
        for s in report.scenes
        for r in s.stages.values()
        if r.state in ("done", "skipped")
    ]
    _print_warnings(console, [w for w in warned if w[2]])
    n_bad = len(report.failed_scenes())
    console.print(
        f"{len(report.scenes) - n_bad} of {len(report.scenes)} scenes complete; outputs under {config.work_dir}"
    )


@contextmanager
def stage_progress(console: Console) -> Iterator[Observer]:
    """A rich progress display (one bar per scene, advancing per stage) and its observer."""
    columns = (
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        bars: dict[str, int] = {}

        def observe(event: StageEvent) -> None:
            if event.scene not in bars:
                bars[event.scene] = progress.add_task(event.scene, total=event.total)
            bar = bars[event.scene]
            rec = event.record
            if rec.state == "running":
                slow = " (long stage)" if event.spec.long else ""
                progress.update(bar, description=f"{event.scene}: {event.spec.name}{slow}")
            else:
                progress.update(bar, advance=1, description=f"{event.scene}: {event.spec.name} {rec.state}")

        yield observe


# ---- commands ---------------------------------------------------------------------------------


def run_pipeline_command(config: StageConfig) -> int:
    """``selfgeom run``: every scene of the dataset (or of the work dir) through the configured stages."""
    _expect(config, RunConfig)
    console = Console()
    if config.engine == "prefect":
        from selfgeom.pipeline.flows import run_prefect_batch

        with console.status("running the Prefect batch flow"):
            report = run_prefect_batch(config)
    else:
        with stage_progress(console) as observe:
            report = run_batch(config, observer=observe)
    if not report.scenes:
        console.print(f"[yellow]no scenes found (dataset {config.dataset}, work dir {config.work_dir})")
        return 1
    print_batch(console, config, report)
    return 0 if report.ok else 1


def run_status_command(config: StageConfig) -> int:
    """``selfgeom status``: per scene per stage done / failed (why) / blocked / running / pending."""
    _expect(config, StatusConfig)
    layout = RunLayout(Path(config.work_dir))
    statuses = work_dir_status(layout)
    console = Console()
    if config.format == "json":
        console.print_json(json.dumps([s.to_dict() for s in statuses]))
    elif not statuses:
        console.print(f"no scenes under {layout.root}")
    else:
        print_status(console, layout, statuses)
    return 0


def _scenes(layout: RunLayout, scenes: Sequence[str]) -> list[str]:
    return list(scenes) or [s for s in layout.scene_ids() if layout.marker(s, "ingest").is_file()]


def _run_one_stage(config: RunConfig, scenes: Sequence[str]) -> list[SceneRunReport]:
    """Run ``config.stages`` (one stage) on ingested scenes; their upstream outputs must exist."""
    from selfgeom.stages.ingest import read_manifest

    layout = config.layout()
    console = Console()
    reports = []
    with stage_progress(console) as observe:
        for scene in _scenes(layout, scenes):
            manifest = read_manifest(layout, scene)
            reports.append(run_scene(config, layout, manifest, with_upstream=False, observer=observe))
    print_batch(console, config, BatchReport(reports))
    return reports


def _expect(config: StageConfig, cls: type[StageConfig]) -> None:
    if not isinstance(config, cls):
        raise ConfigError(f"expected a {cls.__name__}, got {type(config).__name__}")


def run_export_command(config: StageConfig) -> int:
    """``selfgeom export``: the COLMAP / PLY export of already adapted scenes."""
    _expect(config, ExportCommandConfig)
    reports = _run_one_stage(
        RunConfig(work_dir=config.work_dir, stages=("export",), export=config.export), config.scenes
    )
    layout = RunLayout(Path(config.work_dir))
    for r in reports:
        if r.ok:
            Console().print(f"{r.scene}: COLMAP model {model_dir(layout, r.scene)}")
    return 0 if all(r.ok for r in reports) else 1


def run_eval_command(config: StageConfig) -> int:
    """``selfgeom eval``: (re-)score scenes of a work dir and print the paper-style table."""
    from selfgeom.eval.tables import print_summary
    from selfgeom.stages.evaluate import read_scene_metrics

    _expect(config, EvalCommandConfig)
    reports = _run_one_stage(
        RunConfig(work_dir=config.work_dir, stages=("evaluate",), evaluate=config.evaluate), config.scenes
    )
    layout = RunLayout(Path(config.work_dir))
    rows, notes = [], []
    for r in reports:
        if r.ok:
            scene_rows, scene_notes = read_scene_metrics(layout, r.scene)
            rows += scene_rows
            notes += scene_notes
    if rows:
        print_summary(rows, Console(), baseline_method="baseline", notes=notes)
    return 0 if all(r.ok for r in reports) else 1


def run_report_command(config: StageConfig) -> int:
    """``selfgeom report``: HTML reports per scene and for the batch."""
    from selfgeom.report import build_batch_report

    _expect(config, ReportCommandConfig)
    layout = RunLayout(Path(config.work_dir))
    scenes = list(config.scenes) or layout.scene_ids()
    path = build_batch_report(layout, scenes, config.out_dir, config=config.report)
    Console().print(f"report: {path}")
    return 0


def run_deploy_command(config: StageConfig) -> int:
    """``selfgeom deploy``: the batch flow on a cron schedule over a dataset directory."""
    from selfgeom.pipeline.deploy import DeployConfig, build_deployment, serve_deployment

    _expect(config, DeployConfig)
    deployment = build_deployment(config)
    console = Console()
    schedule = deployment.schedules[0].schedule
    console.print(
        f"deployment [bold]{deployment.flow_name}/{deployment.name}[/bold]: cron {schedule.cron!r} "  # type: ignore[union-attr]
        f"over {config.dataset} into {config.run.work_dir}"
    )
    if config.serve:
        serve_deployment(deployment)
    return 0
