"""The pipeline sub-commands of ``selfgeom``: run, status, export, eval, report, deploy.

Each is a config type (options are generated from it) and a function ``config -> exit code``:
0 success, 1 some scene or stage failed (the output says which and why). Output goes to the
terminal through ``rich``; library code underneath only logs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import logging
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from selfgeom import progress
from selfgeom.artifacts.export import model_dir
from selfgeom.errors import ConfigError
from selfgeom.pipeline.config import EvaluateConfig, ExportConfig, RunConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import (
    BatchReport,
    Observer,
    SceneRunReport,
    StageEvent,
    batch_scene_names,
    read_run_record,
    run_batch,
    run_scene,
)
from selfgeom.pipeline.stages import STAGE_ORDER
from selfgeom.pipeline.status import SceneStatus, work_dir_status
from selfgeom.pipeline.store import read_stage_warnings
from selfgeom.report import ReportConfig
from selfgeom.schemas.config import StageConfig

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
    "stale": "[yellow]stale",
    "failed": "[bold red]FAILED",
    "blocked": "[yellow]blocked",
    "running": "[cyan]running",
    "interrupted": "[magenta]interrupted",
    "pending": "[dim]pending",
}
_SHORT = {
    "done": "[green]done",
    "warned": "[yellow]warn",
    "skipped": "[green]cache",
    "stale": "[yellow]stale",
    "failed": "[bold red]FAIL",
    "blocked": "[yellow]block",
    "running": "[cyan]run",
    "interrupted": "[magenta]intr",
    "pending": "[dim]-",
}
_ABBREV = {
    "ingest": "ing", "baseline": "base", "match": "match", "filter": "filt", "select_views": "sel",
    "adapt": "adapt", "predict": "pred", "export": "exp", "colmap_reference": "colm", "evaluate": "eval",
}  # fmt: skip
WIDE_COLUMNS = 150
"""Terminals narrower than this get the compact status table (abbreviated stages and states, a legend)."""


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


def _state_table(title: str, rows: Sequence[tuple[str, Mapping[str, str]]], width: int) -> Table:
    wide = width >= WIDE_COLUMNS
    if wide:
        table = Table(title=title)
    else:
        table = Table(title=title, box=box.SIMPLE_HEAD, padding=(0, 1), pad_edge=False, collapse_padding=True)
    table.add_column("scene", style="bold", overflow="fold")
    for stage in STAGE_ORDER:
        table.add_column(stage if wide else _ABBREV[stage], no_wrap=True)
    style = _STYLE if wide else _SHORT
    for scene, states in rows:
        table.add_row(scene, *[style.get(states.get(s, ""), "[dim]-") for s in STAGE_ORDER])
    return table


def _legend(console: Console) -> None:
    if console.width < WIDE_COLUMNS:
        stages = ", ".join(f"{_ABBREV[s]}={s}" for s in STAGE_ORDER)
        console.print(
            f"[dim]{stages}; cache=cached (skipped, key unchanged), block=blocked, intr=interrupted, -=not run"
        )


def _where(path: str | None, message: str | None) -> str:
    return f" [dim](file: {escape(path)})[/dim]" if path and path not in (message or "") else ""


def _print_failures(
    console: Console, failures: Sequence[tuple[str, str, str | None, str | None, str | None, str | None]]
) -> None:
    """One paragraph per failure. Messages are escaped: their ``[scene 'x', file ...]`` prefix is not markup."""
    for scene, stage, error_type, message, fix, path in failures:
        text = escape(message or "")
        console.print(f"[red]{escape(scene)} / {stage}[/red]: {error_type}: {text}{_where(path, message)}")
        if fix and fix not in (message or ""):
            console.print(f"    fix: {escape(fix)}")


def _print_warnings(console: Console, warned: Sequence[tuple[str, str, Sequence[str]]]) -> None:
    for scene, stage, warnings in warned:
        for warning in warnings:
            console.print(f"[yellow]{scene} / {stage}[/yellow]: warning: {warning}")


def print_status(console: Console, layout: RunLayout, statuses: Sequence[SceneStatus]) -> None:
    """The status table of a work directory, then every failed, stale and blocked stage with its
    reason and every warning."""
    rows = [
        (s.scene, {k: "warned" if v.state == "done" and v.warnings else v.state for k, v in s.stages.items()})
        for s in statuses
    ]
    console.print(_state_table(f"status of {layout.root}", rows, console.width))
    _legend(console)
    _print_failures(
        console,
        [(s.scene, f.stage, f.error_type, f.message, f.fix, f.path) for s in statuses for f in s.failed],
    )
    _print_warnings(console, [(s.scene, w.stage, w.warnings) for s in statuses for w in s.warned])
    for s in statuses:
        for st in s.stages.values():
            if st.state == "stale":
                console.print(
                    f"[yellow]{s.scene} / {st.stage}[/yellow]: stale: {escape(st.reason or '')}; the next run recomputes it"
                )
            elif st.state == "blocked":
                console.print(
                    f"[yellow]{s.scene} / {st.stage}[/yellow]: blocked ({st.cause}); waits for {', '.join(st.blocked_by)}"
                )
            elif st.state == "interrupted":
                console.print(
                    f"[magenta]{s.scene} / {st.stage}[/magenta]: interrupted (its run was killed); rerun to resume"
                )
    bad = [s.scene for s in statuses if not s.ok]
    if bad:
        console.print(f"{len(bad)} of {len(statuses)} scenes need attention: {', '.join(bad)}")
    else:
        console.print(f"{len(statuses)} scenes, no stage failed, blocked or stale")


def _block_cause(report: SceneRunReport, stage: str, seen: frozenset[str] = frozenset()) -> str:
    causes = []
    for up in report.stages[stage].blocked_by:
        rec = report.stages.get(up)
        if rec is None:
            causes.append(f"{up} not done")
        elif rec.state == "blocked" and up not in seen:
            causes.append(_block_cause(report, up, seen | {stage}))
        elif rec.state == "failed":
            causes.append(f"{up} failed")
    return ", ".join(dict.fromkeys(causes)) or "upstream not done"


def print_batch(console: Console, config: RunConfig, report: BatchReport) -> None:
    """This run's per-stage outcome per scene, failures, blocks, and where the outputs are."""
    rows = [(s.scene, s.states()) for s in report.scenes]
    console.print(_state_table(f"run into {config.layout().root}", rows, console.width))
    _legend(console)
    _print_failures(
        console,
        [(s.scene, r.stage, r.error_type, r.message, r.fix, r.path) for s in report.scenes for r in s.failed()],
    )
    layout = config.layout()
    warned = [
        (s.scene, r.stage, read_stage_warnings(layout, s.scene, r.stage))  # type: ignore[arg-type]
        for s in report.scenes
        for r in s.stages.values()
        if r.state in ("done", "skipped")
    ]
    _print_warnings(console, [w for w in warned if w[2]])
    for s in report.scenes:
        blocked = [n for n, r in s.stages.items() if r.state == "blocked"]
        if blocked:
            causes = dict.fromkeys(_block_cause(s, n) for n in blocked)
            console.print(f"[yellow]{s.scene}[/yellow]: {', '.join(blocked)} blocked ({'; '.join(causes)})")
    for name in report.folders_without_scene:
        kind = config.dataset.kind if config.dataset is not None else "dataset"
        console.print(f"[yellow]folder {escape(name)}[/yellow]: no {kind} scene in it (empty, or no images); skipped")
    n_bad = len(report.failed_scenes())
    console.print(
        f"{len(report.scenes) - n_bad} of {len(report.scenes)} scenes complete; outputs under {config.work_dir}"
    )


