"""Stage keys and the atomic / resumable stage store (in-process; crash tests are in test_stage_crash)."""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from pathlib import Path
from typing import Any

import pytest

from selfgeom.errors import ArtifactError, BadInputError, ConfigError, LockedError
from selfgeom.pipeline import store
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.lock import scene_lock
from selfgeom.schemas.config import StageConfig

SCENE = "scene-1"
UP_A, UP_B = "a" * 64, "b" * 64


@dataclasses.dataclass(frozen=True, kw_only=True)
class MatchConfig(StageConfig):
    max_keypoints: int = 2048
    matcher: str = "lightglue"


# ---- keys ---------------------------------------------------------------------------------


def test_key_changes_iff_its_inputs_change(tmp_path: Path) -> None:
    raw = tmp_path / "img.png"
    raw.write_bytes(b"pixels")
    base = {
        "stage": "match",
        "code_version": "3",
        "config": MatchConfig(),
        "upstream_keys": [UP_A, UP_B],
        "raw_inputs": [raw],
    }

    def key(**inputs: Any) -> str:
        return store.make_stage_key(**inputs).digest

    k0 = key(**base)
    # Same inputs, other spellings: same key.
    assert key(**{**base, "upstream_keys": [UP_B, UP_A, UP_A]}) == k0
    assert key(**{**base, "config": MatchConfig.from_dict({"matcher": "lightglue"})}) == k0
    assert key(**{**base, "raw_inputs": [str(raw)]}) == k0
    # Each input changes it.
    changed = [
        key(**{**base, "stage": "filter"}),
        key(**{**base, "code_version": "4"}),
        key(**{**base, "config": MatchConfig(max_keypoints=1024)}),
        key(**{**base, "upstream_keys": [UP_A]}),
        key(**{**base, "upstream_keys": [UP_A, "c" * 64]}),
        key(**{**base, "raw_inputs": []}),
    ]
    raw.write_bytes(b"pixels!")  # size (and mtime) change
    changed.append(key(**base))
    raw.write_bytes(b"pixelz!")  # content alone: same size
    os.utime(raw, ns=(2, 2))
    changed.append(key(**base))
    assert len({k0, *changed}) == len(changed) + 1
    # The key covers content, not the time stamp: the same bytes copied back keep the key.
    raw.write_bytes(b"pixels")
    assert key(**base) == k0
    os.utime(raw, ns=(1, 1))  # mtime alone
    assert key(**base) == k0


def test_mapping_configs_are_canonical() -> None:
    a = store.make_stage_key("filter", "1", {"b": 1, "a": [1.5, "x"]}).digest
    b = store.make_stage_key("filter", "1", {"a": [1.5, "x"], "b": 1}).digest
    assert a == b and len(a) == 64
    assert store.make_stage_key("filter", "1", None).digest == store.make_stage_key("filter", "1", {}).digest


def test_key_argument_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown stage"):
        store.make_stage_key("matching", "1", {})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="code_version"):
        store.make_stage_key("match", "", {})
    with pytest.raises(ConfigError, match="sha256"):
        store.make_stage_key("match", "1", {}, upstream_keys=["short"])
    with pytest.raises(BadInputError, match="does not exist"):
        store.make_stage_key("ingest", "1", {}, raw_inputs=[tmp_path / "absent"])


def test_directory_inputs_fingerprint_every_file(tmp_path: Path) -> None:
    (tmp_path / "d" / "sub").mkdir(parents=True)
    (tmp_path / "d" / "a.png").write_bytes(b"1")
    (tmp_path / "d" / "sub" / "b.png").write_bytes(b"2")
    fp = store.fingerprint_inputs([tmp_path / "d"])
    assert [Path(p).name for p, _, _ in fp] == ["a.png", "b.png"]
    k0 = store.make_stage_key("ingest", "1", {}, raw_inputs=[tmp_path / "d"]).digest
    (tmp_path / "d" / "sub" / "c.png").write_bytes(b"3")
    assert store.make_stage_key("ingest", "1", {}, raw_inputs=[tmp_path / "d"]).digest != k0


