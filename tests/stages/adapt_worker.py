"""The adapt stage as a subprocess for the SIGKILL-resume test (also imported for its scene helper).

``python adapt_worker.py ROOT SCENE CONFIG_JSON [--kill-after-checkpoint K]``: runs
:func:`selfgeom.stages.adapt.run_adapt` on a prepared run root with ``AdaptConfig.from_json``;
with ``--kill-after-checkpoint K`` it SIGKILLs itself right after the K-th checkpoint is saved.
Prints one JSON line ``{"key", "skipped"}``. One torch thread, so runs are bit-identical.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

import torch

from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate
from selfgeom.matching.base import MatcherConfig
from selfgeom.pipeline.layout import RunLayout
from selfgeom.stages.adapt import AdaptConfig, run_adapt
from selfgeom.stages.baseline import BaselineConfig, run_baseline
from selfgeom.stages.filter import FilterStageConfig, run_filter
from selfgeom.stages.ingest import IngestConfig, ingest
from selfgeom.stages.match import match
from selfgeom.stages.select_views import SelectViewsConfig, run_select_views
from selfgeom.tta import loop


def prepare_run(root: Path, cache: Path, *, seed: int = 200020, n_views: int = 5) -> tuple[RunLayout, str]:
    """ingest -> baseline (shipped sg-tiny) -> match -> filter -> select_views on the first ``n_views``
    views (15 deg apart) of a 24-view synthetic orbit, as sg-tiny's held-out evaluation takes them."""
    cfg = SyntheticSceneConfig.preset(
        "demo", trajectory="orbit", n_views=24, width=160, height=120, seed=seed, gt_points=20_000
    )
    full = load_or_generate(cfg, cache)
    manifest = dataclasses.replace(full, views=full.views[:n_views])
    layout = RunLayout(root)
    scene = manifest.scene_id
    ingest(IngestConfig(), layout, manifest)
    run_baseline(BaselineConfig(), layout, scene)
    match(MatcherConfig(backend="sift", max_keypoints=1024), layout, scene)
    run_filter(FilterStageConfig(), layout, scene)
    run_select_views(SelectViewsConfig(), layout, scene)
    return layout, scene


def _kill_after(k: int) -> None:
    real = loop.FileCheckpoint.save
    calls = [0]

    def save(self: loop.FileCheckpoint, state: Any) -> None:
        real(self, state)
        calls[0] += 1
        if calls[0] == k:
            os.kill(os.getpid(), signal.SIGKILL)

    loop.FileCheckpoint.save = save  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("scene")
    p.add_argument("config_json")
    p.add_argument("--kill-after-checkpoint", type=int)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.kill_after_checkpoint:
        _kill_after(args.kill_after_checkpoint)
    res = run_adapt(AdaptConfig.from_json(args.config_json), RunLayout(args.root), args.scene)
    print(json.dumps({"key": res.key, "skipped": res.skipped}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
