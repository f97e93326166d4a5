"""A realistic stage writer for crash and concurrency tests, run as a subprocess (or imported).

It writes a Parquet matches table, a Zarr per-view group and a JSON file, all determined by the
seed, through ``run_stage`` (stage ``predict``) or through ``open_resumable`` (stage ``adapt``,
one view at a time). Fault injection, all optional:

- ``--kill-line N``: SIGKILL itself at the N-th executed line of selfgeom's pipeline/schemas code
  or of this file, counted from the start of the stage call (``--count-lines`` reports the total);
- ``--kill-rename before:K|after:K``: SIGKILL just before/after the K-th ``os.rename`` call;
- ``--kill-after-views K``: (resumable) SIGKILL after writing K views.

Prints one JSON line: ``{"key", "skipped", "lines", "views_written", "elapsed_s"}``.
Exit code 3: LockedError.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

import selfgeom
from selfgeom.errors import LockedError
from selfgeom.pipeline import store
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.lock import scene_lock
from selfgeom.schemas import artifacts as A

SCENE = "crash-scene"
NAMES = [f"view{i:02d}.png" for i in range(6)]
H, W = 12, 16
_PKG = str(Path(selfgeom.__file__).resolve().parent)
_TRACED = (os.path.join(_PKG, "pipeline"), os.path.join(_PKG, "schemas"), str(Path(__file__).resolve()))


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def stage_key(value: int, stage: str = "predict") -> store.StageKey:
    return store.make_stage_key(stage, "test-1", {"value": value, "views": len(NAMES)})  # type: ignore[arg-type]


def view_data(seed: int, i: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([seed, i])
    depth = rng.uniform(0.5, 8.0, (H, W))
    pose = np.eye(4)
    pose[:3, 3] = rng.normal(size=3)
    K = np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]])
    return {"depth": depth, "conf": rng.random((H, W)), "K": K, "cam_from_world": pose}


def matches(seed: int) -> pa.Table:
    rng = np.random.default_rng(seed)
    n = 500
    i0 = rng.integers(0, len(NAMES) - 1, n)
    i1 = np.minimum(i0 + 1 + rng.integers(0, 2, n), len(NAMES) - 1)
    return pa.table(
        {
            "scene": [SCENE] * n,
            "pair": i0 * len(NAMES) + i1,
            "image0": [NAMES[i] for i in i0],
            "image1": [NAMES[i] for i in i1],
            "idx0": rng.integers(0, 1000, n),
            "idx1": rng.integers(0, 1000, n),
            "x0": rng.uniform(0, W - 1, n),
            "y0": rng.uniform(0, H - 1, n),
            "x1": rng.uniform(0, W - 1, n),
            "y1": rng.uniform(0, H - 1, n),
            "score": rng.random(n),
            "inlier": rng.random(n) > 0.3,
        }
    )


def _wait_for_file(path: Path, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{path} did not appear")
        time.sleep(0.01)


def write_predict(
    layout: RunLayout,
    key: store.StageKey,
    seed: int,
    writing_file: Path | None = None,
    hold_until: Path | None = None,
) -> Callable[[Path], dict[str, float]]:
    """The stage's write_fn; it announces itself in ``writing_file`` and waits for ``hold_until``."""

    def write(out: Path) -> dict[str, float]:
        if writing_file is not None:
            writing_file.write_text("writing")
        if hold_until is not None:
            _wait_for_file(hold_until)
        A.write_table(
            layout.stage_file(SCENE, "predict", "pairs.parquet", within=out),
            matches(seed),
            kind="matches",
            stage_key=key.digest,
            config_json=key.config_json,
        )
        va = A.create_view_arrays(
            layout.predictions(SCENE, within=out),
            A.PREDICTIONS,
            len(NAMES),
            H,
            W,
            image_names=NAMES,
            stage_key=key.digest,
        )
        for i in range(len(NAMES)):
            A.write_view(va, i, **view_data(seed, i))
        A.atomic_write_bytes(
            layout.stage_file(SCENE, "predict", "summary.json", within=out),
            json.dumps({"seed": seed, "views": NAMES}).encode(),
        )
        return {"inner_s": 0.0}

    return write


def run_resumable(
    layout: RunLayout, key: store.StageKey, seed: int, lock: Any, kill_after_views: int | None = None
) -> tuple[store.StageResult, int, bool]:
    """The TTA-style long stage: returns (result, views written by this call, resumed)."""
    work = store.open_resumable(layout, SCENE, "adapt", key, lock=lock)
    if work.skipped:
        assert work.result is not None
        return work.result, 0, False
    va = A.create_view_arrays(
        layout.stage_file(SCENE, "adapt", "views.zarr", within=work.dir),
        A.PREDICTIONS,
        len(NAMES),
        H,
        W,
        image_names=NAMES,
        stage_key=key.digest,
        exists="resume",
    )
    written = 0
    done = va.done_mask()
    for i in range(len(NAMES)):
        if done[i]:
            continue
        A.write_view(va, i, **view_data(seed, i))
        written += 1
        if kill_after_views == written:
            _die()
    A.write_table(
        layout.stage_file(SCENE, "adapt", "pairs.parquet", within=work.dir),
        matches(seed),
        kind="matches",
        stage_key=key.digest,
        config_json=key.config_json,
    )
    return work.finalize(), written, work.resumed


