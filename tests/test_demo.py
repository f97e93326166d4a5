"""The demo end to end (every stage, the paper-style table, the report), its cached rerun, and the
work-directory commands (export, eval, report, status) on its output."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pycolmap
import pytest

from selfgeom.artifacts.evaluate import read_scene_metrics
from selfgeom.artifacts.export import model_dir
from selfgeom.cli import main
from selfgeom.demo import DemoConfig, run_demo, run_demo_stages
from selfgeom.pipeline.config import RunConfig
from selfgeom.pipeline.stages import STAGE_ORDER, specs


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    import torch

    from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate

    torch.set_num_threads(1)
    # 8 views: COLMAP's global mapper reconstructs this walk (fewer views failed).
    cfg = SyntheticSceneConfig.preset("demo", trajectory="walk", n_views=8, width=160, height=120, gt_points=20_000)
    return Path(load_or_generate(cfg, tmp_path_factory.mktemp("scenes")).root)


def _smoke_demo(work: Path, scene_dir: Path) -> DemoConfig:
    smoke = RunConfig.preset("smoke")
    stage_fields = {f.name for f in dataclasses.fields(DemoConfig)} & {f.name for f in dataclasses.fields(RunConfig)}
    nested = {k: getattr(smoke, k) for k in stage_fields if k not in ("work_dir", "stages")}
    return DemoConfig(work_dir=str(work), scene_dir=str(scene_dir), **nested)


def test_demo_runs_every_stage_and_prints_the_table(tmp_path, scene_dir, capsys, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "250")
    cfg = _smoke_demo(tmp_path / "work", scene_dir)
    t0 = time.monotonic()
    assert run_demo(cfg) == 0
    first_s = time.monotonic() - t0
    out = capsys.readouterr().out
    for text in ("geometry self-check", "computed", "AUC@3", "AUC@30", "AbsRel", "F1", "self-geometry", "colmap",
                 "no-regression guard", "5,000 sampled surface points", "HTML report:", "COLMAP model"):  # fmt: skip
        assert text in out, text
    layout = cfg.run_config().layout()
    (scene,) = layout.scene_ids()
    printed = model_dir(layout, scene)
    assert f"COLMAP model (pycolmap.Reconstruction opens it): {printed}" in out
    assert pycolmap.Reconstruction(printed).num_images() == 8  # the printed path is a model pycolmap opens
    rows, _ = read_scene_metrics(layout, scene)
    methods = {r["method"] for r in rows}
    assert methods == {"baseline", "self-geometry", "export", "colmap"}
    assert (layout.report_dir(scene) / "index.html").is_file()
    for spec in specs():  # every stage writes exactly what its spec declares (besides its marker)
        written = {p.name for p in layout.stage_dir(scene, spec.name).iterdir()} - {"_SUCCESS.json", "_WARNINGS.json"}
        assert written == set(spec.outputs), spec.name

    # The second run computes nothing.
    t0 = time.monotonic()
    scene2, report = run_demo_stages(cfg)
    cached_s = time.monotonic() - t0
    assert scene2 == scene and report.states() == {s: "skipped" for s in STAGE_ORDER}
    assert cached_s < max(4.0, first_s / 4), (cached_s, first_s)

    # The work-directory commands on the demo's output.
    work = cfg.work_dir
    assert main(["export", work, "--export.colmap.refine"]) == 0  # same config: the export is current
    assert "cached" in capsys.readouterr().out
    assert main(["eval", work, "--evaluate.num-sample-points", "5000", "--evaluate.modes", "pose"]) == 0
    out = capsys.readouterr().out
    assert "AUC@30" in out and "self-geometry" in out
    assert main(["report", work]) == 0
    assert "report:" in capsys.readouterr().out
    assert (Path(work) / "_report" / "index.html").is_file()
    assert main(["status", work]) == 0
    out = capsys.readouterr().out
    assert scene in out and "FAILED" not in out
