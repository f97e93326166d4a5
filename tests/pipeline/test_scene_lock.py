"""The per-scene lock: fail or wait by option, names its holder, released when the holder dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from selfgeom.errors import ConfigError, LockedError
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.lock import read_lock_owner, scene_lock

SCENE = "locked-scene"

HOLDER = """
import sys, time
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.lock import scene_lock
with scene_lock(RunLayout(sys.argv[1]), sys.argv[2], mode="fail"):
    print("held", flush=True)
    time.sleep(120)
"""


def test_fail_names_the_holder_and_the_lock_dies_with_it(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path), SCENE], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        owner = read_lock_owner(layout, SCENE)
        assert owner is not None and owner["pid"] == proc.pid
        with pytest.raises(LockedError, match=f"locked by pid {proc.pid} on host"):
            with scene_lock(layout, SCENE, mode="fail"):
                pass
        t0 = time.monotonic()
        with pytest.raises(LockedError, match=f"still locked by pid {proc.pid}.*after waiting"):
            with scene_lock(layout, SCENE, mode="wait", timeout_s=0.3):
                pass
        assert 0.3 <= time.monotonic() - t0 < 30.0
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # The kernel released the flock with the process: no stale lock, no cleanup needed.
    with scene_lock(layout, SCENE, mode="fail") as lock:
        assert lock.held and read_lock_owner(layout, SCENE)["pid"] == os.getpid()  # type: ignore[index]
    assert read_lock_owner(layout, SCENE) is None  # cleared on release
    assert not lock.held


def test_wait_gets_the_lock_when_the_holder_releases(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    acquired, release = threading.Event(), threading.Event()

    def hold() -> None:
        with scene_lock(layout, SCENE, mode="fail"):
            acquired.set()
            release.wait(10)

    t = threading.Thread(target=hold)
    t.start()
    acquired.wait(10)
    t0 = time.monotonic()
    threading.Timer(0.3, release.set).start()
    with scene_lock(layout, SCENE, mode="wait", timeout_s=30, poll_s=0.02):
        waited = time.monotonic() - t0
    t.join()
    assert 0.3 <= waited < 30.0


def test_scenes_are_independent_and_modes_checked(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    with scene_lock(layout, "a", mode="fail"), scene_lock(layout, "b", mode="fail"), pytest.raises(LockedError):
        with scene_lock(layout, "a", mode="fail"):
            pass
    with pytest.raises(ConfigError, match="lock mode"):
        with scene_lock(layout, "a", mode="sometimes"):  # type: ignore[arg-type]
            pass
    assert layout.lock("a").exists()  # the lock file stays; only the flock matters