_COLUMNS = (SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())


def _inner_bars(display: Progress) -> Callable[[progress.Progress], None]:
    """A sink for in-stage progress (:mod:`selfgeom.progress`): one indented bar per scene and task."""
    bars: dict[tuple[str | None, str], Any] = {}

    def sink(p: progress.Progress) -> None:
        key = (p.scene, p.task)
        text = f"  {p.scene + ': ' if p.scene else ''}{p.task} {p.info}".rstrip()
        if key not in bars:
            bars[key] = display.add_task(text, total=p.total)
        display.update(bars[key], completed=p.done, total=p.total, description=text)
        if p.total is not None and p.done >= p.total:
            display.remove_task(bars.pop(key))

    return sink


@contextmanager
def stage_progress(console: Console) -> Iterator[Observer]:
    """A rich progress display (one bar per scene, advancing per stage; bars inside long stages) and its observer."""
    with Progress(*_COLUMNS, console=console, transient=False) as display:
        bars: dict[str, Any] = {}

        def observe(event: StageEvent) -> None:
            if event.scene not in bars:
                bars[event.scene] = display.add_task(event.scene, total=event.total)
            bar = bars[event.scene]
            rec = event.record
            if rec.state == "running":
                slow = " (long stage)" if event.spec.long else ""
                display.update(bar, description=f"{event.scene}: {event.spec.name}{slow}")
            else:
                display.update(bar, advance=1, description=f"{event.scene}: {event.spec.name} {rec.state}")

        with progress.listening(_inner_bars(display)):
            yield observe


