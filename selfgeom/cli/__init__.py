"""The ``selfgeom`` command line. Every sub-command's options are generated from its config type.

Pipeline commands (:mod:`selfgeom.cli.commands`): ``run`` (a dataset directory, one scene, a
``manifest.json`` or a config ``.json``), ``status``, ``export``, ``eval``, ``report`` (on a work
directory) and ``deploy`` (a cron-scheduled batch). Logs are quiet by default (warnings, as
``time level logger: message`` lines with ``key=value`` fields); ``-v`` adds each stage's outcome,
``-vv`` everything.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from selfgeom.cli.configargs import add_config_arguments, config_from_args
from selfgeom.errors import ConfigError, SelfGeomError
from selfgeom.schemas.config import StageConfig

__all__ = ["build_parser", "main"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Command:
    help: str
    config: type[StageConfig]
    run: Callable[[StageConfig], int]
    positional: str | None = None
    """A config field that is also the command's positional argument (e.g. ``work_dir``)."""
    add_args: Callable[[argparse.ArgumentParser], None] | None = None
    prepare: Callable[[argparse.Namespace], None] | None = None
    """Turns the arguments of ``add_args`` into config options before the config is built."""


def _commands() -> dict[str, Command]:
    from selfgeom import demo
    from selfgeom.cli import commands as c
    from selfgeom.pipeline.config import RunConfig
    from selfgeom.pipeline.deploy import DeployConfig

    return {
        "demo": Command("run the main job on the embedded default data", demo.DemoConfig, demo.run_demo),
        "env": Command("print the environment report", demo.EnvConfig, demo.run_env),
        "selfcheck": Command("run the geometry self-check", demo.SelfCheckConfig, demo.run_selfcheck_command),
        "train-tiny": Command("train (or resume) the sg-tiny model", _train_config(), _run_train_tiny),
        "run": Command(
            "run the pipeline on a dataset / scene / manifest / config file", RunConfig, c.run_pipeline_command,
            add_args=_add_source, prepare=_prepare_source,
        ),
        "status": Command("per scene per stage: done / failed (why) / pending", c.StatusConfig,
                          c.run_status_command, positional="work_dir"),
        "export": Command("COLMAP + PLY export of adapted scenes in a work dir", c.ExportCommandConfig,
                          c.run_export_command, positional="work_dir"),
        "eval": Command("evaluate scenes of a work dir and print the table", c.EvalCommandConfig,
                        c.run_eval_command, positional="work_dir"),
        "report": Command("HTML reports of a work dir", c.ReportCommandConfig, c.run_report_command,
                          positional="work_dir"),
        "deploy": Command("serve the batch flow on a cron schedule over a dataset dir", DeployConfig,
                          c.run_deploy_command),
    }  # fmt: skip


def _train_config() -> type[StageConfig]:
    from selfgeom.models.sg_tiny.train import TrainTinyConfig

    return TrainTinyConfig


def _run_train_tiny(config: StageConfig) -> int:
    from selfgeom.models.sg_tiny.train import train_tiny

    path = train_tiny(config)  # type: ignore[arg-type]
    print(f"sg-tiny weights: {path}")
    return 0


def _add_source(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "source", nargs="?", default=None,
        help="dataset directory, scene directory, manifest.json, or a RunConfig .json file",
    )  # fmt: skip


def _is_config_file(path: Path) -> bool:
    if path.suffix != ".json" or not path.is_file():
        return False
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and "views" not in data and "scene_id" not in data


def _prepare_source(args: argparse.Namespace) -> None:
    """``source`` -> ``--config FILE`` (a config file) or the dataset root (+ detected kind)."""
    from selfgeom.pipeline.config import dataset_from_path

    source = args.__dict__.pop("source")
    if source is None:
        return
    path = Path(source)
    if _is_config_file(path):
        if args.config is not None:
            raise ConfigError(f"give the config file once: {source} or --config {args.config}")
        args.config = path
        return
    kind = args.dataset__kind if isinstance(getattr(args, "dataset__kind", None), str) else None
    detected = dataset_from_path(path, kind)
    args.dataset__root = detected.root
    args.dataset__kind = detected.kind
    if detected.scenes and not isinstance(getattr(args, "dataset__scenes", None), (list, tuple)):
        args.dataset__scenes = list(detected.scenes)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="selfgeom", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, cmd in _commands().items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        if cmd.positional is not None:
            p.add_argument(cmd.positional, help=f"sets --{cmd.positional.replace('_', '-')}")
        if cmd.add_args is not None:
            cmd.add_args(p)
        add_config_arguments(p, cmd.config)
    return parser


def _quiet_libraries(verbose: int) -> None:
    """Prefect and Dask log at selfgeom's level; set before Prefect is imported (it reads the env then)."""
    level = {0: "WARNING", 1: "INFO"}.get(verbose, "DEBUG")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", level)
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    for name in ("distributed", "prefect", "httpx"):
        logging.getLogger(name).setLevel(level if verbose else "WARNING")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("-v", "--verbose", action="count", default=0)
    _quiet_libraries(pre.parse_known_args(argv)[0].verbose)
    parser = build_parser()
    args = parser.parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    verbose = args.verbose
    del args.verbose
    cmd = _commands()[args.command]
    try:
        if cmd.prepare is not None:
            cmd.prepare(args)
        config = config_from_args(args, cmd.config)
        return cmd.run(config)
    except SelfGeomError as exc:
        if verbose:
            logger.exception("failed")
        print(f"selfgeom {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
