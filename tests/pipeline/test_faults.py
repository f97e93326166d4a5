"""Faults at the batch level: bad scenes fail with typed reasons while good ones complete; two concurrent
runs on one work directory; a batch process killed with SIGKILL and rerun gives the same results."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from selfgeom.artifacts.match import read_matches
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.pipeline.config import RunConfig, dataset_from_path
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import read_run_record, run_batch
from selfgeom.pipeline.status import work_dir_status

REPO = Path(__file__).resolve().parents[2]


def smoke(work: Path, dataset: Path, **changes) -> RunConfig:
    return RunConfig.preset(
        "smoke", work_dir=str(work), torch_threads=1, retry_delay_s=[0.0],
        dataset=dataset_from_path(dataset).to_dict(), **changes,
    )  # fmt: skip


def _cli(work: Path, data: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "selfgeom", "-v", "run", str(data), "--preset", "smoke", "--work-dir", str(work),
        "--torch-threads", "1", *extra,
    ]  # fmt: skip


def _same_results(a: RunLayout, b: RunLayout, scenes: list[str], stages: tuple[str, ...]) -> None:
    for scene in scenes:
        for stage in stages:
            ka = json.loads(a.marker(scene, stage).read_text())["key"]
            kb = json.loads(b.marker(scene, stage).read_text())["key"]
            assert ka == kb, (scene, stage)
        if "baseline" in stages:
            np.testing.assert_array_equal(read_predictions(a, scene).depth, read_predictions(b, scene).depth)
        if "match" in stages:
            ma, mb = read_matches(a, scene), read_matches(b, scene)
            assert len(ma.pairs) == len(mb.pairs)
            for pa, pb in zip(ma.pairs, mb.pairs, strict=True):
                for ua, ub in zip(ma.uv(pa), mb.uv(pb), strict=True):
                    np.testing.assert_array_equal(ua, ub)
        assert not [p for p in a.scene_dir(scene).iterdir() if ".tmp-" in p.name or ".old-" in p.name]


def test_bad_scenes_fail_with_reasons_and_good_ones_complete(tmp_path, make_dataset) -> None:
    data = make_dataset(tmp_path / "data", ["good", "corrupt", "blank", "nogt"])
    image = data / "corrupt" / "images" / "view_002.png"
    image.write_bytes(image.read_bytes()[:300])  # truncated file
    for p in sorted((data / "blank" / "images").glob("*.png")):
        with Image.open(p) as im:
            size = im.size
        Image.new("RGB", size, (128, 128, 128)).save(p)  # nothing to match
    (data / "nogt" / "depth" / "view_001.npy").unlink()  # a GT file is gone

    cfg = smoke(tmp_path / "work", data, stages=("filter",))
    report = run_batch(cfg)
    by_scene = {s.scene: s for s in report.scenes}
    assert by_scene["good"].states() == {"ingest": "done", "baseline": "done", "match": "done", "filter": "done"}
    assert sorted(report.failed_scenes()) == ["blank", "corrupt", "nogt"]

    status = {s.scene: s for s in work_dir_status(cfg.layout())}
    assert status["good"].complete is False  # stages after filter were not requested
    assert [st.stage for st in status["good"].stages.values() if st.state == "done"] == [
        "ingest", "baseline", "match", "filter",
    ]  # fmt: skip
    corrupt = status["corrupt"].stages["ingest"]
    assert (corrupt.state, corrupt.error_type) == ("failed", "BadInputError") and "view_002.png" in corrupt.message
    nogt = status["nogt"].stages["ingest"]
    assert (nogt.state, nogt.error_type) == ("failed", "BadInputError") and "view_001.npy" in nogt.message
    assert nogt.fix
    blank = status["blank"].stages
    assert blank["baseline"].state == "done"  # the model does not need texture
    assert (blank["match"].state, blank["match"].error_type) == ("failed", "TooFewMatchesError")
    assert blank["filter"].state == "blocked" and blank["filter"].blocked_by == ("match",)
    for name in ("corrupt", "nogt"):
        assert status[name].stages["match"].state == "blocked"


def test_two_concurrent_runs_on_one_work_dir(tmp_path, make_dataset) -> None:
    data = make_dataset(tmp_path / "data", ["a", "b"])
    work = tmp_path / "work"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen(_cli(work, data, "--stages", "match"), env=env, cwd=REPO, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    logs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs
    done = Counter(re.findall(r"scene=(\w+) stage=(\w+) state=done", "".join(logs)))
    # Each stage of each scene was computed by exactly one of the two runs; the other waited and skipped.
    assert done == Counter({(s, t): 1 for s in ("a", "b") for t in ("ingest", "match")}), logs
    reference = smoke(tmp_path / "ref", data, stages=("match",))
    assert run_batch(reference).ok
    _same_results(RunLayout(work), reference.layout(), ["a", "b"], ("ingest", "match"))


@pytest.mark.usefixtures("prefect_server")
def test_batch_flow_killed_mid_batch_resumes_to_the_same_results(tmp_path, make_dataset) -> None:
    from prefect.settings import PREFECT_API_URL

    from selfgeom.pipeline.flows import run_prefect_batch

    data = make_dataset(tmp_path / "data", ["a", "b", "c"])
    work = tmp_path / "work"
    env = {**os.environ, "PYTHONPATH": str(REPO), "PREFECT_API_URL": str(PREFECT_API_URL.value())}
    cmd = _cli(work, data, "--stages", "baseline", "match", "--engine", "prefect", "--concurrency", "1")
    proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    layout = RunLayout(work)
    deadline = time.monotonic() + 240
    try:  # kill it once scene a is complete and scene b has started
        while time.monotonic() < deadline and proc.poll() is None:
            rec = read_run_record(layout, "b") if layout.scene_dir("b").is_dir() else None
            if rec and any(r["state"] == "running" for r in rec["stages"].values()):
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()[1]
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not layout.marker("c", "ingest").is_file()  # c never started

    cfg = smoke(work, data, stages=("baseline", "match"), engine="prefect", concurrency=1)
    resumed = run_prefect_batch(cfg)
    assert resumed.ok
    assert set(resumed.scenes[0].states().values()) == {"skipped"}  # a was finished before the kill
    assert resumed.scenes[2].states() == {"ingest": "done", "baseline": "done", "match": "done"}
    reference = cfg.replace(work_dir=str(tmp_path / "ref"), engine="plain")
    assert run_batch(reference).ok
    _same_results(layout, reference.layout(), ["a", "b", "c"], ("ingest", "baseline", "match"))