def _scene_line(record: Mapping[str, Any]) -> str:
    """One line for a finished scene of a batch: its stages' outcomes (or the failure) and its time."""
    stages = record.get("stages", {})
    failed = [(n, r) for n, r in stages.items() if r.get("state") == "failed"]
    if failed:
        name, rec = failed[0]
        return f"[red]FAILED at {name}[/red] ({rec.get('error_type')}); selfgeom status says why"
    counts: dict[str, int] = {}
    for r in stages.values():
        state = "cached" if r.get("state") == "skipped" else str(r.get("state"))
        counts[state] = counts.get(state, 0) + 1
    seconds = sum(float(r.get("seconds") or 0.0) for r in stages.values())
    return ", ".join(f"{n} {state}" for state, n in counts.items()) + f" in {seconds:.1f} s"


@contextmanager
def scene_progress(console: Console, layout: RunLayout, total: int, *, poll_s: float = 0.5) -> Iterator[None]:
    """A batch bar and one line per finished scene, read from the scenes' ``run.json`` (any engine, any host).

    Used for ``--engine prefect``, whose scenes run in Prefect tasks (threads or Dask workers).
    """
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    with Progress(*_COLUMNS, console=console, transient=False) as display:
        bar = display.add_task("batch", total=total)
        seen: set[str] = set()
        stop = threading.Event()

        def poll() -> None:
            while True:
                last_pass = stop.is_set()  # one more scan after the batch ends: scenes that just finished
                running = []
                for scene in layout.scene_ids():
                    record = read_run_record(layout, scene)
                    last = (record or {}).get("last_run") or {}
                    if scene in seen or not last.get("started_at") or last["started_at"] < started:
                        continue
                    if last.get("finished_at"):
                        seen.add(scene)
                        display.console.print(f"[{len(seen)}/{total}] {scene}: {_scene_line(record or {})}")
                        display.update(bar, completed=len(seen))
                    else:
                        now = [n for n, r in (record or {}).get("stages", {}).items() if r.get("state") == "running"]
                        running.append(f"{scene}: {now[0]}" if now else scene)
                display.update(bar, description=f"batch ({', '.join(running)})" if running else "batch")
                if last_pass:
                    return
                stop.wait(poll_s)

        thread = threading.Thread(target=poll, name="selfgeom-scene-progress", daemon=True)
        thread.start()
        try:
            with progress.listening(_inner_bars(display)):
                yield
        finally:
            stop.set()
            thread.join()


# ---- commands ---------------------------------------------------------------------------------


def run_pipeline_command(config: StageConfig) -> int:
    """``selfgeom run``: every scene of the dataset (or of the work dir) through the configured stages."""
    _expect(config, RunConfig)
    console = Console()
    if config.engine == "prefect":
        from selfgeom.pipeline.flows import PrefectAPI, run_prefect_batch

        layout = config.layout()
        total = len(batch_scene_names(config, layout))

        def display(api: PrefectAPI) -> contextlib.AbstractContextManager[None]:
            console.print(api.describe())
            return scene_progress(console, layout, total)

        report = run_prefect_batch(config, display=display)
    else:
        with stage_progress(console) as observe:
            report = run_batch(config, observer=observe)
    if not report.scenes:
        console.print(
            f"[yellow]no scenes found (dataset {escape(str(config.dataset))}, work dir {escape(config.work_dir)})"
        )
        return 1
    print_batch(console, config, report)
    return 0 if report.ok else 1


def run_status_command(config: StageConfig) -> int:
    """``selfgeom status``: per scene per stage done / stale / failed (why) / blocked / running / interrupted
    / pending; exit code 1 when a stage failed, is blocked, stale or interrupted."""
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
    return 0 if all(s.ok for s in statuses) else 1


def _scenes(layout: RunLayout, scenes: Sequence[str]) -> list[str]:
    return list(scenes) or [s for s in layout.scene_ids() if layout.marker(s, "ingest").is_file()]


def _run_one_stage(config: RunConfig, scenes: Sequence[str]) -> list[SceneRunReport]:
    """Run ``config.stages`` (one stage) on ingested scenes; their upstream outputs must exist."""
    from selfgeom.artifacts.ingest import read_manifest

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
    from selfgeom.artifacts.evaluate import read_scene_metrics
    from selfgeom.eval.tables import print_summary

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
