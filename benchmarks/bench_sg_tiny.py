"""Held-out evaluation of sg-tiny weights: synthetic TEST_SEEDS scenes and the real scenes.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_sg_tiny.py [--weights data/sg_tiny/sg_tiny.safetensors]
        [--scenes 32] [--views 8] [--stride 1] [--real ../shared/data/real] [--pool runs/sg-tiny-pool]

Prints one JSON object: mean and per-scene DA3 pose AUC / depth AbsRel on the first ``--views``
views of ``--scenes`` held-out synthetic scenes, forward time per view, and the real-scene pose
AUCs (skipped when the directory is absent). Same protocol as the model card.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from selfgeom.models.sg_tiny.adapter import SGTinyAdapter, default_weights_path
from selfgeom.models.sg_tiny.data import TEST_SEEDS, load_pool
from selfgeom.models.sg_tiny.train import evaluate_heldout, evaluate_real_scenes, heldout_clips


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=str(default_weights_path()))
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--stride", type=int, default=1, help="take every stride-th trajectory view")
    parser.add_argument("--scene-views", type=int, default=24)
    parser.add_argument("--real", default="../shared/data/real")
    parser.add_argument("--pool", default="runs/sg-tiny-pool")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    adapter = SGTinyAdapter(weights=args.weights)
    cfg = adapter.model.config
    scenes = load_pool(
        list(TEST_SEEDS[: args.scenes]),
        args.pool,
        width=cfg.image_width,
        height=cfg.image_height,
        n_views=args.scene_views,
    )
    clips = heldout_clips(scenes, args.views, cfg.patch_size, stride=args.stride)
    t0 = time.perf_counter()
    mean, per_scene = evaluate_heldout(adapter.model, clips)
    seconds = time.perf_counter() - t0
    result = {
        "weights": args.weights,
        "synthetic": {
            "mean": mean,
            "per_scene": per_scene,
            "n_scenes": len(clips),
            "views": args.views,
            "stride": args.stride,
            "eval_s_per_view": seconds / (len(clips) * args.views),
        },
        "real": evaluate_real_scenes(adapter, args.real),
    }
    print(json.dumps(result, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
