"""Cost of one TTA iteration against one forward + two backward passes of the same model on the same views.

Scene: the shipped sample scene ``data/sample_scene`` (12 views of an indoor orbit at 192x144,
18 usable pairs), matches / filter / target from the pipeline's stages (RunConfig preset ``demo`` with
SIFT matches, :data:`_common.SYNTHETIC_MATCHER`, as in the record's runs; work dir
``.cache/benchmarks/tta_cost``); FAN samples at most ``--views`` (6) views per iteration
(``FANConfig.max_views``). Both models use the select_views target (GRV on sg-tiny's baseline:
DA3's random cameras would pick a target without matched neighbours).

Per model (each in its own spawned process, so the peak RSS is that model's alone):

- ``sg-tiny`` (shipped weights, 128x96), TTA preset ``sg-tiny``;
- ``da3-small`` with random weights (no checkpoint offline; the cost does not depend on the
  weights) at ``--da3-long-side`` px (224: 224x168), TTA preset ``paper`` (LoRA r = 64) with the
  per-iteration re-filter off (under random cameras it rejects every match and every step would be
  skipped before its backward passes; the re-filter itself costs milliseconds) and the photometric
  loss off (every pixel warps out of view: no valid pixel, a NaN loss, a skipped step); four losses,
  still three gradients (MVC, EC, the auxiliary sum).

Skipped iterations (too few matches) are left out of the comparison and counted.

The loop (:func:`selfgeom.tta.loop.run_tta`, guard hold-out off) runs ``2 * reps + 2`` iterations;
the first is a warm-up and the first ``--reps`` non-skipped ones after it are measured. Each
iteration's ``time_s`` (view sampling, re-filter, forward in train mode, the losses, three
gradients — MVC, EC and the auxiliary sum, one ``autograd.grad`` each on CPU —, GD, clipping,
AdamW) is compared with a reference on *the same views*: one forward of the same LoRA model in
train mode, then backward passes of scalar functions of depth and pose w.r.t. the LoRA
parameters: ``fwd + 2 bwd`` (the target: TTA <= 1.25x of it), and ``fwd + 1 bwd`` / ``fwd + 3 bwd``
for context. Medians over the reps; ratios are per iteration then median. torch runs on 1
thread; peak RSS is the process's ``ru_maxrss``.

Runtime (2 shared cores): about 2.5 min at the default sizes (DA3-small dominates);
``--small``: sg-tiny only, 2 reps.

Usage: ``python benchmarks/bench_tta_cost.py [--small] [--reps 4] [--views 6]``. Prints a table and
writes ``benchmarks/results/bench_tta_cost.json``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

TARGET_RATIO = 1.25


def prepare_scene(work: Path) -> tuple[str, Path]:
    """Run ingest .. select_views of the shipped sample scene; returns (scene, work dir)."""
    from selfgeom.datasets.registry import load_synthetic
    from selfgeom.pipeline.config import RunConfig
    from selfgeom.resources import sample_scene_dir

    manifest = load_synthetic(sample_scene_dir())
    cfg = RunConfig.preset("demo").replace(work_dir=str(work), matcher=C.SYNTHETIC_MATCHER)
    run = C.run_pipeline(cfg, manifest, ("ingest", "baseline", "match", "filter", "select_views"))
    if not run["ok"]:
        raise RuntimeError(f"bench_tta_cost: preparing the scene failed: {run['stages']}")
    return manifest.scene_id, work


def _train_mode(module: Any) -> None:
    """As the loop: train mode, but the base model's dropout / batch-norm stay in eval mode."""
    from torch import nn

    module.train()
    for name, m in module.named_modules():
        if "lora_" not in name and isinstance(m, (nn.Dropout, nn.modules.batchnorm._BatchNorm)):
            m.eval()


