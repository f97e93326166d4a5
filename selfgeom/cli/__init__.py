"""The ``selfgeom`` command line. Every sub-command's options are generated from its config type."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from selfgeom.cli.configargs import add_config_arguments, config_from_args
from selfgeom.errors import SelfGeomError
from selfgeom.schemas.config import StageConfig

__all__ = ["build_parser", "main"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Command:
    help: str
    config: type[StageConfig]
    run: Callable[[StageConfig], int]


def _commands() -> dict[str, Command]:
    from selfgeom import demo

    return {
        "demo": Command("run the main job on the embedded default data", demo.DemoConfig, demo.run_demo),
        "env": Command("print the environment report", demo.EnvConfig, demo.run_env),
        "selfcheck": Command("run the geometry self-check", demo.SelfCheckConfig, demo.run_selfcheck_command),
        "train-tiny": Command("train (or resume) the sg-tiny model", _train_config(), _run_train_tiny),
    }


def _train_config() -> type[StageConfig]:
    from selfgeom.models.sg_tiny.train import TrainTinyConfig

    return TrainTinyConfig


def _run_train_tiny(config: StageConfig) -> int:
    from selfgeom.models.sg_tiny.train import train_tiny

    path = train_tiny(config)  # type: ignore[arg-type]
    print(f"sg-tiny weights: {path}")
    return 0



def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="selfgeom", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, cmd in _commands().items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        add_config_arguments(p, cmd.config)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    verbose = args.verbose
    del args.verbose
    cmd = _commands()[args.command]
    try:
        config = config_from_args(args, cmd.config)
        return cmd.run(config)
    except SelfGeomError as exc:
        if verbose:
            logger.exception("failed")
        print(f"selfgeom {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
