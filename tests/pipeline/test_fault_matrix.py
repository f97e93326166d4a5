"""The fault-injection matrix of docs/faults.md: every fault ends in a typed error that names the file and
the fix (in ``run.json``, ``selfgeom status`` and the run's output), nothing published is lost, and a
rerun after the fix completes. SIGKILLs in every stage and concurrent runs are covered by
test_stage_crash.py, test_faults.py, tests/stages (adapt, export) and tests/tta (the TTA loop)."""

from __future__ import annotations

import builtins
import errno
import hashlib
import io
import json
import logging
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from selfgeom.cli import main
from selfgeom.errors import DiskFullError, PrefectStartupError, WorkDirNotWritableError
from selfgeom.pipeline.config import RunConfig, dataset_from_path
from selfgeom.pipeline.faults import typed_storage_error
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import read_run_record, run_batch
from selfgeom.pipeline.status import scene_status

SMOKE = ["--preset", "smoke", "--torch-threads", "1", "--retry-delay-s", "0"]


@pytest.fixture(autouse=True)
def narrow_terminal(monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "80")


def smoke(work: Path, dataset: Path, **changes) -> RunConfig:
    return RunConfig.preset(
        "smoke", work_dir=str(work), torch_threads=1, retry_delay_s=[0.0],
        dataset=dataset_from_path(dataset).to_dict(), **changes,
    )  # fmt: skip


def squash(text: str) -> str:
    """``text`` without whitespace (rich wraps long paths at any character)."""
    return "".join(text.split())


def tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` with its sha256 (what "nothing lost or changed" compares)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@contextmanager
def read_only(root: Path) -> Iterator[None]:
    """Writes below ``root`` fail with EROFS, as on a read-only mount (root ignores permission bits)."""
    root = root.resolve()

    def inside(path) -> bool:
        try:
            Path(os.path.abspath(os.fspath(path))).relative_to(root)
        except (TypeError, ValueError):
            return False
        return True

    def refuse(path) -> None:
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))

    real = {
        "open": builtins.open, "os_open": os.open, "mkdir": os.mkdir, "rename": os.rename,
        "replace": os.replace, "unlink": os.unlink, "rmdir": os.rmdir,
    }  # fmt: skip
    writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC

    def open_(file, mode="r", *a, **k):
        if isinstance(file, (str, os.PathLike)) and any(c in mode for c in "wax+") and inside(file):
            refuse(file)
        return real["open"](file, mode, *a, **k)

    def os_open(path, flags, *a, **k):
        if flags & writing and inside(path):
            refuse(path)
        return real["os_open"](path, flags, *a, **k)

    def guard(name):
        def call(path, *a, **k):
            if inside(path):
                refuse(path)
            return real[name](path, *a, **k)

        return call

    patched = {"mkdir": guard("mkdir"), "rename": guard("rename"), "replace": guard("replace"),
               "unlink": guard("unlink"), "rmdir": guard("rmdir")}  # fmt: skip
    builtins.open = io.open = open_  # type: ignore[assignment]
    os.open = os_open  # type: ignore[assignment]
    for name, fn in patched.items():
        setattr(os, name, fn)
    try:
        yield
    finally:
        builtins.open = io.open = real["open"]  # type: ignore[assignment]
        os.open = real["os_open"]  # type: ignore[assignment]
        for name in patched:
            setattr(os, name, real[name])


# ---- storage ----------------------------------------------------------------------------------


def test_read_only_work_dir_is_one_typed_paragraph_and_status_still_works(tmp_path, tiny_scene_dir, capsys) -> None:
    work = tmp_path / "work"
    assert main(["run", str(tiny_scene_dir), "--work-dir", str(work), "--stages", "match", *SMOKE]) == 0
    before = tree(work)
    capsys.readouterr()
    with read_only(work):
        # a fully cached scene: before, a 36-line OSError traceback
        assert main(["run", str(tiny_scene_dir), "--work-dir", str(work), "--stages", "match", *SMOKE]) == 2
        err = capsys.readouterr().err
        assert main(["status", str(work)]) == 0
        out = capsys.readouterr().out
    assert err.count("\n") == 1 and err.startswith("selfgeom run: error: WorkDirNotWritableError: ")
    assert str(work) in err and "Fix: make the work directory writable" in err and "Traceback" not in err
    assert "done" in out
    assert tree(work) == before


@pytest.mark.parametrize("fault", ["ENOSPC", "SafetensorError"])
def test_disk_full_while_writing_an_artifact_is_typed_recorded_and_resumes(
    tmp_path, tiny_scene_dir, monkeypatch, capsys, fault
) -> None:
    from safetensors import SafetensorError

    import selfgeom.stages.match as match_stage

    work = tmp_path / "work"
    cfg = smoke(work, tiny_scene_dir, stages=("match",), retries=2)
    real = match_stage.write_scene_matches
    target = work / "unused"

    def full(out: Path, *a, **k):
        nonlocal target
        target = out / "matches.parquet"
        if fault == "ENOSPC":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(target))
        raise SafetensorError(
            'Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: "No space left on device" })'
        )

    monkeypatch.setattr(match_stage, "write_scene_matches", full)
    (scene,) = run_batch(cfg).scenes
    rec = scene.stages["match"]
    assert (scene.stages["ingest"].state, rec.state, rec.error_type) == ("done", "failed", "DiskFullError")
    assert rec.attempts == 1  # not retried: the same write fails the same way
    assert "MB free" in rec.message and "free space on that disk" in rec.fix
    if fault == "ENOSPC":
        assert rec.path == str(target)  # the file that could not be written
    else:
        assert rec.path.endswith("/match")  # safetensors names no file: the stage directory
    layout = cfg.layout()
    status = scene_status(layout, scene.scene)
    assert (status.stages["match"].state, status.stages["match"].error_type) == ("failed", "DiskFullError")
    assert read_run_record(layout, scene.scene)["stages"]["match"]["fix"] == rec.fix
    assert main(["status", str(work)]) == 1
    out = capsys.readouterr().out
    assert "DiskFullError" in out and squash("free space on that disk") in squash(out)
    assert not [p for p in layout.scene_dir(scene.scene).iterdir() if ".tmp-" in p.name]  # nothing half-written
    monkeypatch.setattr(match_stage, "write_scene_matches", real)  # space freed
    rerun = run_batch(cfg).scenes[0]
    assert rerun.states() == {"ingest": "skipped", "match": "done"}


def test_storage_errors_of_every_writer_are_typed(tmp_path) -> None:
    from safetensors import SafetensorError

    layout = RunLayout(tmp_path)
    full = [
        OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "a.zarr")),
        OSError(errno.EDQUOT, "Disk quota exceeded"),
        SafetensorError("Error while serializing: IoError(Os { code: 28, kind: StorageFull })"),
        RuntimeError("[enforce fail at inline_container.cc:626] . PytorchStreamWriter failed writing: errno 28"),
    ]
    for exc in full:
        assert isinstance(typed_storage_error(exc, layout, scene="s"), DiskFullError), exc
    read_only = [OSError(errno.EROFS, "Read-only file system", str(tmp_path / "x")),
                 PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "s" / "x"))]  # fmt: skip
    for exc in read_only:
        assert isinstance(typed_storage_error(exc, layout), WorkDirNotWritableError), exc
    elsewhere = PermissionError(errno.EACCES, "Permission denied", "/etc/shadow")  # an input, not the work dir
    assert typed_storage_error(elsewhere, layout) is None
    assert typed_storage_error(OSError(errno.EIO, "I/O error"), layout) is None  # transient: retried


# ---- Prefect start-up ---------------------------------------------------------------------------


@pytest.fixture
def no_api_url(monkeypatch) -> Iterator[None]:
    """No PREFECT_API_URL and no temporary server of this process (the session's test server stays up)."""
    from prefect.server.api.server import SubprocessASGIServer
    from prefect.settings import PREFECT_API_URL, temporary_settings

    monkeypatch.setattr(SubprocessASGIServer, "_instances", {})
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with temporary_settings(updates={PREFECT_API_URL: None}):
        yield


def _patch_server(monkeypatch, fail_times: int) -> list:
    """Prefect's temporary server times out ``fail_times`` times, then "starts" (no process: nothing calls it)."""
    from prefect.server.api.server import SubprocessASGIServer

    from selfgeom.pipeline import flows

    calls: list = []

    def start(self, timeout=None):
        calls.append(timeout)
        if len([c for c in calls if c not in ("flush", "stop")]) <= fail_times:
            raise RuntimeError("Timed out while attempting to connect to ephemeral Prefect API server.")
        self.port, self.running = 4999, True

    def stop(self):
        calls.append("stop")
        SubprocessASGIServer._instances.clear()  # the fixture's empty dict

    monkeypatch.setattr(SubprocessASGIServer, "start", start)
    monkeypatch.setattr(SubprocessASGIServer, "stop", stop)
    monkeypatch.setattr(flows, "_flush_clients", lambda: calls.append("flush"))
    return calls


@pytest.mark.usefixtures("no_api_url")
def test_prefect_start_up_timeout_is_retried_with_longer_waits(tmp_path, monkeypatch) -> None:
    from selfgeom.pipeline.flows import prefect_api

    calls = _patch_server(monkeypatch, fail_times=1)
    with prefect_api(RunLayout(tmp_path), timeouts_s=(5, 10)) as api:
        assert api.started and api.url == "http://127.0.0.1:4999/api"
        assert "started a temporary server" in api.describe() and "PREFECT_API_URL" in api.describe()
    assert calls == [5, "stop", 10, "flush", "stop"]  # events are flushed before the server stops


@pytest.mark.usefixtures("no_api_url")
def test_a_server_still_starting_after_a_timeout_is_waited_for_not_restarted(tmp_path, monkeypatch) -> None:
    from prefect.server.api.server import SubprocessASGIServer

    from selfgeom.pipeline import flows

    calls = _patch_server(monkeypatch, fail_times=99)
    real_start = SubprocessASGIServer.start

    class Starting:  # the uvicorn process: alive, not answering yet
        def poll(self):
            return None

    def start(self, timeout=None):
        self.port, self.server_process = 4998, Starting()
        real_start(self, timeout)

    monkeypatch.setattr(SubprocessASGIServer, "start", start)
    waits: list[float] = []
    monkeypatch.setattr(flows, "_healthy_within", lambda url, s: waits.append(s) or len(waits) == 2)
    with flows.prefect_api(RunLayout(tmp_path), timeouts_s=(1, 2, 3)) as api:
        assert api.url == "http://127.0.0.1:4998/api"
    assert calls == [1, "flush", "stop"] and waits == [2, 3]  # started once, then waited on


@pytest.mark.usefixtures("no_api_url")
def test_a_temporary_server_this_process_already_runs_is_reused(tmp_path, monkeypatch) -> None:
    from prefect.server.api.server import SubprocessASGIServer

    from selfgeom.pipeline import flows

    calls = _patch_server(monkeypatch, fail_times=0)
    server = SubprocessASGIServer()
    server.port, server.running = 4997, True
    with flows.prefect_api(RunLayout(tmp_path)) as api:
        assert not api.started and api.url == "http://127.0.0.1:4997/api" and "this process" in api.describe()
    assert calls == [] and server.running  # neither started nor stopped here


@pytest.mark.usefixtures("no_api_url")
def test_prefect_start_up_timeout_ends_in_a_typed_error(tmp_path, tiny_scene_dir, monkeypatch, capsys) -> None:
    from selfgeom.pipeline import flows

    calls = _patch_server(monkeypatch, fail_times=99)
    monkeypatch.setattr(flows, "STARTUP_TIMEOUTS_S", (1, 2, 3))
    # Prefect's own log handlers may still hold a stream an earlier test captured and pytest closed;
    # their "--- Logging error ---" reports would land on this test's stderr
    monkeypatch.setattr(logging, "raiseExceptions", False)
    with (
        pytest.raises(PrefectStartupError, match="did not start in 2 tries"),
        flows.prefect_api(RunLayout(tmp_path), timeouts_s=(1, 2)),
    ):
        pass
    calls.clear()
    work = tmp_path / "work"
    rc = main(["run", str(tiny_scene_dir), "--work-dir", str(work), "--engine", "prefect", *SMOKE])
    err = capsys.readouterr().err
    assert rc == 2 and calls == [1, "stop", 2, "stop", 3, "stop"]
    assert err.startswith("selfgeom run: error: PrefectStartupError: a temporary Prefect server did not start")
    assert "prefect server start" in err and "PREFECT_API_URL" in err and "Traceback" not in err


def test_an_unreachable_prefect_api_url_is_a_typed_error(monkeypatch) -> None:
    import socket

    from prefect.settings import PREFECT_API_URL, temporary_settings

    from selfgeom.pipeline import flows

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(flows, "RETRY_PAUSE_S", 0.01)
    url = f"http://127.0.0.1:{port}/api"
    with (
        temporary_settings(updates={PREFECT_API_URL: url}),
        pytest.raises(PrefectStartupError, match=f"the Prefect server at {url}"),
        flows.prefect_api(RunLayout(Path("unused"))),
    ):
        pass


# ---- bad input ------------------------------------------------------------------------------------


def _folder_batch(root: Path, source: Path) -> Path:
    """Folder scenes (JPEGs, no GT): good, truncated, empty file, identical views, black; and an empty folder."""
    views = sorted((source / "images").glob("*.png"))

    def scene(name: str) -> Path:
        d = root / name
        d.mkdir(parents=True)
        for p in views:
            Image.open(p).convert("RGB").save(d / f"{p.stem}.jpg", quality=95)
        return d

    scene("good")
    truncated = scene("truncated") / "view_002.jpg"
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    (scene("empty") / "view_001.jpg").write_bytes(b"")
    for p in sorted(scene("identical").glob("*.jpg"))[1:]:
        shutil.copyfile(root / "identical" / "view_000.jpg", p)
    for p in scene("black").glob("*.jpg"):
        Image.new("RGB", (160, 120)).save(p)
    (root / "nothing").mkdir()
    return root


def test_bad_images_fail_typed_with_file_names_blocked_stays_blocked(tmp_path, tiny_scene_dir, capsys) -> None:
    data = _folder_batch(tmp_path / "données", tiny_scene_dir)
    work = tmp_path / "work"
    assert main(["run", str(data), "--work-dir", str(work), "--stages", "filter", *SMOKE]) == 1
    out = capsys.readouterr().out
    flat = squash(out)
    assert squash("folder nothing: no folder scene in it") in flat  # the empty folder is reported
    # the file at fault is named without -v (its "[scene ..., file ...]" prefix is not rich markup)
    assert squash(f"file {data / 'truncated' / 'view_002.jpg'}] image is truncated") in flat
    assert squash(f"file {data / 'empty' / 'view_001.jpg'}") in flat
    assert squash("black: filter blocked (match failed)") in flat  # blocked, and why
    assert "…" not in out and max(len(line) for line in out.splitlines()) <= 80
    layout = RunLayout(work)
    states = {s: {k: v.state for k, v in scene_status(layout, s).stages.items()} for s in layout.scene_ids()}
    assert states["good"]["filter"] == states["identical"]["filter"] == "done"
    assert states["black"]["match"] == "failed" and states["black"]["filter"] == "blocked"
    for bad in ("truncated", "empty"):
        st = scene_status(layout, bad).stages
        assert (st["ingest"].state, st["ingest"].error_type) == ("failed", "BadInputError")
        assert st["ingest"].path.startswith(str(data / bad))
        assert st["filter"].state == "blocked" and st["filter"].cause == "ingest failed"

    # export / eval on this batch: the failed scenes' stages stay blocked, they do not turn FAILED
    assert main(["export", str(work)]) == 1
    assert main(["eval", str(work)]) == 1
    out = squash(capsys.readouterr().out)
    assert "MissingUpstreamError" not in out and squash("run it first") not in out
    st = scene_status(layout, "black").stages
    assert (st["match"].state, st["export"].state, st["evaluate"].state) == ("failed", "blocked", "blocked")
    assert scene_status(layout, "good").stages["export"].cause.endswith("not run")
    assert main(["status", str(work)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "block" in out and "…" not in out


def test_a_black_scene_evaluate_is_blocked_by_its_failed_colmap_reference(tmp_path, tiny_scene_dir) -> None:
    data = tmp_path / "data" / "black"
    data.mkdir(parents=True)
    for i in range(4):
        Image.new("RGB", (160, 120)).save(data / f"view_{i:03d}.jpg")
    cfg = smoke(tmp_path / "work", data, stages=("colmap_reference", "evaluate"))  # no GT: COLMAP is the reference
    (scene,) = run_batch(cfg).scenes
    colmap, evaluate = scene.stages["colmap_reference"], scene.stages["evaluate"]
    assert colmap.state == "failed" and colmap.error_type == "ReferenceReconstructionError"
    assert (evaluate.state, evaluate.blocked_by) == ("blocked", ("colmap_reference",))
    assert scene_status(cfg.layout(), scene.scene).stages["evaluate"].cause == "colmap_reference failed"


def test_nan_ground_truth(tmp_path, tiny_scene_dir) -> None:
    depth_nan = shutil.copytree(tiny_scene_dir, tmp_path / "data" / "depth_nan")
    d = np.load(depth_nan / "depth" / "view_001.npy")
    d[10:40, 20:60] = np.nan  # holes in a GT depth map are invalid pixels, not a crash
    np.save(depth_nan / "depth" / "view_001.npy", d)
    manifest = json.loads((depth_nan / "manifest.json").read_text())
    manifest["scene_id"] = "depth_nan"
    (depth_nan / "manifest.json").write_text(json.dumps(manifest))
    cfg = smoke(tmp_path / "work", depth_nan, stages=("evaluate",), evaluate={"sources": ["baseline"]})
    (scene,) = run_batch(cfg).scenes
    assert scene.states()["evaluate"] == "done"

    pose_nan = shutil.copytree(depth_nan, tmp_path / "data2" / "pose_nan")
    manifest["scene_id"] = "pose_nan"
    manifest["views"][1]["gt"]["cam_from_world"] = [[float("nan")] * 4] * 4
    (pose_nan / "manifest.json").write_text(json.dumps(manifest))
    (scene,) = run_batch(cfg.replace(dataset={"root": str(pose_nan)})).scenes
    rec = scene.stages["ingest"]
    assert (rec.state, rec.error_type) == ("failed", "SchemaError")
    assert str(pose_nan / "manifest.json") in rec.message and "non-finite" in rec.message


# ---- keys, status -------------------------------------------------------------------------------------


def test_status_follows_the_keys_content_not_mtime(tmp_path, tiny_scene_dir, capsys) -> None:
    data = shutil.copytree(tiny_scene_dir, tmp_path / "data" / "scène α")
    work = tmp_path / "résultats ✓"
    args = ["--work-dir", str(work), *SMOKE]
    assert main(["run", str(data), "--stages", "filter", *args]) == 0
    layout = RunLayout(work)
    (scene,) = layout.scene_ids()
    image = data / "images" / "view_001.png"
    original = image.read_bytes()

    image.write_bytes(original)  # the identical file copied back: new mtime, same content
    assert main(["status", str(work)]) == 0
    capsys.readouterr()
    assert main(["run", str(data), "--stages", "filter", *args]) == 0
    assert {read_run_record(layout, scene)["stages"][s]["state"] for s in ("ingest", "match", "filter")} == {"skipped"}

    pixels = np.array(Image.open(image))
    pixels[:8] = 255 - pixels[:8]
    Image.fromarray(pixels).save(image)  # new content
    st = scene_status(layout, scene).stages
    assert st["ingest"].state == "stale" and str(image) in st["ingest"].reason
    assert [st[s].state for s in ("baseline", "match", "filter")] == ["stale"] * 3
    assert main(["run", str(data), "--stages", "ingest", *args]) == 0  # only ingest reruns ...
    st = scene_status(layout, scene).stages
    assert st["ingest"].state == "done"
    assert [st[s].state for s in ("baseline", "match", "filter")] == ["stale"] * 3  # ... the rest is stale
    assert "upstream output changed" in st["match"].reason
    assert st["filter"].reason in ("upstream match is stale", "upstream baseline is stale")
    capsys.readouterr()
    assert main(["status", str(work)]) == 1
    assert "stale" in capsys.readouterr().out
    assert main(["status", str(work), "--format", "json"]) == 1
    (doc,) = json.loads(capsys.readouterr().out)
    assert doc["ok"] is False and doc["stages"]["baseline"]["state"] == "stale"
    assert main(["run", str(data), "--stages", "filter", *args]) == 0
    assert main(["status", str(work)]) == 0


@pytest.mark.usefixtures("no_api_url")
def test_a_prefect_run_on_a_temporary_server_ends_quietly(tmp_path, tiny_scene_dir, capfd) -> None:
    """Before: ~150 lines of "Error flushing events" / CancelledError tracebacks after a successful run."""
    work = tmp_path / "work"
    argv = ["run", str(tiny_scene_dir), "--work-dir", str(work), "--stages", "ingest", "--engine", "prefect"]
    assert main([*argv, *SMOKE]) == 0
    out, err = capfd.readouterr()
    assert squash("Prefect: started a temporary server") in squash(out)
    assert "[1/1]" in out and squash("1 of 1 scenes complete") in squash(out)
    assert "Traceback" not in err and "Error flushing" not in err and "CancelledError" not in err, err
    assert (work / "_logs" / "prefect-server.log").is_file()
