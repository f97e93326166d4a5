"""The plain scene runner: dependency order, caching, failure isolation, retries, run.json and status."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from selfgeom.artifacts.evaluate import read_scene_metrics
from selfgeom.errors import BadInputError, ConfigError, LockedError, SchemaError
from selfgeom.pipeline.allocator import apply_cpu_allocator
from selfgeom.pipeline.config import RunConfig, dataset_from_path
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import SceneRun, is_transient, read_run_record, retry_delays, run_batch
from selfgeom.pipeline.stages import STAGE_ORDER, get_spec, narrow_config, plan_stages
from selfgeom.pipeline.status import scene_status, work_dir_status


def smoke(work: Path, dataset: Path | None = None, **changes) -> RunConfig:
    cfg = RunConfig.preset("smoke", work_dir=str(work), torch_threads=1, retry_delay_s=[0.0], **changes)
    return cfg if dataset is None else cfg.replace(dataset=dataset_from_path(dataset).to_dict())


# Every stage but the TTA ones (tests/test_demo.py runs those): evaluate scores baseline and COLMAP.
NO_TTA = ("filter", "select_views", "colmap_reference", "evaluate")
NO_TTA_PLAN = ("ingest", "baseline", "match", "filter", "select_views", "colmap_reference", "evaluate")


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, make_dataset, colmap_scene_dir) -> tuple[RunConfig, float]:
    """The pipeline up to select_views plus colmap_reference and evaluate, once, on one small scene."""
    base = tmp_path_factory.mktemp("full")
    cfg = smoke(base / "work", make_dataset(base / "data", ["alpha"], colmap_scene_dir), stages=NO_TTA)
    t0 = time.monotonic()
    report = run_batch(cfg)
    seconds = time.monotonic() - t0
    assert report.ok, [(s.scene, r.stage, r.error_type, r.message) for s in report.scenes for r in s.failed()]
    return cfg, seconds


def _clone(cfg: RunConfig, dst: Path) -> RunConfig:
    """A copy of ``cfg``'s work directory at ``dst`` (stage outputs keep their keys)."""
    shutil.copytree(cfg.work_dir, dst, symlinks=True)
    return cfg.replace(work_dir=str(dst))


def test_plan_orders_and_closes_over_upstreams() -> None:
    names = [s.name for s in plan_stages(["evaluate"])]
    assert names == ["ingest", "baseline", "evaluate"]  # optional upstreams are not pulled in
    names = [s.name for s in plan_stages(["export"])]
    assert names == ["ingest", "baseline", "match", "filter", "select_views", "adapt", "predict", "export"]
    cfg = RunConfig()
    baseline_export = {**{s: cfg.stage_config(s) for s in STAGE_ORDER}, "export": cfg.export.replace(source="baseline")}
    assert [s.name for s in plan_stages(["export"], baseline_export)] == [
        "ingest",
        "baseline",
        "match",
        "filter",
        "export",
    ]
    assert [s.name for s in plan_stages(["export"], with_upstream=False)] == ["export"]
    for spec in plan_stages(STAGE_ORDER):  # every upstream comes earlier
        earlier = STAGE_ORDER[: STAGE_ORDER.index(spec.name)]
        assert set(spec.upstream) | set(spec.optional_upstream) <= set(earlier)


def test_narrow_config_drops_unavailable_sources() -> None:
    spec = get_spec("evaluate")
    cfg = RunConfig().evaluate
    assert set(cfg.sources) == {"baseline", "predict", "export", "colmap_reference"}
    assert narrow_config(spec, cfg, {"baseline", "predict"}).sources == ("baseline", "predict")
    assert narrow_config(spec, cfg, {"baseline", "predict", "export", "colmap_reference"}) is cfg
    matcher = RunConfig().matcher
    assert narrow_config(get_spec("match"), matcher, set()) is matcher


