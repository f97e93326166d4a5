"""Scene and batch HTML reports on a fake run root written with the real artifact writers."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from selfgeom.artifacts.ingest import read_manifest
from selfgeom.artifacts.select_views import read_selected_views
from selfgeom.errors import ConfigError
from selfgeom.eval.tables import write_metrics
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import StageRecord
from selfgeom.report import ReportConfig, build_batch_report, build_scene_report, stage_states
from tests.report.fake_run import COLMAP_UNREGISTERED, METRICS, build_bare_scene, build_full_scene, write_run_record
from tests.report.htmlparse import parse

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SECTIONS = ["overview", "metrics", "adaptation", "views", "trajectories", "depth", "outputs"]
FIGURES = {"history.png", "grad_conflict.png", "so3_bins.png", "trajectories.png", "depth_errors.png"}
FAILED_SECTION = "This section could not be built"
CHEAP = ReportConfig(dpi=40, depth_views=1)
"""Small figures for the tests that do not look at them."""


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[RunLayout, str]:
    layout = RunLayout(tmp_path_factory.mktemp("run"))
    scene = build_full_scene(layout)
    build_bare_scene(layout, "bare-scene")
    return layout, scene


@pytest.fixture(scope="module")
def report(run) -> Path:
    layout, scene = run
    return build_scene_report(layout, scene)


def _copy_scene(run, tmp_path: Path, name: str | None = None) -> tuple[RunLayout, str]:
    layout, scene = run
    other = RunLayout(tmp_path / "copy")
    shutil.copytree(layout.scene_dir(scene), other.root / (name or scene))
    return other, name or scene


def test_scene_report_has_every_section_and_valid_figures(run, report) -> None:
    layout, scene = run
    assert report == layout.report_dir(scene) / "index.html"
    text = report.read_text(encoding="utf-8")
    sections, _ = parse(text)
    assert list(sections) == SECTIONS
    assert FAILED_SECTION not in text
    srcs = [src for s in sections.values() for src in s.images]
    assert {Path(s).name for s in srcs} == FIGURES
    for src in srcs:
        path = report.parent / src
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.format == "PNG" and min(im.size) > 200
    assert {p.name for p in (report.parent / "figures").iterdir()} == FIGURES


def test_metric_table_values_equal_the_inputs(report) -> None:
    sections, _ = parse(report.read_text(encoding="utf-8"))
    summary, full = sections["metrics"].tables
    header = [c.text for c in full[0]]
    methods = header[2:]
    assert methods == ["baseline", "self-geometry", "colmap"]
    seen = set()
    for row in full[1:]:
        mode, metric = row[0].text, row[1].text
        for method, cell in zip(methods, row[2:], strict=True):
            expected = METRICS[method].get((mode, metric))
            if expected is None:
                assert cell.text == "-"
            else:
                assert float(cell.attrs["title"]) == expected
                seen.add((method, mode, metric))
    assert seen == {(m, mode, metric) for m, vals in METRICS.items() for mode, metric in vals}
    by_method = {row[0].text: row for row in summary[1:]}
    auc03, fscore_posed, abs_rel = (
        by_method["self-geometry"][1],
        by_method["self-geometry"][4],
        by_method["self-geometry"][5],
    )
    assert auc03.text == "0.2500 (+100.0%)" and auc03.attrs["class"] == "better"
    assert fscore_posed.text == "0.3000 (-14.3%)" and fscore_posed.attrs["class"] == "worse"
    assert abs_rel.text == "0.1000 (-50.0%)" and abs_rel.attrs["class"] == "better"  # lower is better
    assert "(" not in by_method["baseline"][1].text


def test_adaptation_view_and_depth_sections_show_the_artifacts(run, report) -> None:
    layout, scene = run
    target = read_selected_views(layout, scene).target
    sections, _ = parse(report.read_text(encoding="utf-8"))
    adapt = sections["adaptation"].text
    assert "skipped: too few matches in the sampled views" in adapt
    assert "obtuse (conflict, red) in 45.5%" in adapt  # 5 of the 11 finite cosines are negative
    assert "mvc_adapted" in adapt and "best_iteration" in adapt
    views = sections["views"]
    summary = {r[0].text: r[1].text for r in views.tables[0]}
    assert summary["target view"] == f"{target} (view_{target:03d})"
    assert summary["bin width"].startswith("15 deg (12 bins")
    per_view = views.tables[1][1:]
    assert len(per_view) == 12 and [r[3].text for r in per_view].count("target") == 1
    assert per_view[target][3].text == "target"
    depth_rows = sections["depth"].tables[0][1:]
    shown = [int(r[0].text) for r in depth_rows]
    assert shown[0] == target and len(shown) == 4 == len(set(shown))  # the target first
    base, adapted = (np.array([float(r[k].attrs["title"]) for r in depth_rows]) for k in (2, 3))
    assert np.all(adapted < base)  # the fake adapted depth has 6x less noise
    traj = {r[0].text: (int(r[1].text), float(r[2].attrs["title"])) for r in sections["trajectories"].tables[0][1:]}
    assert set(traj) == {"baseline", "adapted", "COLMAP"}
    assert traj["adapted"][1] < traj["baseline"][1] and traj["baseline"][0] == 12
    assert traj["COLMAP"][0] == 12 - len(COLMAP_UNREGISTERED) and traj["COLMAP"][1] < 1e-9  # GT scaled by 2
    assert "unregistered" in sections["outputs"].text


def test_stage_states_and_text_is_escaped(run, report) -> None:
    layout, scene = run
    states = {s.stage: s for s in stage_states(layout, scene)}
    assert states["ingest"].state == "done" and states["match"].state == "pending"
    assert states["export"].state == "failed" and "no tracks" in states["export"].detail
    text = report.read_text(encoding="utf-8")
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert "a note &lt;with&gt; markup" in text
    sections, _ = parse(text)
    assert "the export stage failed: BadInputError: no tracks <script>alert(1)</script>" in sections["outputs"].text


def test_missing_artifacts_give_sections_that_say_so(run, tmp_path) -> None:
    layout, _ = run
    bare = parse(build_scene_report(layout, "bare-scene").read_text(encoding="utf-8"))[0]
    assert list(bare) == SECTIONS
    assert not any(FAILED_SECTION in s.text for s in bare.values())
    assert "No metrics: the evaluate stage has not run" in bare["metrics"].text
    assert "No scene manifest: the ingest stage failed: BadInputError: corrupt image view_003.png" in bare["depth"].text
    assert "No baseline predictions: the baseline stage is blocked (blocked by ingest)" in bare["trajectories"].text
    assert "the adapt stage has not run" in bare["adaptation"].text

    other, name = _copy_scene(run, tmp_path)
    for stage in ("adapt", "predict", "select_views", "evaluate"):
        shutil.rmtree(other.stage_dir(name, stage))
    page = build_scene_report(other, name, config=CHEAP)
    sections = parse(page.read_text(encoding="utf-8"))[0]
    assert not any(FAILED_SECTION in s.text for s in sections.values())
    assert "No adaptation history: the adapt stage has not run" in sections["adaptation"].text
    assert "No view selection: the select_views stage has not run" in sections["views"].text
    assert "No adapted predictions: the predict stage has not run" in sections["depth"].text
    assert [c.text for c in sections["depth"].tables[0][0]][2:] == ["baseline AbsRel (median-scaled)"]
    assert {Path(s).name for s in sections["trajectories"].images} == {"trajectories.png"}
    assert {p.name for p in (page.parent / "figures").iterdir()} == {"trajectories.png", "depth_errors.png"}


def test_without_gt_the_colmap_reference_is_the_reference(run, tmp_path) -> None:
    other, name = _copy_scene(run, tmp_path)
    manifest = read_manifest(other, name)
    no_gt = dataclasses.replace(manifest, views=tuple(dataclasses.replace(v, gt=None) for v in manifest.views))
    no_gt.save(other.manifest(name))
    sections = parse(build_scene_report(other, name, config=CHEAP).read_text(encoding="utf-8"))[0]
    assert not any(FAILED_SECTION in s.text for s in sections.values())
    assert "aligned onto COLMAP" in sections["trajectories"].text
    rows = {r[0].text: int(r[1].text) for r in sections["trajectories"].tables[0][1:]}
    assert rows == {"baseline": 12 - len(COLMAP_UNREGISTERED), "adapted": 12 - len(COLMAP_UNREGISTERED)}
    assert "No GT depth for this scene" in sections["depth"].text


def test_an_unreadable_artifact_fails_only_its_section(run, tmp_path) -> None:
    other, name = _copy_scene(run, tmp_path)
    other.adapt_history(name).write_bytes(b"not a parquet file")
    sections = parse(build_scene_report(other, name, config=CHEAP).read_text(encoding="utf-8"))[0]
    assert FAILED_SECTION in sections["adaptation"].text
    assert [k for k, s in sections.items() if FAILED_SECTION in s.text] == ["adaptation"]


def test_two_builds_give_identical_files(run, report, tmp_path) -> None:
    layout, scene = run
    again = build_scene_report(layout, scene, tmp_path / "again")
    assert again.read_bytes() == report.read_bytes()
    for name in FIGURES:
        assert (again.parent / "figures" / name).read_bytes() == (report.parent / "figures" / name).read_bytes()


def test_batch_report_tables_means_and_links(run, tmp_path) -> None:
    other, first = _copy_scene(run, tmp_path)
    _, second = _copy_scene(run, tmp_path, "second-scene")
    shift = {m: {k: v + 0.1 for k, v in vals.items()} for m, vals in METRICS.items()}
    rows = [
        {"dataset": "eth3d", "scene": second, "method": m, "mode": mode, "metric": metric, "value": v}
        for m, vals in shift.items()
        for (mode, metric), v in vals.items()
    ]
    write_metrics(other.metrics(second), rows, stage_key="fake", config_json="{}")
    build_bare_scene(other, "bare-scene")
    index = build_batch_report(other, config=CHEAP)
    assert index == other.batch_report_dir() / "index.html"
    sections, links = parse(index.read_text(encoding="utf-8"))
    assert sorted(links[2:]) == sorted(f"scenes/{s}/index.html" for s in ("bare-scene", first, second))
    for link in links[2:]:
        assert (index.parent / link).is_file()
    stages = sections["stages"].tables[0]
    header = [c.text for c in stages[0]][1:]
    status = {r[0].text: dict(zip(header, (c.text for c in r[1:]), strict=True)) for r in stages[1:]}
    assert status["bare-scene"]["ingest"] == "failed" and status["bare-scene"]["baseline"] == "blocked"
    assert status[first]["export"] == "failed" and status[first]["adapt"] == "done"
    table = sections["metrics"].tables[0]
    assert [c.text for c in table[0]] == ["scene", "method", "AUC@3", "AUC@30", "F1 w/o p.", "F1 w/ p.", "AbsRel"]
    cells = {(r[0].text, r[1].text): r[2:] for r in table[1:]}
    assert float(cells[(second, "colmap")][0].attrs["title"]) == METRICS["colmap"][("pose", "auc03")] + 0.1
    assert cells[(second, "colmap")][2].text == "-"
    mean = cells[("mean, all scenes", "self-geometry")]
    expected = np.mean([METRICS["self-geometry"][("pose", "auc30")], shift["self-geometry"][("pose", "auc30")]])
    assert float(mean[1].attrs["title"]) == pytest.approx(expected, abs=1e-15)
    assert set(cells) >= {(f"mean, {g}", m) for g in ("all scenes", "eth3d", "synthetic") for m in METRICS}
    per_dataset = cells[("mean, eth3d", "self-geometry")]  # one scene: its own values, Δ% against its baseline
    assert float(per_dataset[1].attrs["title"]) == shift["self-geometry"][("pose", "auc30")]
    assert per_dataset[1].text == cells[(second, "self-geometry")][1].text
    assert ("bare-scene", "baseline") not in cells


def test_batch_report_lists_scenes_without_a_directory(run, tmp_path) -> None:
    layout, _ = run
    index = build_batch_report(layout, ["bare-scene", "no-such-scene"], tmp_path / "batch")
    sections, _ = parse(index.read_text(encoding="utf-8"))
    assert "no-such-scene: scene 'no-such-scene' has no directory" in sections["stages"].text
    assert [r[0].text for r in sections["stages"].tables[0][1:]] == ["bare-scene"]
    assert "No scene has metrics yet." in sections["metrics"].text


def test_report_config_is_validated() -> None:
    assert ReportConfig.from_dict({"depth_views": 2}).depth_views == 2
    for bad in ({"depth_views": 0}, {"dpi": 5}, {"depth_error_vmax": 0.0}, {"colour": "red"}):
        with pytest.raises(ConfigError):
            ReportConfig.from_dict(bad)


def test_stage_states_follow_the_run_record(run, tmp_path) -> None:
    other, name = _copy_scene(run, tmp_path)
    write_run_record(other, name, [StageRecord(stage="adapt", state="failed", error_type="OSError", message="disk")])
    states = {s.stage: s for s in stage_states(other, name)}
    assert states["adapt"].state == "failed" and states["adapt"].detail == "OSError: disk"  # the latest run failed
    assert states["export"].state == "pending" and states["predict"].state == "done"
    (other.logs(name) / "run.json").write_text("{not json", encoding="utf-8")
    states = {s.stage: s.state for s in stage_states(other, name)}
    assert states["adapt"] == "done" and states["match"] == "pending"
