"""Synthetic scene generator benchmark: frames per second of the ray-cast renderer.

Cases: ``indoor`` and ``outdoor`` orbits at 128x96 and 512x384 (``n_objects`` 12, seed 0); per case
the layout (trajectory + rejection-sampled objects) is timed once, then every view is rendered
(RGB, exact depth, normals, ids) ``--repeats`` times; fps = views / render seconds, best and median
over repeats. A last row times ``generate_scene`` end to end for the ``demo`` preset (layout,
12 views at 192x144, 120k GT surface samples with the visibility filter).

The renderer runs on one intra-op thread by design (see :mod:`selfgeom.datasets.synthetic.render`),
so the figures are single-core; generate scenes in parallel processes to use more cores. Wall
time on a shared machine includes other processes' load: the load average is recorded, and fps
per CPU second of this process is reported beside the wall-clock fps.

Usage: ``python benchmarks/bench_synthetic.py [--repeats 3]``. Prints a table and writes
``benchmarks/results/bench_synthetic.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
RESOLUTIONS = ((128, 96), (512, 384))
VIEWS = {(128, 96): 12, (512, 384): 4}
SEED = 0


def _case(kind: str, width: int, height: int, repeats: int) -> dict[str, object]:
    from selfgeom.datasets.synthetic import SyntheticSceneConfig
    from selfgeom.datasets.synthetic.layout import build_layout
    from selfgeom.datasets.synthetic.render import render_view
    from selfgeom.datasets.synthetic.scene import intrinsics

    cfg = SyntheticSceneConfig(
        kind=kind,
        trajectory="orbit",
        n_views=VIEWS[(width, height)],
        width=width,
        height=height,
        seed=SEED,
        n_objects=12,
        gt_points=0,
    )
    t0 = time.perf_counter()
    layout = build_layout(cfg, np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(3)[0]))
    layout_s = time.perf_counter() - t0
    K = intrinsics(cfg)
    render_view(layout.geometry, K, layout.cam_from_world[0], height, width)  # warm-up
    fps, cpu_fps = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for T in layout.cam_from_world:
            render_view(layout.geometry, K, T, height, width)
        fps.append(cfg.n_views / (time.perf_counter() - t0))
        cpu_fps.append(cfg.n_views / (time.process_time() - c0))
    return {
        "case": f"{kind} {width}x{height}",
        "kind": kind,
        "width": width,
        "height": height,
        "views": cfg.n_views,
        "primitives": layout.geometry.primitives.count,
        "layout_s": layout_s,
        "fps_best": max(fps),
        "fps_median": statistics.median(fps),
        "fps_cpu_time_best": max(cpu_fps),
        "ms_per_mpixel_best": 1000.0 / max(fps) / (width * height / 1e6),
    }


def _demo() -> dict[str, object]:
    from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene

    cfg = SyntheticSceneConfig.preset("demo")
    t0 = time.perf_counter()
    scene = generate_scene(cfg)
    seconds = time.perf_counter() - t0
    return {
        "case": "demo preset end to end",
        "views": cfg.n_views,
        "width": cfg.width,
        "height": cfg.height,
        "gt_points": int(scene.gt_points.points_world.shape[0]),
        "generate_s": seconds,
        "fps_end_to_end": cfg.n_views / seconds,
    }


def _machine() -> dict[str, object]:
    import cv2
    import PIL

    from selfgeom.datasets.synthetic import GENERATOR_VERSION

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torch_threads_default": torch.get_num_threads(),
        "numpy": np.__version__,
        "pillow": PIL.__version__,
        "opencv": cv2.__version__,
        "generator_version": GENERATOR_VERSION,
    }


def _print(rows: list[dict[str, object]], demo: dict[str, object]) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # rich is a dependency; keep the benchmark usable without it anyway
        for r in rows:
            print(f"{r['case']:>20}  {r['fps_best']:7.2f} fps (median {r['fps_median']:.2f})")
        print(f"demo preset: {demo['generate_s']:.2f} s for {demo['views']} views")
        return
    table = Table(title="synthetic generator: render frames per second (one thread)")
    for col in ("case", "views", "prims", "layout s", "fps best", "fps median", "fps (CPU time)", "ms / Mpx"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            str(r["case"]),
            str(r["views"]),
            str(r["primitives"]),
            f"{r['layout_s']:.2f}",
            f"{r['fps_best']:.2f}",
            f"{r['fps_median']:.2f}",
            f"{r['fps_cpu_time_best']:.2f}",
            f"{r['ms_per_mpixel_best']:.0f}",
        )
    console = Console(width=110)
    console.print(table)
    console.print(
        f"demo preset ({demo['views']} views {demo['width']}x{demo['height']}, {demo['gt_points']} GT points): "
        f"generate_scene {demo['generate_s']:.2f} s = {demo['fps_end_to_end']:.2f} views/s end to end"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_synthetic.json")
    args = parser.parse_args(argv)
    machine = _machine()
    rows = [_case(kind, w, h, args.repeats) for kind in ("indoor", "outdoor") for (w, h) in RESOLUTIONS]
    demo = _demo()
    _print(rows, demo)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "bench_synthetic",
        "seed": SEED,
        "repeats": args.repeats,
        "machine": machine,
        "cases": rows,
        "demo": demo,
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
