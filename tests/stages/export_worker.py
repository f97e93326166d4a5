"""Runs the export stage on a prepared run root, as a subprocess, and can SIGKILL itself mid-export.

``prepare_run`` (imported by the tests) runs ingest -> baseline (shipped sg-tiny) -> match (SIFT)
-> filter on the shipped sample scene. The worker then calls ``run_export``; with ``--kill-at``
it SIGKILLs itself at a point inside the stage's write function:

- ``after-model``: right after the COLMAP model is written (PLY and copies still to come);
- ``before-rename``: at the rename of the finished temporary directory into place.

Prints one JSON line ``{"key", "skipped"}`` when it is not killed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

import torch

from selfgeom.datasets.registry import load_synthetic
from selfgeom.matching.base import MatcherConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.resources import sample_scene_dir
from selfgeom.stages.baseline import BaselineConfig, run_baseline
from selfgeom.stages.export import ExportConfig, run_export
from selfgeom.stages.filter import FilterStageConfig, run_filter
from selfgeom.stages.ingest import IngestConfig, ingest
from selfgeom.stages.match import match

EXPORT_CONFIG = ExportConfig(source="baseline")


def prepare_run(root: Path, scene_dir: Path | None = None) -> tuple[RunLayout, str]:
    """A run root with ingest, baseline, match and filter done for the sample scene."""
    torch.set_num_threads(1)
    layout = RunLayout(root)
    manifest = load_synthetic(scene_dir or sample_scene_dir())
    ingest(IngestConfig(), layout, manifest)
    scene = manifest.scene_id
    run_baseline(BaselineConfig(), layout, scene)
    match(MatcherConfig(backend="sift", max_keypoints=1024), layout, scene)
    run_filter(FilterStageConfig(), layout, scene)
    return layout, scene


def _die(*_: Any, **__: Any) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _after(module: Any, name: str) -> None:
    real = getattr(module, name)

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        _die()
        return out

    setattr(module, name, wrapped)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("scene")
    p.add_argument("--kill-at", choices=["after-model", "before-rename"])
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import selfgeom.stages.export as export_stage

    if args.kill_at == "after-model":
        _after(export_stage, "write_model")
    elif args.kill_at == "before-rename":
        os.rename = _die  # type: ignore[assignment]
    res = run_export(EXPORT_CONFIG, RunLayout(args.root), args.scene)
    print(json.dumps({"key": res.key, "skipped": res.skipped}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
