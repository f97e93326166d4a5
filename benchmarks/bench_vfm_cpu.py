"""The official architectures through every stage on the CPU: ``selfgeom run`` per model and input size, peak RSS per stage.

Models: ``da3-small`` … ``da3-giant`` always, ``vggt`` and ``pi3`` when their git-only packages are
importable (skipped otherwise). Weights: random, in each model's hub format (``model.safetensors``,
plus DA3's ``config.json``), written once under ``--work``/ckpt from the adapter's own network
(memory and time do not depend on the values). A random network leaves some outputs degenerate, which
would stop a stage with its typed error before the stage's memory is measured, so those output layers
are set to plain values (a real checkpoint needs none of this):

- VGGT: the camera head's last layer x 0.01, its bias a unit quaternion and a field of view of ~1 rad
  (added in each of the head's 4 refinement steps); a random head gives a zero field of view.
- DA3: the camera decoder's quaternion and field-of-view layers x 0.01, biases the identity rotation
  (xyzw) and ~1 rad; a random decoder gives a focal of ~1e8 px.
- π3: the point head's weights x 0.001, its bias a ray ramp inside each 14 px patch (x/z and y/z rise
  1/500 per pixel, log z = 0): the intrinsics fit from random local points is often negative; the
  camera head's rotation layer x 0.01 with the identity as bias (random 9D rotations turn the views
  apart). Even so the random π3 cameras do not fit the matches within COLMAP's limits (0 or 1 point at
  252 px: the typed ``ExportDegenerateError``), so π3's export runs with loose limits
  (:data:`EXPORT_OPTIONS`: 1000 px reprojection, 20 deg angular error, 0.01 deg triangulation angle).

Scene: three views of fountain-P11 (``../shared/data/real``, 0000-0002), centre-cropped to 4:3 and
resized to 640x480 (LANCZOS). Command per model and size (``--sizes``: ``default``, the adapter's own
input size, and ``252``, ``--model-options long_side=252``)::

    selfgeom -v run SCENE --work-dir RUN --model M --weights CKPT --preset paper
        --adapt.tta.optim.iterations 2 --export.colmap.min-points 5 --torch-threads T [EXPORT_OPTIONS]

(the paper preset's LoRA r = 64 and three backward passes per step; export's minimum point count
lowered: random cameras triangulate few points). Recorded per run: each stage's state, seconds and
peak RSS from the scene's ``run.json``, the process's maximum RSS (``wait4``), the CPU allocator
settings the run applied, and the adapt stage's iterations. Goal (issue #19): adapt at the default
size within 12 GB. ``--collect`` runs nothing and reads the ``run.json`` of runs already under
``--work``/runs (named ``<model>-<size>``), e.g. ones started by hand with the same command.

Runtime on the 2-core CPU: minutes per DA3-small/base run, about 5 min for VGGT at 252, 50-80 min
for π3 / VGGT / DA3-giant at their default sizes. Writes ``benchmarks/results/bench_vfm_cpu.json``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

DA3_MODELS = ("da3-small", "da3-base", "da3-large", "da3-giant")
MODELS = ("vggt", "pi3", *DA3_MODELS)
PACKAGES = {"vggt": "vggt", "pi3": "pi3"}
SIZES = ("default", "252")
SCENE_VIEWS = ("0000", "0001", "0002")
GOAL_GB = 12.0
EXPORT_OPTIONS = {
    "pi3": [
        "--export.colmap.max-reproj-px", "1000", "--export.colmap.start-reproj-px", "1000",
        "--export.colmap.max-angle-error-deg", "20", "--export.colmap.min-tri-angle-deg", "0.01",
    ],
}  # fmt: skip
"""Export limits per model where the random cameras need looser ones (see the module docstring)."""
STAGES = ("baseline", "adapt", "predict", "export", "evaluate")


def _scene(root: Path, real: Path) -> Path:
    from PIL import Image

    out = root / "scene" / "images"
    if all((out / f"{v}.jpg").is_file() for v in SCENE_VIEWS):
        return out.parent
    out.mkdir(parents=True, exist_ok=True)
    for v in SCENE_VIEWS:
        im = Image.open(real / "fountain-P11" / "images" / f"{v}.jpg")
        w, h = im.size
        tw = min(w, round(h * 4 / 3))
        th = round(tw * 3 / 4)
        box = ((w - tw) // 2, (h - th) // 2, (w - tw) // 2 + tw, (h - th) // 2 + th)
        im.crop(box).resize((640, 480), Image.LANCZOS).save(out / f"{v}.jpg", quality=95)
    return out.parent


def _plain_outputs(model: str, adapter: Any) -> None:
    """Set the output layers that a random network leaves degenerate (see the module docstring)."""
    import torch

    net = adapter.module
    with torch.no_grad():
        if model == "vggt":
            fc2 = net.camera_head.pose_branch.fc2
            fc2.weight.mul_(0.01)
            fc2.bias.mul_(0.01)
            fc2.bias[6] += 0.25  # w of xyzw
            fc2.bias[7:9] += 0.25
        elif model == "pi3":
            proj, p = net.point_head.proj, net.point_head.patch_size
            ramp = (torch.arange(p, dtype=torch.float32) - (p - 1) / 2) / 500
            bias = torch.zeros(3, p, p)
            bias[0], bias[1] = ramp[None, :], ramp[:, None]
            proj.weight.mul_(0.001)
            proj.bias.copy_(bias.reshape(-1))
            net.camera_head.fc_rot.weight.mul_(0.01)
            net.camera_head.fc_rot.bias.copy_(torch.eye(3).reshape(-1))
        else:
            (dec,) = [m for m in net.modules() if type(m).__name__ == "CameraDec"]
            dec.fc_qvec.weight.mul_(0.01)
            dec.fc_qvec.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0]))
            dec.fc_fov[0].weight.mul_(0.01)
            dec.fc_fov[0].bias.fill_(1.0)


def _checkpoint(root: Path, model: str) -> Path:
    import torch
    from safetensors.torch import save_file, save_model

    from selfgeom.models.registry import get_adapter

    out = root / "ckpt" / model
    if (out / "model.safetensors").is_file():
        return out
    adapter = get_adapter(model, random_init=True, device="cpu")
    _plain_outputs(model, adapter)
    out.mkdir(parents=True, exist_ok=True)
    if model in DA3_MODELS:  # the hub layout: "model."-prefixed keys, shared tensors once, config.json
        wrapper = torch.nn.Module()
        wrapper.model = adapter.module
        save_model(wrapper, str(out / "model.safetensors"))
        (out / "config.json").write_text(json.dumps({"model_name": model}))
    else:
        state = {k: v.detach().contiguous().clone() for k, v in adapter.module.state_dict().items()}
        save_file(state, str(out / "model.safetensors"))
    return out


def _command(scene: Path, run: Path, model: str, ckpt: Path, size: str, threads: int) -> list[str]:
    cmd = [
        sys.executable, "-m", "selfgeom", "-v", "run", str(scene), "--work-dir", str(run), "--model", model,
        "--weights", str(ckpt), "--preset", "paper", "--adapt.tta.optim.iterations", "2",
        "--export.colmap.min-points", "5", "--torch-threads", str(threads), *EXPORT_OPTIONS.get(model, []),
    ]  # fmt: skip
    return cmd + (["--model-options", f"long_side={size}"] if size != "default" else [])


def _launch(cmd: list[str], log: Path) -> tuple[int, float, float]:
    """Run ``cmd`` with its output in ``log``: (exit status, wall s, the child's maximum RSS in GB)."""
    t0 = time.monotonic()
    with log.open("w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=C.REPO)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage, unlike RUSAGE_CHILDREN
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait for it again
    return proc.returncode, time.monotonic() - t0, usage.ru_maxrss * 1024 / 1e9  # KiB on Linux


def _record(run: Path) -> dict[str, Any] | None:
    from selfgeom.artifacts.adapt import read_adapt_result
    from selfgeom.pipeline.layout import RunLayout
    from selfgeom.pipeline.scene import read_run_record

    layout = RunLayout(run)
    scenes = layout.scene_ids() if run.is_dir() else []
    data = read_run_record(layout, scenes[0]) if len(scenes) == 1 else None
    if data is None:
        return None
    stages = {
        name: {
            "state": r["state"],
            "seconds": r.get("seconds"),
            "peak_rss_gb": (r.get("memory") or {}).get("peak_rss_mb", 0) * 2**20 / 1e9 or None,
            "error": r.get("message"),
        }
        for name, r in data["stages"].items()
    }
    out: dict[str, Any] = {"stages": stages, "allocator": data.get("last_run", {}).get("allocator")}
    if stages.get("adapt", {}).get("state") in ("done", "skipped"):
        adapt = read_adapt_result(layout, scenes[0])
        out.update(iterations=adapt.iterations, best_iteration=adapt.best_iteration)
    return out


def _cell(stage: dict[str, Any] | None) -> str:
    if not stage:
        return "-"
    if stage["state"] not in ("done", "skipped"):
        return stage["state"]
    return f"{C.fmt(stage['peak_rss_gb'], 2)} / {C.fmt(stage['seconds'], 0)} s"


def table_rows(rows: list[dict[str, Any]]) -> tuple[list[str], list[list[Any]]]:
    """The headers and rows of the results table (also rendered by make_results)."""
    headers = ["model", "input", "every stage", "TTA iterations", *STAGES, f"adapt <= {GOAL_GB:g} GB"]
    table = [
        [
            r["model"],
            "long_side=252" if r["size"] == "252" else "default",
            "yes" if all(s["state"] in ("done", "skipped") for s in r["stages"].values()) else "no",
            r.get("iterations", "-"),
            *(_cell(r["stages"].get(s)) for s in STAGES),
            "yes" if r["adapt_within_goal"] else "no",
        ]
        for r in rows
    ]
    return headers, table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=SIZES)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--work", type=Path, default=C.CACHE / "bench_vfm_cpu")
    parser.add_argument("--real", type=Path, default=C.REPO.parent / "shared" / "data" / "real")
    parser.add_argument("--collect", action="store_true", help="read the runs already under --work/runs")
    parser.add_argument("--note", default=None, help="a remark on the runs, kept in the JSON and RESULTS.md")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    t0 = time.monotonic()
    scene = None if args.collect else _scene(args.work, args.real)
    rows, skipped = [], {}
    for model in args.models:
        package = PACKAGES.get(model)
        if package and importlib.util.find_spec(package) is None:
            skipped[model] = f"package {package!r} not installed (README: Foundation models)"
            continue
        for size in args.sizes:
            name = f"{model}-{size}"
            run = args.work / "runs" / name
            row: dict[str, Any] = {
                "model": model,
                "size": size,
                "run": name,
                "export_options": EXPORT_OPTIONS.get(model, []),
            }
            if not args.collect:
                assert scene is not None
                ckpt = _checkpoint(args.work, model)
                cmd = _command(scene, run, model, ckpt, size, args.threads)
                print(f"{name}: {' '.join(cmd[1:])}", flush=True)
                rc, wall, max_rss = _launch(cmd, args.work / f"{name}.log")
                row.update(exit_code=rc, wall_s=wall, process_max_rss_gb=max_rss)
            record = _record(run)
            if record is None:
                skipped[name] = "no run.json"
                continue
            row.update(record)
            adapt = record["stages"].get("adapt") or {}
            row["adapt_within_goal"] = adapt.get("state") == "done" and (adapt.get("peak_rss_gb") or 0) <= GOAL_GB
            rows.append(row)
    headers, table = table_rows(rows)
    C.print_table("selfgeom run on the CPU: peak RSS GB / seconds per stage", headers, table)
    for name, why in skipped.items():
        print(f"skipped {name}: {why}")
    head = {
        "benchmark": "bench_vfm_cpu",
        "command": C.python_cmd("bench_vfm_cpu.py", *(argv if argv is not None else sys.argv[1:])),
        "goal_gb": GOAL_GB,
        "collected": args.collect,
        **({"note": args.note} if args.note else {}),
    }
    return C.write_result(
        "bench_vfm_cpu", head, {"rows": rows, "skipped": skipped}, wall_s=time.monotonic() - t0, out=args.out
    )


if __name__ == "__main__":
    sys.exit(main())
