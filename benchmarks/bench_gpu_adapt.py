"""GPU per-scene adaptation time and peak memory of DA3-S/B/L/G, VGGT and π3, next to the paper's complexity table.

Not run in this session (no GPU was lent); ready to run on one CUDA device. Without CUDA it does
not measure anything: it writes ``benchmarks/results/bench_gpu_adapt.json`` with ``"ran": false``
and the reason, prints that, and exits with status 0 (``--device cpu`` is a dry run of the code path).

Models: the four DA3 sizes always (``depth-anything-3`` is a PyPI dependency of the adapters), VGGT
and π3 when their git-only packages are importable (listed as skipped otherwise). Each runs as
``get_adapter(model, device="cuda", precision=--precision)``: ``auto`` is the official inference
precision, bf16 autocast on CUDA for all six (:mod:`selfgeom.models.runtime`); ``fp32`` for
comparison.

Scene: synthetic suite seed 200100 (eval-indoor orbit) with ``--views`` 40 views rendered at
``--render`` 336x252 (4:3). Input resolution: each model's official loader, as the adapters use it:
DA3 ``--long-side`` 504 (504x378, the paper's resolution), VGGT 518 wide (518x392), π3 at most
255,000 pixels (574x434). 20,000 GT points (GT is not used here), cached under ``.cache/benchmarks``.
Matches, filter and target come from the pipeline's stages (RunConfig preset ``demo``: SIFT on the
CPU, the sg-tiny baseline for the filter; LightGlue would be the paper's matcher).

Per model (random weights: no checkpoint offline; time and memory do not depend on the weights):
:func:`selfgeom.tta.loop.run_tta` with TTA preset ``paper`` (LoRA r = alpha = 64 on the QKV
projections, EC-preserving GD, FAN 15 deg bins), guard hold-out off (the paper's setting), the
select_views target (GRV on the sg-tiny baseline), and — because random cameras make the
per-iteration re-filter reject every match and warp every pixel out of view (a NaN photometric
loss), which would skip each step before its backward passes — the re-filter and the photometric
loss off (MVC, EC, EDS, BDC; still three gradients). ``--iterations`` (default 5) measured
iterations; the first is a warm-up, the 50-iteration GDO time is extrapolated as
``50 x median(non-skipped iterations 2..n)``, stated in the output.
Init = the baseline forward of all views (chunks of ``--chunk-size`` views that each hold view 0,
as the baseline stage runs them) + the loop's init; FAN = the loop's sampler set-up.
Peak memory: ``torch.cuda.max_memory_allocated`` over the model's baseline forward and TTA
(reset per model). ``torch.backends.cuda.matmul.allow_tf32`` stays at torch's default.

Paper (Tab. complexity, ETH3D per-scene mean, one NVIDIA RTX PRO 6000 (Blackwell, 96 GB), up to 40
views): Init includes LightGlue matching + filtering, which here is the CPU pipeline (reported
separately, not in the GPU figures).

Runtime: scene preparation ~2-4 min on the CPU (40-view SIFT matching), then ~1-3 min of GPU per
model at 5 iterations; ``--models da3-small`` for a quick check.

Usage: ``python benchmarks/bench_gpu_adapt.py [--models da3-small ... vggt pi3] [--iterations 5]
[--views 40] [--precision auto|fp32|bf16]``. Prints a table and writes
``benchmarks/results/bench_gpu_adapt.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

DA3_MODELS = ("da3-small", "da3-base", "da3-large", "da3-giant")
MODELS = (*DA3_MODELS, "vggt", "pi3")
PACKAGES = {"vggt": "vggt", "pi3": "pi3"}
"""Models whose git-only package must be importable (else they are listed as skipped)."""
PAPER = {
    # model: (LoRA M params, Init, FAN, GDO, Total) minutes, ETH3D, RTX PRO 6000 (paper Tab. complexity)
    "vggt": (18.87, 0.30, 0.01, 2.98, 3.29),
    "pi3": (6.29, 0.31, 0.02, 1.61, 1.93),
    "da3-giant": (15.73, 0.26, 0.01, 1.37, 1.65),
    "da3-large": (6.29, 0.26, 0.01, 0.98, 1.25),
    "da3-base": (2.36, 0.26, 0.02, 0.39, 0.66),
    "da3-small": (1.18, 0.26, 0.02, 0.21, 0.49),
}
FULL_ITERATIONS = 50


def cuda_missing() -> str | None:
    """Why the benchmark cannot run here (None: a CUDA device is present)."""
    import torch

    if torch.cuda.is_available():
        return None
    return (
        f"no CUDA device (torch.cuda.is_available() is False, torch {torch.__version__}); run it on a GPU "
        "machine with a CUDA build of torch"
    )


def available_models(models: list[str]) -> tuple[list[str], dict[str, str]]:
    """``models`` whose packages are importable, and the others with the reason."""
    import importlib.util

    keep, skipped = [], {}
    for m in models:
        pkg = PACKAGES.get(m)
        if pkg is not None and importlib.util.find_spec(pkg) is None:
            skipped[m] = f"the git-only package {pkg!r} is not installed (see selfgeom.models.{pkg})"
        else:
            keep.append(m)
    return keep, skipped


def model_options(model: str, long_side: int) -> dict[str, Any]:
    """DA3 at ``long_side`` (the paper's 504); VGGT and π3 at their official loaders' sizes."""
    return {"long_side": long_side} if model in DA3_MODELS else {}


def prepare(work: Path, views: int, render_hw: tuple[int, int]) -> tuple[str, float]:
    """CPU stages ingest .. select_views of the 40-view scene; returns the scene id and their seconds."""
    from selfgeom.pipeline.config import RunConfig

    spec = {**C.synthetic_suite(1, n_views=views, width=render_hw[1], height=render_hw[0], gt_points=20_000)[0]}
    manifest = C.synthetic_manifest(spec)
    cfg = RunConfig.preset("demo").replace(work_dir=str(work))
    run = C.run_pipeline(cfg, manifest, ("ingest", "baseline", "match", "filter", "select_views"))
    if not run["ok"]:
        raise RuntimeError(f"bench_gpu_adapt: preparing the scene failed: {run['stages']}")
    return manifest.scene_id, run["wall_s"]


def measure(
    work: Path,
    scene: str,
    model: str,
    *,
    long_side: int,
    iterations: int,
    device: str = "cuda",
    precision: str = "auto",
    chunk_size: int = 64,
) -> dict[str, Any]:
    """Baseline forward + ``iterations`` TTA iterations of ``model`` on ``device`` (``cpu``: a dry run of
    the code path, peak memory then the process's peak RSS)."""
    import torch

    from selfgeom.artifacts.filter import read_filtered
    from selfgeom.artifacts.select_views import read_selected_views
    from selfgeom.models.lora import lora_parameters
    from selfgeom.models.registry import get_adapter
    from selfgeom.models.runtime import precision_name
    from selfgeom.pipeline.layout import RunLayout
    from selfgeom.stages.model_inputs import load_scene_inputs, match_pairs
    from selfgeom.tta.config import TTAConfig
    from selfgeom.tta.loop import predict_all_views, run_tta
    from selfgeom.tta.objectives import TTAScene

    layout = RunLayout(str(work))
    dev = torch.device(device)
    cuda = dev.type == "cuda"

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize(dev)

    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
    adapter = get_adapter(model, random_init=True, device=dev, precision=precision, **model_options(model, long_side))
    inputs, images, names = load_scene_inputs(layout, scene, adapter)
    inputs = type(inputs)(images=inputs.images.to(dev), original_hw=inputs.original_hw, input_hw=inputs.input_hw)
    sync()
    t0 = time.perf_counter()
    baseline = predict_all_views(adapter, inputs, chunk_size=chunk_size)
    sync()
    forward_s = time.perf_counter() - t0
    pairs = match_pairs(read_filtered(layout, scene), inputs.input_hw, inputs.original_hw)
    pairs = [type(p)(i=p.i, j=p.j, uv_i=p.uv_i.to(dev), uv_j=p.uv_j.to(dev), keep=p.keep.to(dev)) for p in pairs]
    # Random weights: random cameras make the re-filter reject every match and warp every pixel out of
    # view (NaN photometric loss), so each step would be skipped before its backward passes.
    cfg = TTAConfig.preset(
        "paper", optim={"iterations": iterations}, guard={"enabled": False}, refilter=False, losses={"use_pc": False}
    )
    target = read_selected_views(layout, scene).target
    tta_scene = TTAScene(scene=scene, view_names=names, pairs=tuple(pairs), images=images.to(dev), target=target)
    result = run_tta(adapter, inputs, tta_scene, cfg, baseline=baseline)
    sync()
    times = [r["time_s"] for r in result.history]
    done = [r["time_s"] for r in result.history[1:] if r["skipped"] is None]  # the first is a warm-up
    steady = C.median(done) if done else float("nan")
    t = result.timings
    init_s = forward_s + t["init_s"]
    gdo_50 = steady * FULL_ITERATIONS
    out = {
        "model": f"{model} (random weights)",
        "precision": precision_name(adapter.autocast_dtype),
        "input_hw": list(inputs.input_hw),
        "views": inputs.n_views,
        "lora_params_m": sum(p.numel() for p in lora_parameters(adapter.module)) / 1e6,
        "baseline_forward_s": forward_s,
        "loop_timings": t,
        "iteration_s": times,
        "views_per_iteration": [len(json.loads(r["views"])) for r in result.history],
        "skipped": [r["skipped"] for r in result.history],
        "steady_iteration_s": steady,
        "init_s": init_s,
        "fan_s": t["fan_s"],
        "gdo_50_extrapolated_s": gdo_50,
        "total_50_extrapolated_s": init_s + t["fan_s"] + gdo_50,
        "peak_memory_gib": torch.cuda.max_memory_allocated(dev) / 2**30 if cuda else C.peak_rss_mib() / 1024,
        "measured_iterations": len(times),
    }
    del adapter, baseline, result
    if cuda:
        torch.cuda.empty_cache()
    return out


def not_run(reason: str, args: argparse.Namespace, skipped: dict[str, str]) -> dict[str, Any]:
    """The JSON of a run that measured nothing."""
    return {
        "benchmark": "bench_gpu_adapt",
        "ran": False,
        "reason": reason,
        "models_requested": list(args.models),
        "models_skipped": skipped,
        "machine": C.machine_record(),
        "paper": _paper(),
    }


def _paper() -> dict[str, dict[str, float]]:
    return {
        m: dict(zip(("lora_m", "init_min", "fan_min", "gdo_min", "total_min"), v, strict=True))
        for m, v in PAPER.items()
    }


def table_rows(
    cases: Sequence[Mapping[str, Any]], paper: Mapping[str, Mapping[str, float]]
) -> tuple[list[str], list[list[Any]]]:
    """The headers and rows of the results table (also rendered by make_results): minutes, beside the paper's."""
    headers = [
        "model", "precision", "input", "views", "LoRA M", "Init min", "FAN min", "GDO(50) min", "Total min",
        "paper GDO min", "paper Total min", "peak GiB",
    ]  # fmt: skip
    rows = []
    for c in cases:
        p = paper.get(c["model"].split(" ")[0], {})
        rows.append(
            [
                c["model"],
                c.get("precision", "fp32"),
                "x".join(map(str, c["input_hw"])),
                c["views"],
                C.fmt(c["lora_params_m"], 2),
                *(C.fmt(c[k] / 60, 3) for k in ("init_s", "fan_s")),
                *(C.fmt(c[k] / 60, 2) for k in ("gdo_50_extrapolated_s", "total_50_extrapolated_s")),
                *(C.fmt(p.get(k, float("nan")), 2) for k in ("gdo_min", "total_min")),
                C.fmt(c["peak_memory_gib"], 1),
            ]
        )
    return headers, rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--views", type=int, default=40)
    parser.add_argument("--long-side", type=int, default=504, help="DA3's input long side")
    parser.add_argument("--render", type=int, nargs=2, default=(252, 336), metavar=("H", "W"))
    parser.add_argument("--device", default="cuda", help="cpu: a dry run of the code path (no timing claims)")
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    parser.add_argument("--chunk-size", type=int, default=64, help="views per baseline forward")
    parser.add_argument("--work", type=Path, default=C.CACHE / "gpu_adapt")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    import torch

    models, skipped = available_models(list(args.models))
    missing = cuda_missing() if args.device.startswith("cuda") else None
    if missing is not None or not models:
        reason = missing or f"none of the requested models can be built: {skipped}"
        path = C.write_json("bench_gpu_adapt", not_run(reason, args, skipped), args.out)
        print(f"bench_gpu_adapt: not run: {reason}; wrote {path}")
        return 0

    threads = C.pin_threads(4)
    t0 = time.perf_counter()
    scene, prep_s = prepare(args.work, args.views, tuple(args.render))
    cases = [
        measure(
            args.work, scene, m, long_side=args.long_side, iterations=args.iterations, device=args.device,
            precision=args.precision, chunk_size=args.chunk_size,
        )
        for m in models
    ]  # fmt: skip
    device_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu (dry run)"
    headers, rows = table_rows(cases, _paper())
    C.print_table(
        f"bench_gpu_adapt on {device_name}: minutes, GDO extrapolated from "
        f"{args.iterations} iterations to {FULL_ITERATIONS}",
        headers,
        rows,
    )
    if skipped:
        print(f"skipped: {skipped}")
    head = {
        "benchmark": "bench_gpu_adapt",
        "ran": True,
        "seeds": [C.BENCH_SEED0],
        "config": {
            "views": args.views,
            "long_side": args.long_side,
            "render_hw": list(args.render),
            "iterations_measured": args.iterations,
            "iterations_extrapolated": FULL_ITERATIONS,
            "precision": args.precision,
            "chunk_size": args.chunk_size,
            "tta_preset": "paper (re-filter and photometric loss off: random weights)",
            "holdout": False,
            "torch_threads": threads,
        },
        "device": device_name,
        "models_skipped": skipped,
        "cpu_prepare_s": prep_s,
    }
    data = {"paper": _paper(), "cases": cases}
    return C.write_result("bench_gpu_adapt", head, data, wall_s=time.perf_counter() - t0, out=args.out)


if __name__ == "__main__":
    sys.exit(main())