def test_transient_errors_and_delays() -> None:
    assert is_transient(OSError("disk")) and is_transient(LockedError("held"))
    assert is_transient(RuntimeError("CUDA out of memory. Tried to allocate 2 GiB"))
    assert not is_transient(RuntimeError("shape mismatch"))
    assert not is_transient(BadInputError("bad", scene="s")) and not is_transient(SchemaError("old"))
    assert retry_delays(RunConfig(retries=3, retry_delay_s=(1.0, 5.0))) == [1.0, 5.0, 5.0]
    assert retry_delays(RunConfig(retries=0)) == []


def test_run_config_validation_and_presets() -> None:
    for name, cfg in RunConfig.presets().items():
        assert cfg.adapt.model == cfg.baseline.model, name
    assert RunConfig.preset("smoke").adapt.tta.optim.iterations < RunConfig.preset("paper").adapt.tta.optim.iterations
    with pytest.raises(ConfigError, match="unknown stages"):
        RunConfig(stages=("ingest", "fit"))
    with pytest.raises(ConfigError, match="adapt runs"):
        RunConfig(adapt=RunConfig().adapt.replace(model="vggt"))
    both = RunConfig(model="vggt", weights="/w/vggt.safetensors", adapt=RunConfig().adapt.replace(model="pi3"))
    assert both.stage_config("adapt").model == both.stage_config("baseline").model == "vggt"
    assert both.stage_config("baseline").weights == "/w/vggt.safetensors"
    with pytest.raises(ConfigError, match="engine='prefect'"):
        RunConfig(dask_workers=2)
    with pytest.raises(ConfigError, match="dask_workers"):
        RunConfig(engine="prefect", gpu_ids=(0,))
    with pytest.raises(ConfigError, match="never be scheduled"):
        RunConfig(engine="prefect", dask_workers=2, gpus_per_scene=1)
    assert RunConfig(engine="prefect", dask_workers=2, gpu_ids=(0, 1)).scene_gpus() == 1
    assert RunConfig.from_json(RunConfig.preset("demo").to_json()) == RunConfig.preset("demo")


def test_runs_then_caches_then_recomputes_only_what_is_missing(full_run, tmp_path) -> None:
    cfg, first_s = full_run
    layout = cfg.layout()
    (scene,) = layout.scene_ids()
    assert scene == "alpha"
    record = read_run_record(layout, scene)
    assert record is not None and record["scene"] == scene
    # sg-tiny: auto resolves to "default" (no in-process test applies "compact"), and the record is what the
    # process runs with (glibc's defaults, or the environment's MALLOC_* settings)
    allocator = record["last_run"]["allocator"]
    assert allocator["mode"] == "default" and allocator == apply_cpu_allocator("default"), allocator
    assert {k: v["state"] for k, v in record["stages"].items()} == {s: "done" for s in NO_TTA_PLAN}
    for stage in NO_TTA_PLAN:
        assert record["stages"][stage]["key"] == json.loads(layout.marker(scene, stage).read_text())["key"]
        memory = record["stages"][stage]["memory"]  # each stage's own peak RSS (sampled)
        assert memory["rss_scope"] == "stage" and 10 < memory["peak_rss_mb"] < 100_000, (stage, memory)
    rows, _ = read_scene_metrics(layout, scene)
    assert {r["method"] for r in rows} == {"baseline", "colmap"}  # predict was not run: its source is dropped

    t0 = time.monotonic()
    again = run_batch(cfg)
    cached_s = time.monotonic() - t0
    assert again.scenes[0].states() == {s: "skipped" for s in NO_TTA_PLAN}
    assert cached_s < max(3.0, first_s / 3), (cached_s, first_s)

    # Removing one stage's output recomputes only it: its key (config + upstream keys) is unchanged,
    # so the stages reading it still find their own keys current.
    cfg2 = _clone(cfg, tmp_path / "clone")
    shutil.rmtree(cfg2.layout().stage_dir(scene, "filter"))
    states = run_batch(cfg2).scenes[0].states()
    assert states == {s: ("done" if s == "filter" else "skipped") for s in NO_TTA_PLAN}