# ---- run_stage ----------------------------------------------------------------------------


class Writer:
    """A write_fn that records its calls and writes content derived from ``tag``."""

    def __init__(self, layout: RunLayout, tag: str = "v1", fail: bool = False) -> None:
        self.layout, self.tag, self.fail, self.calls = layout, tag, fail, 0

    def __call__(self, out: Path) -> dict[str, float]:
        self.calls += 1
        self.layout.matches(SCENE, within=out).write_text(self.tag)
        (self.layout.keypoints(SCENE, within=out)).write_text("kp-" + self.tag)
        if self.fail:
            raise RuntimeError("stage failed")
        return {"match_s": 1.25}


def key_for(config: dict, upstream: tuple[str, ...] = ()) -> store.StageKey:
    return store.make_stage_key("match", "1", config, upstream)


def leftovers(layout: RunLayout) -> list[str]:
    return sorted(p.name for p in layout.scene_dir(SCENE).iterdir() if p.name.startswith(".") and p.name != ".lock")


def test_first_run_writes_and_second_skips(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    key = key_for({"n": 1}, (UP_A,))
    w = Writer(layout)
    r1 = store.run_stage(layout, SCENE, "match", key, w)
    assert (r1.skipped, r1.key, r1.path) == (False, key.digest, layout.stage_dir(SCENE, "match"))
    assert layout.matches(SCENE).read_text() == "v1"
    assert r1.timings["match_s"] == 1.25 and r1.timings["total_s"] >= r1.timings["write_s"]
    r2 = store.run_stage(layout, SCENE, "match", key, w)
    assert r2.skipped and r2.key == r1.key and r2.path == r1.path and w.calls == 1
    assert store.is_complete(layout, SCENE, "match", key)
    assert store.is_complete(layout, SCENE, "match", key.digest)
    assert not store.is_complete(layout, SCENE, "match", key_for({"n": 2}))
    assert store.upstream_key(layout, SCENE, "match") == key.digest
    assert leftovers(layout) == []


def test_marker_contents(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    key = key_for({"n": 1}, (UP_A,))
    store.run_stage(layout, SCENE, "match", key, Writer(layout))
    m = store.read_marker(layout, SCENE, "match")
    assert m is not None
    assert (m.key, m.stage, m.scene, m.code_version) == (key.digest, "match", SCENE, "1")
    assert m.config == {"n": 1} and m.upstream_keys == (UP_A,)
    assert m.started_at <= m.finished_at and m.duration_s >= 0
    assert m.timings["match_s"] == 1.25 and "write_s" in m.timings
    assert {"python", "torch", "selfgeom", "numpy", "pyarrow", "zarr"} <= set(m.versions)
    assert m.pid == os.getpid()
    on_disk = json.loads(layout.marker(SCENE, "match").read_text())
    assert on_disk["key"] == key.digest and on_disk["schema_version"] == store.MARKER_SCHEMA_VERSION
    # A bare digest works too; the marker then records no key inputs.
    store.run_stage(layout, "scene-2", "match", key.digest, Writer(layout))
    bare = store.read_marker(layout, "scene-2", "match")
    assert bare is not None and bare.key == key.digest and bare.code_version is None


def test_changed_key_recomputes_and_replaces(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    layout = RunLayout(tmp_path)
    store.run_stage(layout, SCENE, "match", key_for({"n": 1}), Writer(layout, "v1"))
    w2 = Writer(layout, "v2")
    with caplog.at_level("INFO", logger="selfgeom.pipeline.store"):
        r = store.run_stage(layout, SCENE, "match", key_for({"n": 2}), w2)
    assert not r.skipped and w2.calls == 1 and layout.matches(SCENE).read_text() == "v2"
    assert "n: 1 -> 2" in caplog.text  # the log says why
    assert leftovers(layout) == []


def test_mismatch_can_be_refused(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    store.run_stage(layout, SCENE, "match", key_for({"n": 1}), Writer(layout, "v1"))
    with pytest.raises(ArtifactError, match=r"config n: 1 -> 2.*overwrite"):
        store.run_stage(layout, SCENE, "match", key_for({"n": 2}), Writer(layout, "v2"), on_mismatch="fail")
    assert layout.matches(SCENE).read_text() == "v1"
    r = store.run_stage(
        layout, SCENE, "match", key_for({"n": 2}), Writer(layout, "v2"), on_mismatch="fail", overwrite=True
    )
    assert not r.skipped and layout.matches(SCENE).read_text() == "v2"


def test_overwrite_recomputes_a_current_output(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    key = key_for({"n": 1})
    store.run_stage(layout, SCENE, "match", key, Writer(layout, "v1"))
    w = Writer(layout, "v1b")
    r = store.run_stage(layout, SCENE, "match", key, w, overwrite=True)
    assert not r.skipped and w.calls == 1 and layout.matches(SCENE).read_text() == "v1b"


def test_failing_stage_leaves_nothing_and_keeps_the_old_output(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    key = key_for({"n": 1})
    with pytest.raises(RuntimeError, match="stage failed"):
        store.run_stage(layout, SCENE, "match", key, Writer(layout, fail=True))
    assert not layout.stage_dir(SCENE, "match").exists() and leftovers(layout) == []
    store.run_stage(layout, SCENE, "match", key, Writer(layout, "v1"))
    with pytest.raises(RuntimeError):
        store.run_stage(layout, SCENE, "match", key, Writer(layout, "v2", fail=True), overwrite=True)
    assert layout.matches(SCENE).read_text() == "v1" and leftovers(layout) == []
    assert store.is_complete(layout, SCENE, "match", key)


@pytest.mark.parametrize("damage", ["no_marker", "corrupt_marker", "old_marker_version"])
def test_partial_or_stale_directories_are_recomputed(tmp_path: Path, damage: str) -> None:
    layout = RunLayout(tmp_path)
    key = key_for({"n": 1})
    store.run_stage(layout, SCENE, "match", key, Writer(layout, "old"))
    marker = layout.marker(SCENE, "match")
    (layout.stage_dir(SCENE, "match") / "stray.bin").write_bytes(b"junk")
    if damage == "no_marker":
        marker.unlink()
    elif damage == "corrupt_marker":
        marker.write_text("{not json")
    else:
        marker.write_text(json.dumps({**json.loads(marker.read_text()), "schema_version": 0}))
    if damage != "no_marker":
        with pytest.raises(ArtifactError):
            store.read_marker(layout, SCENE, "match")
    w = Writer(layout, "new")
    r = store.run_stage(layout, SCENE, "match", key, w)
    assert not r.skipped and w.calls == 1
    assert layout.matches(SCENE).read_text() == "new"
    assert not (layout.stage_dir(SCENE, "match") / "stray.bin").exists()


def test_stale_siblings_are_cleaned_on_start(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    for p in (layout.stage_tmp(SCENE, "match", "dead1"), layout.stage_old(SCENE, "match", "dead2")):
        p.mkdir(parents=True)
        (p / "f").write_text("x")
    other = layout.stage_tmp(SCENE, "filter", "alive")
    other.mkdir()
    store.run_stage(layout, SCENE, "match", key_for({"n": 1}), Writer(layout))
    assert leftovers(layout) == [other.name]  # only this stage's leftovers are touched


def test_upstream_key_of_a_missing_stage() -> None:
    layout = RunLayout(Path("/nonexistent-root"))
    with pytest.raises(ArtifactError, match="run it first"):
        store.upstream_key(layout, SCENE, "ingest")


def test_key_must_fit_the_stage(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    with pytest.raises(ConfigError, match="made for stage 'match'"):
        store.run_stage(layout, SCENE, "filter", key_for({}), Writer(layout))
    with pytest.raises(ConfigError, match="sha256"):
        store.run_stage(layout, SCENE, "filter", "not-a-key", Writer(layout))


def test_run_stage_respects_the_scene_lock(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    key = key_for({"n": 1})
    with scene_lock(layout, SCENE) as lock:
        # Another holder (here: the same process through another descriptor) excludes it.
        with pytest.raises(LockedError, match=f"pid {os.getpid()}"):
            store.run_stage(layout, SCENE, "match", key, Writer(layout), lock_mode="fail")
        with pytest.raises(LockedError, match="after waiting"):
            store.run_stage(layout, SCENE, "match", key, Writer(layout), lock_mode="wait", lock_timeout_s=0.2)
        # Passing the held lock runs it.
        assert not store.run_stage(layout, SCENE, "match", key, Writer(layout), lock=lock).skipped
        with scene_lock(layout, "other-scene") as other, pytest.raises(LockedError, match="not for scene"):
            store.run_stage(layout, SCENE, "match", key, Writer(layout), lock=other)
    with pytest.raises(LockedError, match="released"):
        store.run_stage(layout, SCENE, "match", key, Writer(layout), lock=lock)


def test_threads_writing_one_scene_are_serialised(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    key = key_for({"n": 1})
    inside, overlap = [0], [False]
    guard = threading.Lock()

    def write(out: Path) -> None:
        with guard:
            inside[0] += 1
            overlap[0] |= inside[0] > 1
        threading.Event().wait(0.1)
        layout.matches(SCENE, within=out).write_text("t")
        with guard:
            inside[0] -= 1

    results: list[store.StageResult] = []
    threads = [
        threading.Thread(target=lambda: results.append(store.run_stage(layout, SCENE, "match", key, write)))
        for _ in range(3)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not overlap[0]
    assert sorted(r.skipped for r in results) == [False, True, True]


# ---- resumable stages ---------------------------------------------------------------------


def akey(n: int) -> store.StageKey:
    return store.make_stage_key("adapt", "1", {"steps": n}, (UP_A,))


def test_resumable_stage_resumes_only_its_own_key(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    with scene_lock(layout, SCENE) as lock:
        work = store.open_resumable(layout, SCENE, "adapt", akey(1), lock=lock)
        assert not work.resumed and not work.skipped and work.dir == layout.stage_partial(SCENE, "adapt")
        (work.dir / "step-0001.bin").write_bytes(b"progress")
        # Simulate a crash: drop the handle without finalising; zarr and our writers may leave temp files.
        (work.dir / "chunk.0123456789abcdef0123456789abcdef.partial").write_bytes(b"half")
        (work.dir / ".history.parquet.tmp-0123456789ab").write_bytes(b"half")

        again = store.open_resumable(layout, SCENE, "adapt", akey(1), lock=lock)
        assert again.resumed and (again.dir / "step-0001.bin").read_bytes() == b"progress"
        assert sorted(p.name for p in again.dir.iterdir()) == ["_WORK.json", "step-0001.bin"]
        (again.dir / "step-0002.bin").write_bytes(b"more")
        res = again.finalize({"tta_s": 3.0})
        assert not res.skipped and res.path == layout.stage_dir(SCENE, "adapt")
        assert sorted(p.name for p in res.path.iterdir()) == ["_SUCCESS.json", "step-0001.bin", "step-0002.bin"]
        assert not layout.stage_partial(SCENE, "adapt").exists()
        marker = store.read_marker(layout, SCENE, "adapt")
        assert marker is not None and marker.key == akey(1).digest and marker.timings["tta_s"] == 3.0

        done = store.open_resumable(layout, SCENE, "adapt", akey(1), lock=lock)
        assert done.skipped and done.result is not None and done.result.path == res.path
        assert done.finalize() is done.result

        # A different key discards a stale working directory and starts afresh.
        w = store.open_resumable(layout, SCENE, "adapt", akey(2), lock=lock)
        (w.dir / "x").write_text("2")
        w3 = store.open_resumable(layout, SCENE, "adapt", akey(3), lock=lock)
        assert not w3.resumed and not (w3.dir / "x").exists()
        assert not layout.stage_dir(SCENE, "adapt").exists()  # the output of key 1 was stale for key 3


def test_resumable_needs_the_held_lock(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    with scene_lock(layout, "other") as other, pytest.raises(LockedError):
        store.open_resumable(layout, SCENE, "adapt", akey(1), lock=other)
    with scene_lock(layout, SCENE) as lock:
        work = store.open_resumable(layout, SCENE, "adapt", akey(1), lock=lock)
    with pytest.raises(LockedError, match="released"):
        work.finalize()
    assert layout.stage_partial(SCENE, "adapt").is_dir()  # progress survives


def test_finalize_killed_before_the_rename_is_published_next_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    layout = RunLayout(tmp_path)
    real = store._publish

    def crash(*args: object, **kwargs: object) -> Path:
        raise KeyboardInterrupt

    with scene_lock(layout, SCENE) as lock:
        work = store.open_resumable(layout, SCENE, "adapt", akey(1), lock=lock)
        (work.dir / "weights.safetensors").write_bytes(b"w")
        monkeypatch.setattr(store, "_publish", crash)
        with pytest.raises(KeyboardInterrupt):
            work.finalize()
        monkeypatch.setattr(store, "_publish", real)
        again = store.open_resumable(layout, SCENE, "adapt", akey(1), lock=lock)
    assert again.skipped
    out = layout.stage_dir(SCENE, "adapt")
    assert sorted(p.name for p in out.iterdir()) == ["_SUCCESS.json", "weights.safetensors"]
    assert store.is_complete(layout, SCENE, "adapt", akey(1))


def test_a_run_stage_output_supersedes_a_partial(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    key = akey(1)
    with scene_lock(layout, SCENE) as lock:
        store.open_resumable(layout, SCENE, "adapt", key, lock=lock)
        store.run_stage(layout, SCENE, "adapt", key, lambda out: None, lock=lock)
    assert not layout.stage_partial(SCENE, "adapt").exists()
    assert store.is_complete(layout, SCENE, "adapt", key)


def test_stage_warnings_travel_with_the_output_and_show_in_status(tmp_path: Path) -> None:
    from rich.console import Console

    from selfgeom.cli.commands import print_status
    from selfgeom.pipeline.status import scene_status

    layout = RunLayout(tmp_path)

    def write(out: Path) -> None:
        (out / "data.txt").write_text("x")
        store.write_stage_warnings(out, ["bundle adjustment rejected: it diverged"])

    store.run_stage(layout, SCENE, "export", UP_A, write)
    assert store.read_stage_warnings(layout, SCENE, "export") == ("bundle adjustment rejected: it diverged",)
    status = scene_status(layout, SCENE)
    assert status.stages["export"].state == "done" and status.warned == [status.stages["export"]]
    assert status.to_dict()["stages"]["export"]["warnings"] == ["bundle adjustment rejected: it diverged"]
    console = Console(record=True, width=200)
    print_status(console, layout, [status])
    text = console.export_text()
    assert "done (warn)" in text and f"{SCENE} / export: warning: bundle adjustment rejected" in text
    # A recompute without warnings clears them; no warnings write no file.
    store.run_stage(layout, SCENE, "export", UP_B, lambda out: store.write_stage_warnings(out, []))
    assert store.read_stage_warnings(layout, SCENE, "export") == ()
    assert not (layout.stage_dir(SCENE, "export") / store.WARNINGS_NAME).exists()
