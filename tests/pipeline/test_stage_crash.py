"""Crash safety and concurrency of stage outputs, with real subprocesses.

A writer (``stage_worker.py``) is SIGKILLed at seeded points: at the N-th executed line of the
stage code (anywhere in writing, fsyncing, marker or rename), just before and just after the
rename into place, and in the middle of a resumable stage. After every kill the final directory
is either absent or complete (never partial), and the next run produces byte-identical outputs
to an uninterrupted run, with no leftovers. Two concurrent writers are serialised by the lock.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import stage_worker as W

from selfgeom.pipeline import store
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.lock import scene_lock

WORKER = Path(W.__file__).resolve()
SEED = 7  # the worker's default seed


def spawn(root: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, str(WORKER), str(root), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc: subprocess.Popen[str]) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


def snapshot(stage_dir: Path) -> dict[str, bytes]:
    """Every output file's bytes (the marker holds timestamps and is compared by key instead)."""
    return {
        str(p.relative_to(stage_dir)): p.read_bytes()
        for p in sorted(stage_dir.rglob("*"))
        if p.is_file() and p.name != "_SUCCESS.json"
    }


def leftovers(layout: RunLayout) -> list[str]:
    return sorted(p.name for p in layout.scene_dir(W.SCENE).iterdir() if p.name.startswith(".") and p.name != ".lock")


def run_predict(root: Path, value: int = 1, overwrite: bool = False) -> store.StageResult:
    layout = RunLayout(root)
    key = W.stage_key(value)
    return store.run_stage(layout, W.SCENE, "predict", key, W.write_predict(layout, key, SEED), overwrite=overwrite)


def run_adapt(root: Path) -> tuple[store.StageResult, int, bool]:
    layout = RunLayout(root)
    with scene_lock(layout, W.SCENE) as lock:
        return W.run_resumable(layout, W.stage_key(1, "adapt"), SEED, lock)


@dataclass
class Reference:
    predict: dict[str, bytes]
    adapt: dict[str, bytes]
    stale_root: Path  # holds a complete output of another key (value 2)
    done_root: Path  # holds the complete output of value 1
    phases: dict[str, dict[str, tuple[int, int]]]  # scenario -> phase -> executed-line range
    adapt_lines: int


# Phases of run_stage in execution order, each starting at the first line of a function.
# "rename" runs from the start of _publish to the fsync of the scene directory that follows
# the rename into place; "published" is everything after it (removing the old output etc.).
PHASES = {"check": "_prepare", "write": "write", "seal": "_seal", "rename": "_publish", "published": "fsync_dir"}
STALE_PHASES = {"discard": "_discard", "write": "write", "seal": "_seal", "rename": "_publish"}


@pytest.fixture(scope="module")
def ref(tmp_path_factory: pytest.TempPathFactory) -> Reference:
    base = tmp_path_factory.mktemp("reference")
    # Count lines as a fresh worker process executes them: nothing cached yet.
    store._versions.cache_clear()
    with W.LineTrace(None) as fresh:
        res = run_predict(base / "fresh")
    assert not res.skipped and res.key == W.stage_key(1).digest
    run_predict(base / "stale", value=2)
    shutil.copytree(base / "stale", base / "stale-probe")
    store._versions.cache_clear()
    with W.LineTrace(None) as stale:
        run_predict(base / "stale-probe")
    store._versions.cache_clear()
    with W.LineTrace(None) as adapt:
        ares, written, resumed = run_adapt(base / "adapt")
    assert (written, resumed) == (len(W.NAMES), False)
    return Reference(
        predict=snapshot(res.path),
        adapt=snapshot(ares.path),
        stale_root=base / "stale",
        done_root=base / "fresh",
        phases={"fresh": fresh.phase_ranges(PHASES), "stale": stale.phase_ranges(STALE_PHASES)},
        adapt_lines=adapt.lines,
    )


def assert_never_partial(layout: RunLayout, stage: str, allowed_keys: set[str]) -> None:
    """What a reader can see after a kill: no output, or a complete one (marker last)."""
    out = layout.stage_dir(W.SCENE, stage)  # type: ignore[arg-type]
    if out.exists():
        marker = store.read_marker(layout, W.SCENE, stage)  # type: ignore[arg-type]
        assert marker is not None and marker.key in allowed_keys


def test_reference_is_deterministic(ref: Reference, tmp_path: Path) -> None:
    assert snapshot(run_predict(tmp_path).path) == ref.predict
    assert len(ref.predict) > 20  # parquet, json and zarr chunks/metadata