def test_failed_stage_blocks_only_its_dependents(full_run, tmp_path, monkeypatch) -> None:
    import selfgeom.stages.adapt as adapt_module

    cfg = _clone(full_run[0], tmp_path / "work")
    layout = cfg.layout()
    (scene,) = layout.scene_ids()
    kept = {s: layout.marker(scene, s).read_bytes() for s in ("ingest", "baseline", "match", "filter")}

    def broken(config, layout, scene):
        raise BadInputError("no usable training pairs", scene=scene, fix="add views with overlap")

    monkeypatch.setattr(adapt_module, "run_adapt", broken)
    report = run_batch(cfg.replace(stages=STAGE_ORDER)).scenes[0]
    assert report.states() == {
        "ingest": "skipped",
        "baseline": "skipped",
        "match": "skipped",
        "filter": "skipped",
        "select_views": "skipped",
        "adapt": "failed",
        "predict": "blocked",
        "export": "blocked",
        "colmap_reference": "skipped",
        "evaluate": "skipped",
    }  # fmt: skip  (evaluate still runs; without predict its narrowed config is the one already done)
    assert report.stages["predict"].blocked_by == ("adapt",)
    assert report.stages["adapt"].attempts == 1  # bad input is not retried
    assert {s: layout.marker(scene, s).read_bytes() for s in kept} == kept  # earlier outputs untouched
    status = scene_status(layout, scene)
    adapt = status.stages["adapt"]
    assert (adapt.state, adapt.error_type) == ("failed", "BadInputError")
    assert "no usable training pairs" in adapt.message and adapt.fix == "add views with overlap"
    assert status.stages["predict"].state == "blocked" and status.stages["predict"].blocked_by == ("adapt",)
    assert status.stages["evaluate"].state == "done" and not status.complete
    assert status.stages["export"].state == "blocked"
    assert [s.scene for s in work_dir_status(layout)] == [scene]


def test_transient_error_is_retried(full_run, tmp_path, monkeypatch, fail_once) -> None:
    import selfgeom.stages.select_views as sv

    cfg = _clone(full_run[0], tmp_path / "work").replace(retries=2)
    layout = cfg.layout()
    (scene,) = layout.scene_ids()
    shutil.rmtree(layout.stage_dir(scene, "select_views"))
    calls = fail_once(sv, "run_select_views", OSError("stale NFS handle"))
    report = run_batch(cfg.replace(stages=("select_views",))).scenes[0]
    assert report.states() == {"ingest": "skipped", "baseline": "skipped", "select_views": "done"}
    assert report.stages["select_views"].attempts == 2 and len(calls) == 2

    def always(config, layout, scene):
        calls.append(1)
        raise OSError("disk gone")

    calls.clear()
    shutil.rmtree(layout.stage_dir(scene, "select_views"))
    monkeypatch.setattr(sv, "run_select_views", always)
    report = run_batch(cfg.replace(stages=("select_views",))).scenes[0]
    assert report.stages["select_views"].state == "failed" and len(calls) == 3  # 1 + 2 retries
    assert report.stages["select_views"].error_type == "OSError"


def test_status_of_an_interrupted_run(tmp_path) -> None:
    layout = RunLayout(tmp_path)
    scene = "s1"
    run = SceneRun(RunConfig(work_dir=str(tmp_path)), layout, scene, stages=("baseline",))
    run.start(get_spec("ingest"))
    dead = subprocess.Popen(["true"])
    dead.wait()
    path = layout.logs(scene) / "run.json"
    data = json.loads(path.read_text())
    data["stages"]["ingest"]["pid"] = dead.pid
    path.write_text(json.dumps(data))
    status = scene_status(layout, scene)
    assert status.stages["ingest"].state == "interrupted"
    assert status.stages["baseline"].state == "pending"
    data["stages"]["ingest"]["pid"] = os.getpid()
    path.write_text(json.dumps(data))
    assert scene_status(layout, scene).stages["ingest"].state == "running"