def _reference(adapter: Any, inputs: Any, params: list[Any]) -> dict[str, float]:
    """One forward in train mode and three backward passes, each timed."""
    import torch

    _train_mode(adapter.module)
    t0 = time.perf_counter()
    out = adapter(inputs)
    t_fwd = time.perf_counter() - t0
    pose = out.cam_from_world[:, :3, :]
    losses = [
        out.depth.mean() + pose.sum(),
        out.depth.square().mean() + pose.square().sum(),
        out.depth.abs().mean() + pose.abs().sum(),
    ]
    t_bwd = []
    for k, loss in enumerate(losses):
        t0 = time.perf_counter()
        torch.autograd.grad(loss, params, retain_graph=k < len(losses) - 1, allow_unused=True)
        t_bwd.append(time.perf_counter() - t0)
    adapter.module.eval()
    return {
        "fwd_s": t_fwd,
        "bwd_s": t_bwd,
        "fwd1_s": t_fwd + t_bwd[0],
        "fwd2_s": t_fwd + t_bwd[0] + t_bwd[1],
        "fwd3_s": t_fwd + sum(t_bwd),
    }


def measure_case(
    work: Path,
    scene: str,
    model: str,
    *,
    reps: int,
    max_views: int,
    long_side: int | None = None,
    gd_scope: str = "mvc",
) -> dict[str, Any]:
    """TTA iteration times and the same-view references for one model (in this process);
    ``gd_scope = "mvc_aux"`` folds the auxiliary terms into the MVC backward (two passes)."""
    import torch

    from selfgeom.artifacts.filter import read_filtered
    from selfgeom.artifacts.predictions import read_predictions
    from selfgeom.artifacts.select_views import read_selected_views
    from selfgeom.models.inputs import subset_inputs
    from selfgeom.models.lora import lora_parameters
    from selfgeom.models.registry import get_adapter
    from selfgeom.pipeline.layout import RunLayout
    from selfgeom.stages.model_inputs import load_scene_inputs, match_pairs
    from selfgeom.tta.config import TTAConfig
    from selfgeom.tta.loop import run_tta
    from selfgeom.tta.objectives import TTAScene

    threads = C.pin_threads(1)
    layout = RunLayout(str(work))
    sg = model == "sg-tiny"
    adapter = get_adapter(model) if sg else get_adapter(model, random_init=True, long_side=long_side)
    inputs, images, names = load_scene_inputs(layout, scene, adapter)
    if sg:
        baseline = read_predictions(layout, scene, "baseline").to_output()
    else:
        with torch.no_grad():
            baseline = adapter(inputs)
    target = read_selected_views(layout, scene).target  # both models: the target with matches to its neighbours
    pairs = match_pairs(read_filtered(layout, scene), inputs.input_hw, inputs.original_hw)
    preset = "sg-tiny" if sg else "paper"
    # Random weights give random cameras, under which the per-iteration re-filter rejects every match
    # and each step would be skipped before its backward passes: DA3 keeps the filter stage's matches.
    # ... and under random cameras every pixel warps out of view, so the photometric loss has no valid
    # pixel (NaN, the step is skipped): DA3 runs without it (four losses, still three gradients).
    cfg = TTAConfig.preset(
        preset,
        optim={"iterations": 2 * reps + 2},  # slack for steps skipped for too few matches in the sampled views
        guard={"enabled": False},
        refilter=sg,
        fan={"max_views": max_views},
        losses={"use_pc": sg},
        gd_scope=gd_scope,
    )
    tta_scene = TTAScene(scene=scene, view_names=names, pairs=tuple(pairs), images=images, target=target)
    result = run_tta(adapter, inputs, tta_scene, cfg, baseline=baseline)
    params = lora_parameters(adapter.module)
    rows = [r for r in result.history[1:] if r["skipped"] is None][:reps]
    if not rows:
        raise RuntimeError(f"bench_tta_cost: every measured {model} iteration was skipped: {result.history}")
    iters, refs = [], []
    for row in rows:
        views = json.loads(row["views"])
        ref = _reference(adapter, subset_inputs(inputs, views), params)
        iters.append({"views": views, "time_s": row["time_s"], "skipped": row["skipped"]})
        refs.append(ref)
    ratio2 = [it["time_s"] / r["fwd2_s"] for it, r in zip(iters, refs, strict=True)]
    return {
        "model": (model if sg else f"{model} (random weights)") + (", GD scope mvc_aux" if gd_scope != "mvc" else ""),
        "tta_preset": preset,
        "gd_scope": gd_scope,
        "backward_passes": 2 if gd_scope == "mvc_aux" else 3,
        "lora_r": cfg.lora.r,
        "lora_params": sum(p.numel() for p in params),
        "model_params": sum(p.numel() for p in adapter.module.parameters()) - sum(p.numel() for p in params),
        "input_hw": list(inputs.input_hw),
        "scene_views": inputs.n_views,
        "reps": len(rows),
        "iterations": iters,
        "references": refs,
        "tta_iter_s": C.median(it["time_s"] for it in iters),
        "fwd_s": C.median(r["fwd_s"] for r in refs),
        "fwd1_s": C.median(r["fwd1_s"] for r in refs),
        "fwd2_s": C.median(r["fwd2_s"] for r in refs),
        "fwd3_s": C.median(r["fwd3_s"] for r in refs),
        "ratio_vs_fwd2": C.median(ratio2),
        "ratio_vs_fwd3": C.median(it["time_s"] / r["fwd3_s"] for it, r in zip(iters, refs, strict=True)),
        "skipped_iterations": sum(r["skipped"] is not None for r in result.history[1:]),
        "refilter": cfg.refilter,
        "losses": list(cfg.losses.enabled()),
        "timings_warmup_s": result.history[0]["time_s"] if result.history else None,
        "peak_rss_mib": C.peak_rss_mib(),
        "torch_threads": threads,
    }


