"""Prefect flows on a real (test-harness) Prefect server: same results as the plain runner, retries of
transient errors only, failed scenes isolated, reruns resume at the first incomplete stage."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from selfgeom.artifacts.filter import read_filtered
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.errors import BadInputError
from selfgeom.pipeline.config import RunConfig, dataset_from_path
from selfgeom.pipeline.scene import BatchReport, run_batch
from selfgeom.pipeline.status import scene_status

pytestmark = pytest.mark.usefixtures("prefect_server")

FILTER_PLAN = ("ingest", "baseline", "match", "filter")


def smoke(work: Path, dataset: Path, **changes) -> RunConfig:
    return RunConfig.preset(
        "smoke", work_dir=str(work), torch_threads=1, retry_delay_s=[0.0], engine="prefect",
        dataset=dataset_from_path(dataset).to_dict(), **changes,
    )  # fmt: skip


def test_scene_flow_retries_transient_errors_and_equals_the_plain_runner(
    tmp_path, make_dataset, monkeypatch, fail_once
) -> None:
    import selfgeom.stages.baseline as baseline_module
    from selfgeom.pipeline.flows import scene_flow

    data = make_dataset(tmp_path / "data", ["a"])
    cfg = smoke(tmp_path / "flow", data, stages=("filter",))
    real = baseline_module.run_baseline
    calls = fail_once(baseline_module, "run_baseline", RuntimeError("CUDA out of memory. Tried to allocate 20.00 MiB"))
    report = scene_flow(cfg.to_dict(), "a")
    states = {k: v["state"] for k, v in report["stages"].items()}
    assert states == {s: "done" for s in FILTER_PLAN}
    assert report["stages"]["baseline"]["attempts"] == 2 and len(calls) == 2
    monkeypatch.setattr(baseline_module, "run_baseline", real)

    plain = cfg.replace(work_dir=str(tmp_path / "plain"), engine="plain")
    assert run_batch(plain).ok
    flow_layout, plain_layout = cfg.layout(), plain.layout()
    for stage in FILTER_PLAN:
        assert flow_layout.marker("a", stage).read_text() != ""  # both complete
    a, b = read_predictions(flow_layout, "a"), read_predictions(plain_layout, "a")
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)
    fa, fb = read_filtered(flow_layout, "a"), read_filtered(plain_layout, "a")
    assert len(fa.pairs) == len(fb.pairs)
    for pa, pb in zip(fa.pairs, fb.pairs, strict=True):
        np.testing.assert_array_equal(pa.keep, pb.keep)


def test_bad_input_is_not_retried_and_blocks_dependents(tmp_path, make_dataset, monkeypatch) -> None:
    import selfgeom.stages.match as match_module
    from selfgeom.pipeline.flows import scene_flow

    data = make_dataset(tmp_path / "data", ["a"])
    cfg = smoke(tmp_path / "work", data, stages=("filter",), retries=3)
    calls = []

    def bad(config, layout, scene):
        calls.append(1)
        raise BadInputError("images are blank", scene=scene, fix="check the camera")

    monkeypatch.setattr(match_module, "match", bad)
    report = scene_flow(cfg.to_dict(), "a")
    states = {k: v["state"] for k, v in report["stages"].items()}
    assert states == {"ingest": "done", "baseline": "done", "match": "failed", "filter": "blocked"}
    assert len(calls) == 1 and report["stages"]["match"]["attempts"] == 1
    assert report["stages"]["match"]["error_type"] == "BadInputError"
    assert report["stages"]["match"]["fix"] == "check the camera"


def test_batch_flow_isolates_failed_scenes_and_resumes(tmp_path, make_dataset) -> None:
    from selfgeom.pipeline.flows import batch_flow, run_prefect_batch

    data = make_dataset(tmp_path / "data", ["a", "b", "c"])
    (data / "c" / "images" / "view_001.png").unlink()  # scene c cannot be loaded
    cfg = smoke(tmp_path / "work", data, stages=("match",), concurrency=2)
    report = BatchReport.from_dict(batch_flow(cfg.to_dict()))
    assert [s.scene for s in report.scenes] == ["a", "b", "c"]
    assert report.failed_scenes() == ["c"]
    for s in report.scenes[:2]:
        assert s.states() == {"ingest": "done", "match": "done"}
    c = report.scenes[2].stages
    assert (c["ingest"].state, c["ingest"].error_type, c["match"].state) == ("failed", "BadInputError", "blocked")
    assert scene_status(cfg.layout(), "c").stages["ingest"].state == "failed"

    # Resume: b lost its match output; a is complete. Only b's match runs again.
    shutil.rmtree(cfg.layout().stage_dir("b", "match"))
    again = run_prefect_batch(cfg)
    assert again.scenes[0].states() == {"ingest": "skipped", "match": "skipped"}
    assert again.scenes[1].states() == {"ingest": "skipped", "match": "done"}
    assert again.failed_scenes() == ["c"]