def test_sigkill_at_seeded_points_then_recover(ref: Reference, tmp_path: Path) -> None:
    # One seeded random line inside each phase: checking/discarding the old output, the stage's
    # own writes, fsync + marker, and the clean-up after the rename (the rename itself is
    # hit exactly by test_sigkill_around_the_rename_into_place).
    rng = np.random.default_rng(20261213)
    plan = []  # (scenario, phase, kill line)
    for scenario, phases in (
        ("fresh", ("check", "write", "seal", "published")),
        ("stale", ("discard", "write", "seal")),
    ):
        for phase in phases:
            lo, hi = ref.phases[scenario][phase]
            margin = (hi - lo) // 10  # stay clear of the phase edges
            plan.append((scenario, phase, int(rng.integers(lo + margin, hi - margin))))
    procs = []
    for scenario, _, line in plan:
        root = tmp_path / f"{scenario}-{line}"
        if scenario == "stale":
            shutil.copytree(ref.stale_root, root)
        procs.append((root, spawn(root, "--kill-line", str(line))))
    keys = {W.stage_key(1).digest, W.stage_key(2).digest}
    for (root, proc), (scenario, phase, line) in zip(procs, plan, strict=True):
        rc, _, err = finish(proc)
        assert rc == -signal.SIGKILL, f"{scenario} kill at line {line} ({phase}) did not happen: rc={rc} {err}"
        layout = RunLayout(root)
        assert_never_partial(layout, "predict", keys)
        res = run_predict(root)
        assert res.skipped == (phase == "published"), f"{scenario} {phase}: only a kill after the rename is complete"
        assert snapshot(res.path) == ref.predict, f"{scenario} kill at line {line} ({phase}): outputs differ"
        assert store.is_complete(layout, W.SCENE, "predict", W.stage_key(1))
        assert leftovers(layout) == []


@pytest.mark.parametrize(("point", "published"), [("before:2", False), ("after:2", True)])
def test_sigkill_around_the_rename_into_place(ref: Reference, tmp_path: Path, point: str, published: bool) -> None:
    # An overwrite moves the current output aside (rename 1), then renames the new one in (rename 2).
    root = tmp_path / "root"
    shutil.copytree(ref.done_root, root)
    rc, _, err = finish(spawn(root, "--overwrite", "--kill-rename", point))
    assert rc == -signal.SIGKILL, err
    layout = RunLayout(root)
    names = leftovers(layout)
    assert any(".old-" in n for n in names)
    assert layout.stage_dir(W.SCENE, "predict").exists() == published
    assert any(".tmp-" in n for n in names) != published
    assert_never_partial(layout, "predict", {W.stage_key(1).digest})
    res = run_predict(root)
    assert res.skipped == published
    assert snapshot(res.path) == ref.predict and leftovers(layout) == []


def test_sigkill_in_a_resumable_stage_then_resume(ref: Reference, tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    lines = [int(ref.adapt_lines * q) for q in (rng.uniform(0.2, 0.5), rng.uniform(0.6, 0.95))]
    jobs = [
        ("views", tmp_path / "views", spawn(tmp_path / "views", "--scenario", "resumable", "--kill-after-views", "3"))
    ]
    jobs += [
        (
            f"line {n}",
            tmp_path / f"line-{n}",
            spawn(tmp_path / f"line-{n}", "--scenario", "resumable", "--kill-line", str(n)),
        )
        for n in lines
    ]
    adapt_key = W.stage_key(1, "adapt").digest
    for label, root, proc in jobs:
        rc, _, err = finish(proc)
        assert rc == -signal.SIGKILL, f"{label}: {err}"
        layout = RunLayout(root)
        assert_never_partial(layout, "adapt", {adapt_key})
        res, written, resumed = run_adapt(root)
        if label == "views":
            assert resumed and written == len(W.NAMES) - 3  # the 3 finished views were kept
        assert snapshot(res.path) == ref.adapt, f"{label}: resumed output differs"
        assert leftovers(layout) == [] and not layout.stage_partial(W.SCENE, "adapt").exists()


def _wait_for(path: Path, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert time.monotonic() - t0 < timeout_s, f"{path} never appeared"
        time.sleep(0.01)


def test_concurrent_writers_wait_or_fail(ref: Reference, tmp_path: Path) -> None:
    # The first writer of each scene holds the lock, inside its write_fn, until released.
    roots = {mode: tmp_path / mode for mode in ("wait", "fail")}
    flag = {mode: {e: tmp_path / f"{mode}.{e}" for e in ("writing", "release", "started")} for mode in roots}
    first = {
        mode: spawn(root, "--writing-file", str(flag[mode]["writing"]), "--hold-until", str(flag[mode]["release"]))
        for mode, root in roots.items()
    }
    for mode in roots:
        _wait_for(flag[mode]["writing"])
    second = {
        mode: spawn(root, "--lock-mode", mode, "--started-file", str(flag[mode]["started"]))
        for mode, root in roots.items()
    }

    # fail: the second gives up at once and names the holder, while the first is still writing.
    rc_b, _, err_b = finish(second["fail"])
    assert rc_b == 3 and f"locked by pid {first['fail'].pid}" in err_b, err_b
    flag["fail"]["release"].write_text("go")
    rc_a, _, err_a = finish(first["fail"])
    assert rc_a == 0, err_a

    # wait: the second is blocked on the lock until the first has published, then skips.
    _wait_for(flag["wait"]["started"])
    time.sleep(0.5)
    flag["wait"]["release"].write_text("go")
    rc_a, out_a, err_a = finish(first["wait"])
    rc_b, out_b, err_b = finish(second["wait"])
    assert rc_a == 0 and rc_b == 0, err_a + err_b
    a, b = json.loads(out_a), json.loads(out_b)
    assert (a["skipped"], b["skipped"]) == (False, True)
    assert b["elapsed_s"] >= 0.25  # it did wait for the lock (released 0.5 s after it started)
    assert a["key"] == b["key"] == W.stage_key(1).digest

    for root in roots.values():
        layout = RunLayout(root)
        assert snapshot(layout.stage_dir(W.SCENE, "predict")) == ref.predict
        assert leftovers(layout) == []
