"""The main command: environment report, geometry self-check and the demo on the embedded data.

This module is the CLI-facing layer: it prints with ``rich``; the work is done by library calls.
"""

from __future__ import annotations

import dataclasses
import logging

from rich.console import Console
from rich.table import Table

from selfgeom.schemas.config import StageConfig

__all__ = ["EnvConfig", "SelfCheckConfig", "DemoConfig", "run_env", "run_selfcheck_command", "run_demo"]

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
    seed: int = dataclasses.field(default=0, metadata={"help": "global seed"})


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


def run_env(config: EnvConfig) -> int:
    _print_env(Console())
    return 0


def run_selfcheck_command(config: SelfCheckConfig) -> int:
    return 0 if _print_selfcheck(Console(), config.seed) else 1


def run_demo(config: DemoConfig) -> int:
    console = Console()
    _print_env(console)
    ok = _print_selfcheck(console, config.seed)
    return 0 if ok else 1