class LineTrace:
    """Counts executed lines in the traced files (``functions[k]``: the function of line k+1);
    optionally SIGKILLs at line ``kill_at``."""

    def __init__(self, kill_at: int | None) -> None:
        self.kill_at, self.lines = kill_at, 0
        self.functions: list[str] = []

    def _local(self, frame: Any, event: str, arg: Any) -> Any:
        if event == "line":
            self.lines += 1
            if self.kill_at is not None and self.lines >= self.kill_at:
                _die()
            self.functions.append(frame.f_code.co_name)
        return self._local

    def phase_ranges(self, starts: dict[str, str]) -> dict[str, tuple[int, int]]:
        """1-based line ranges ``[start, next start)`` of consecutive phases; a phase starts at the
        first line executed in the named function after the previous phase's start."""
        firsts: list[tuple[str, int]] = []
        pos = 0
        for phase, fn in starts.items():
            pos = self.functions.index(fn, pos) + 1
            firsts.append((phase, pos))
        ends = [first for _, first in firsts[1:]] + [self.lines + 1]
        return {phase: (first, end) for (phase, first), end in zip(firsts, ends, strict=True)}

    def _global(self, frame: Any, event: str, arg: Any) -> Any:
        code = frame.f_code
        # _NoPandas.find_spec runs on every import lookup; it is not stage code.
        return self._local if code.co_filename.startswith(_TRACED) and code.co_name != "find_spec" else None

    def __enter__(self) -> LineTrace:
        sys.settrace(self._global)
        return self

    def __exit__(self, *exc: object) -> None:
        sys.settrace(None)


def _patch_rename(spec: str) -> None:
    when, k = spec.split(":")
    real, calls = os.rename, [0]

    def rename(src: Any, dst: Any) -> None:
        calls[0] += 1
        if when == "before" and calls[0] == int(k):
            _die()
        real(src, dst)
        if when == "after" and calls[0] == int(k):
            _die()

    os.rename = rename  # type: ignore[assignment]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("--scenario", choices=["run", "resumable"], default="run")
    p.add_argument("--value", type=int, default=1)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--lock-mode", choices=["wait", "fail"], default="wait")
    p.add_argument("--lock-timeout", type=float, default=60.0)
    p.add_argument("--started-file", type=Path, help="written just before the stage call")
    p.add_argument("--writing-file", type=Path, help="written when the stage starts writing")
    p.add_argument("--hold-until", type=Path, help="the stage keeps writing until this file exists")
    p.add_argument("--kill-line", type=int)
    p.add_argument("--kill-rename")
    p.add_argument("--kill-after-views", type=int)
    args = p.parse_args(argv)
    layout = RunLayout(args.root)
    if args.kill_rename:
        _patch_rename(args.kill_rename)
    if args.started_file is not None:
        args.started_file.write_text("started")
    t0 = time.monotonic()
    try:
        with LineTrace(args.kill_line) as trace:
            if args.scenario == "run":
                key = stage_key(args.value)
                res = store.run_stage(
                    layout,
                    SCENE,
                    "predict",
                    key,
                    write_predict(layout, key, args.seed, args.writing_file, args.hold_until),
                    overwrite=args.overwrite,
                    lock_mode=args.lock_mode,
                    lock_timeout_s=args.lock_timeout,
                )
                written = None
            else:
                key = stage_key(args.value, "adapt")
                with scene_lock(layout, SCENE, mode=args.lock_mode, timeout_s=args.lock_timeout) as lock:
                    res, written, _ = run_resumable(layout, key, args.seed, lock, args.kill_after_views)
    except LockedError as exc:
        print(str(exc), file=sys.stderr)
        return 3
    out = {
        "key": res.key,
        "skipped": res.skipped,
        "lines": trace.lines,
        "views_written": written,
        "elapsed_s": time.monotonic() - t0,
    }
    print(json.dumps(out))
    return 0


class _NoPandas:
    """pyarrow imports pandas (about 1 s) just to check argument types; the worker never needs it."""

    def find_spec(self, name: str, path: Any, target: Any = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(name)


if __name__ == "__main__":
    sys.meta_path.insert(0, _NoPandas())
    sys.exit(main())