def measure_isolated(work: Path, scene: str, model: str, **options: Any) -> dict[str, Any]:
    """:func:`measure_case` (the same arguments) in a fresh spawned process (its own peak RSS)."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(measure_case, (work, scene, model), options)


def table(cases: list[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    headers = [
        "model",
        "input",
        "views/iter",
        "TTA iter s",
        "fwd s",
        "fwd+1bwd s",
        "fwd+2bwd s",
        "fwd+3bwd s",
        "TTA / (fwd+2bwd)",
        f"<= {TARGET_RATIO}",
        "TTA / (fwd+3bwd)",
        "peak RSS MiB",
    ]
    rows = []
    for c in cases:
        views = C.median(len(it["views"]) for it in c["iterations"])
        rows.append(
            [
                c["model"],
                "x".join(map(str, c["input_hw"])),
                C.fmt(views, 0),
                C.fmt(c["tta_iter_s"]),
                C.fmt(c["fwd_s"]),
                C.fmt(c["fwd1_s"]),
                C.fmt(c["fwd2_s"]),
                C.fmt(c["fwd3_s"]),
                C.fmt(c["ratio_vs_fwd2"], 2),
                "yes" if c["ratio_vs_fwd2"] <= TARGET_RATIO else "NO",
                C.fmt(c["ratio_vs_fwd3"], 2),
                C.fmt(c["peak_rss_mib"], 0),
            ]
        )
    return headers, rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="sg-tiny only, 2 reps")
    parser.add_argument("--reps", type=int, default=4)
    parser.add_argument("--views", type=int, default=6, help="views per TTA iteration (FAN max_views)")
    parser.add_argument("--da3-long-side", type=int, default=224)
    parser.add_argument("--work", type=Path, default=C.CACHE / "tta_cost")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    threads = C.pin_threads(1)
    reps = 2 if args.small else args.reps
    t0 = time.perf_counter()
    scene, work = prepare_scene(args.work)
    cases = [measure_isolated(work, scene, "sg-tiny", reps=reps, max_views=args.views)]
    if not args.small:
        cases.append(measure_isolated(work, scene, "sg-tiny", reps=reps, max_views=args.views, gd_scope="mvc_aux"))
        cases.append(
            measure_isolated(work, scene, "da3-small", reps=reps, max_views=args.views, long_side=args.da3_long_side)
        )
    wall = time.perf_counter() - t0
    headers, rows = table(cases)
    C.print_table(
        f"bench_tta_cost: one TTA iteration vs forward + backward on the same views ({reps} reps, 1 thread)",
        headers,
        rows,
    )
    head = {
        "benchmark": "bench_tta_cost",
        "small": args.small,
        "seeds": {"scene": "data/sample_scene (SyntheticSceneConfig preset demo, seed 2)", "tta_seed": 0},
        "config": {
            "max_views_per_iteration": args.views,
            "reps": reps,
            "warmup_iterations": 1,
            "da3_long_side": args.da3_long_side,
            "torch_threads": threads,
            "target_ratio": TARGET_RATIO,
        },
    }
    return C.write_result("bench_tta_cost", head, {"cases": cases}, wall_s=wall, out=args.out)


if __name__ == "__main__":
    sys.exit(main())
