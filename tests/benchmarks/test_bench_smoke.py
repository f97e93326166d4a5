"""Smoke runs of the benchmark scripts' core functions at the smallest sizes, so the scripts cannot rot.

One tiny synthetic scene (5 views of a walk at 128x96, seed 200100) and 1-iteration TTA runs; the
checks are on what each function must return, not on quality figures.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from selfgeom.pipeline.config import RunConfig
from selfgeom.tta.config import TTAConfig

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import _common as C
import bench_ablations
import bench_demo_matchers
import bench_gpu_adapt
import bench_pipeline
import bench_quality
import bench_tta_cost
import make_results

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = {
    "preset": "eval-indoor",
    "trajectory": "walk",
    "seed": C.BENCH_SEED0,
    "n_views": 5,
    "width": 128,
    "height": 96,
    "gt_points": 5000,
}

TINY_EXPORT = {"colmap": {"min_points": 10}}
"""The export's point floor lowered to what the tiny scene's matches triangulate (~20 points; default 50)."""


@pytest.fixture(scope="module")
def tiny_manifest(tmp_path_factory: pytest.TempPathFactory) -> Any:
    return C.synthetic_manifest(TINY, tmp_path_factory.mktemp("scenes"))


@pytest.fixture(scope="module")
def quality(tiny_manifest: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("quality")
    cfg = bench_quality.base_config(work, iterations=1, num_sample_points=2000).replace(export=TINY_EXPORT)
    scene = bench_quality.run_scene_rows(cfg, tiny_manifest)
    return {"cfg": cfg, "scene": scene, "summary": bench_quality.suite_summary([scene])}


def test_the_synthetic_suites_match_with_sift_and_real_scenes_with_the_default(tmp_path) -> None:
    syn = bench_quality.base_config(tmp_path).matcher
    real = bench_quality.base_config(tmp_path, real=True).matcher
    options = bench_quality.matcher_changes("lightglue", ["filter_threshold=0.7", "min_image_side_px=1024"])
    comparison = bench_quality.base_config(tmp_path, matcher=options).matcher
    assert syn.backend == C.SYNTHETIC_MATCHER["backend"] == "sift"
    # the suites adapt with the method's own sg-tiny preset, not the demo's guard split
    assert bench_quality.base_config(tmp_path).adapt.tta == TTAConfig.preset("sg-tiny")
    assert (real.backend, real.min_image_side_px, real.filter_threshold) == ("auto", 384, 0.1)
    assert (comparison.backend, comparison.min_image_side_px, comparison.filter_threshold) == ("lightglue", 1024, 0.7)


def test_quality_rows(quality: dict[str, Any]) -> None:
    scene, summary = quality["scene"], quality["summary"]
    for stage in ("baseline", "adapt", "predict", "evaluate"):
        assert scene["stages"]["pass1"][stage]["state"] == "done", scene["stages"]["pass1"][stage]
    assert scene["stages"]["pass2"]["predict"]["state"] == "done"  # guard on: a new predict key
    base = scene["metrics"]["baseline"]
    assert 0.0 <= base["pose/auc30"] <= 1.0 and base["depth/abs_rel"] > 0
    assert scene["guard"] is not None and scene["guard"]["source"] in ("adapted", "baseline")
    guarded = scene["metrics"]["self-geometry+guard"]
    expected = scene["metrics"]["self-geometry"] if scene["guard"]["source"] == "adapted" else base
    assert guarded["pose/auc30"] == pytest.approx(expected["pose/auc30"])
    for row in C.EXPORT_ROWS:  # the export stage of each source, then its evaluation
        assert scene["stages"][row]["export"]["state"] == "done", (row, scene["stages"][row])
        assert 0.0 <= scene["metrics"][row]["pose/auc30"] <= 1.0 and "depth/abs_rel" not in scene["metrics"][row]
    if scene["guard"]["source"] == "baseline":  # the guard kept the baseline: both exports adjust its cameras
        assert scene["metrics"]["export"] == scene["metrics"]["export-baseline"]
    assert scene["stages"]["pass3"]["adapt"]["state"] == "done"  # the paper's lr / rank: a new adapt key
    assert 0.0 <= scene["metrics"]["self-geometry-paper-hp"]["pose/auc30"] <= 1.0
    rows = bench_quality.table_rows(summary)
    assert rows[0][0] == bench_quality.ROW_LABELS["baseline"] and len(rows[0]) == len(bench_quality.HEADERS)
    labels = [r[0] for r in rows]
    assert bench_quality.ROW_LABELS["self-geometry-paper-hp"] in labels
    assert {bench_quality.ROW_LABELS[r] for r in C.EXPORT_ROWS} <= set(labels)
    assert summary["baseline"]["time_s"] > 0
    bound = scene["bound"]  # refined from both starts; the kept one's record is the row's
    assert set(bound["starts"]) == {"baseline", "adapted"}
    assert bound["starts"][bound["start"]]["pose/auc30"] == scene["metrics"]["free-bound"]["pose/auc30"]


def test_the_bound_is_cached_by_what_it_reads(quality: dict[str, Any], tiny_manifest: Any) -> None:
    """A rerun that changes only the guard reuses the bound; a TTA change or another adapt key does not."""
    cfg, scene = quality["cfg"], tiny_manifest.scene_id
    layout = cfg.layout()
    first = bench_quality.free_parameter_bound(cfg, layout, scene, tiny_manifest)
    assert "cached" not in first and set(first["starts"]) == {"baseline"}
    guard_only = cfg.replace(predict={"guard_rule": "combined", "guard_signal": "holdout"})
    again = bench_quality.free_parameter_bound(guard_only, layout, scene, tiny_manifest)
    assert again.pop("cached").endswith(".json") and again == first
    path = bench_quality._bound_cache_path(cfg, layout, scene, False)
    lr = cfg.replace(adapt={"tta": cfg.adapt.tta.replace(optim={"lr": 2 * cfg.adapt.tta.optim.lr}).to_dict()})
    assert bench_quality._bound_cache_path(lr, layout, scene, False) != path
    assert bench_quality._bound_cache_path(cfg, layout, scene, True) not in (None, path)  # keyed by the adapt stage


def _guard_scene(base: float | None, adapted: float | None, accepted: bool, checked: bool = True) -> dict[str, Any]:
    return {
        "metrics": {
            "baseline": None if base is None else {"pose/auc30": base},
            "self-geometry": None if adapted is None else {"pose/auc30": adapted},
        },
        "guard": {"checked": checked, "accepted": accepted},
    }


def test_guard_vs_gt_counts_each_decision() -> None:
    scenes = [
        _guard_scene(0.2, 0.4, True),  # kept a gain
        _guard_scene(0.5, 0.1, True),  # kept a loss
        _guard_scene(0.3, 0.6, False),  # dropped a gain
        _guard_scene(0.4, 0.2, False),  # dropped a loss
        _guard_scene(0.3, 0.3, True),  # tie
        _guard_scene(0.9, 0.0, True, checked=False),  # not checked: left out
        _guard_scene(None, 0.5, False),  # no baseline metrics: left out
    ]
    v = bench_quality.guard_vs_gt(scenes)
    assert v["n_scenes"] == 5 and v["ties"] == 1 and v["right"] == 2
    assert [v[k] for k in ("accepted_gain", "accepted_loss", "rejected_gain", "rejected_loss")] == [1, 1, 1, 1]
    assert v["baseline"] == pytest.approx((0.2 + 0.5 + 0.3 + 0.4 + 0.3) / 5)
    assert v["guard"] == pytest.approx((0.4 + 0.1 + 0.3 + 0.4 + 0.3) / 5)
    assert v["oracle"] == pytest.approx((0.4 + 0.5 + 0.6 + 0.4 + 0.3) / 5)
    line = bench_quality.guard_vs_gt_line(v)
    assert "right on 2" in line and "wrong on 2" in line and "1 ties" in line
    assert bench_quality.guard_vs_gt_line(bench_quality.guard_vs_gt([])).endswith("no checked scene has both rows")


@pytest.fixture(scope="module")
def ablations(tiny_manifest: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    variants = bench_ablations.variant_specs(["ours", "filter-raw", "ours-seed1"])
    res = bench_ablations.run_scene_variants(tiny_manifest, tmp_path_factory.mktemp("abl"), variants, 1, 2000)
    return {"scene": res, "summary": bench_ablations.summarise([res], list(variants)), "variants": variants}


def test_ablation_variants(ablations: dict[str, Any]) -> None:
    res, summary = ablations["scene"], ablations["summary"]
    assert set(res["variants"]) == {"ours", "filter-raw", "ours-seed1"}
    assert all(v["ok"] for v in res["variants"].values())
    assert res["variants"]["ours-seed1"]["stages"]["adapt"]["state"] == "done"  # another seed: a new adapt key
    noise = summary["blocks"]["noise"]
    assert noise["noise"] and set(noise["order_ours"]) == {"ours", "ours-seed1"} and noise["order_paper"] == []
    for block in bench_ablations.NOISE_BLOCKS["noise"]:  # the floor of the blocks that sample views alike
        assert summary["blocks"][block]["noise_floor"] == noise["score_spread"]
    assert (
        noise["noise_floor"] is None
        and bench_ablations.variant_config(RunConfig(), None, None, 3, seed=2).adapt.tta.seed == 2
    )
    raw = summary["filter_quality"]["filter-raw"]
    assert raw["n_kept"] == raw["n_raw"] > 0 and raw["recall"] == 1.0  # raw keeps every match
    ours = summary["filter_quality"]["ours"]
    assert ours["n_kept"] <= ours["n_raw"] and 0.0 <= ours["precision"] <= 1.0
    assert summary["blocks"]["filtering"]["order_ours"][0] in ("ours", "filter-raw")
    cfg = bench_ablations.variant_config(RunConfig(), "gd-bidirectional", None, 3)
    assert cfg.adapt.tta.gd == "bidirectional" and cfg.adapt.tta.optim.iterations == 3
    assert cfg.adapt.tta.lora.r == 16 and not cfg.adapt.tta.guard.enabled


@pytest.fixture(scope="module")
def demo_seeds(tiny_manifest: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("demo_seeds") / "sift"
    configs = [
        bench_demo_matchers.seed_config(work, bench_demo_matchers.MATCHERS["sift"], s, 1).replace(export=TINY_EXPORT)
        for s in (0, 1)
    ]
    rows = [bench_demo_matchers.run_seed(cfg, tiny_manifest) for cfg in configs]
    return {"configs": configs, "rows": rows}


def test_demo_matchers_rows_and_summary(demo_seeds: dict[str, Any], tmp_path: Path) -> None:
    cfg, rows = demo_seeds["configs"][1], demo_seeds["rows"]
    assert (cfg.adapt.tta.seed, cfg.adapt.tta.optim.iterations, cfg.matcher.backend) == (1, 1, "sift")
    demo_tta = RunConfig.preset("demo").adapt.tta  # the demo's TTA settings, its guard split included
    assert cfg.adapt.tta.guard == demo_tta.guard and cfg.adapt.tta.guard.min_train_pairs_per_view == 1
    assert cfg.adapt.tta.replace(seed=0, optim={"iterations": demo_tta.optim.iterations}) == demo_tta
    assert [r["seed"] for r in rows] == [0, 1]
    assert all(set(r["failed"]) <= {"colmap_reference"} for r in rows)  # COLMAP gives up on this tiny scene
    assert rows[0]["baseline"] == rows[1]["baseline"]  # the seed changes only the adaptation
    for r in rows:
        assert isinstance(r["kept"], bool) and r["reason"] and r["adapt_s"] > 0, r
        expected = r["self-geometry"] if r["kept"] else r["baseline"]
        assert r["self-geometry+guard"]["pose/auc30"] == pytest.approx(expected["pose/auc30"])
        assert all(0.0 <= r[row]["pose/auc30"] <= 1.0 for row in C.EXPORT_ROWS), r
        if not r["kept"]:  # both exports adjust the baseline's cameras
            assert r["export"] == r["export-baseline"]
    s = bench_demo_matchers.summarise(rows)
    raw = [r["self-geometry"]["pose/auc30"] for r in rows]
    assert s["seeds"] == 2 and s["raw_auc30_min"] == min(raw) and s["raw_auc30_max"] == max(raw)
    assert s["kept"] == sum(r["kept"] for r in rows)
    base = s["baseline_auc30"]
    guarded = [r["self-geometry+guard"]["pose/auc30"] for r in rows]
    assert s["meets_target"] == sum(g >= bench_demo_matchers.GAIN * base for g in guarded)
    assert s["export_auc30_mean"] == pytest.approx(C.mean(r["export"]["pose/auc30"] for r in rows))
    table = bench_demo_matchers.summary_rows({"sift": s, "none": {"seeds": 0}})
    assert [len(r) for r in table] == [len(bench_demo_matchers.SUMMARY_HEADERS)] * 2
    assert bench_demo_matchers.summarise([]) == {"seeds": 0}
    # one record per matcher, merged: both matchers' rows, the summary recomputed
    record = {"benchmark": "bench_demo_matchers", "small": False, "seeds": [0, 1], "wall_s": 1.0}
    config = {"matchers": {"sift": {}}, "scene": "x", "iterations": 1, "torch_threads": 1, "gain_target": 1.1}
    record |= {"machine": C.machine_record(), "config": config}
    other = {**record, "config": {**record["config"], "matchers": {"aliked-lightglue": {}}}}
    paths = []
    for name, rec in (("sift", record), ("aliked-lightglue", other)):
        paths.append(C.write_json("x", {**rec, "per_matcher": {name: rows}, "summary": {}}, tmp_path / f"{name}.json"))
    assert bench_demo_matchers.merge(paths, tmp_path / "merged.json") == 0
    merged = json.loads((tmp_path / "merged.json").read_text())
    assert set(merged["per_matcher"]) == set(merged["config"]["matchers"]) == {"sift", "aliked-lightglue"}
    assert merged["summary"]["aliked-lightglue"]["kept"] == s["kept"]
    table = bench_demo_matchers.seed_rows(merged["per_matcher"])
    assert [r[0] for r in table] == ["0", "1"] and all(len(r) == 3 for r in table)
    foreign = {**other, "machine": {**other["machine"], "git": {"commit": "0" * 40}}}
    paths[1].write_text(json.dumps({**foreign, "per_matcher": {"aliked-lightglue": rows}, "summary": {}}))
    with pytest.raises(SystemExit, match="other commits"):
        bench_demo_matchers.merge(paths, tmp_path / "merged2.json")
    section = "\n".join(make_results.demo_matchers_section(merged))
    assert section.startswith("## Demo scene over TTA seeds, per matcher (") and "| aliked-lightglue | 2 |" in section
    assert "training pair" not in section  # a record without guard settings: the split that starves views
    two = {**merged, "config": {**merged["config"], "torch_threads": 2, "guard": {"min_train_pairs_per_view": 1}}}
    section = "\n".join(make_results.demo_matchers_section(two))
    assert section.startswith("## Demo scene over TTA seeds, per matcher, 2 torch threads")
    assert "leaving every view at least 1 training pair," in section and "2 torch threads;" in section


def test_the_pairs_section_names_a_thread_count_other_than_one() -> None:
    record = json.loads((BENCH / "results" / "bench_pairs_fast_threads2.json").read_text())
    assert make_results.pairs_section(record)[0] == "## Long captures (bench_pairs, matcher config: fast, 2 threads)"
    one = {**record, "machine": {**record["machine"], "torch_threads": 1}}
    assert make_results.pairs_section(one)[0] == "## Long captures (bench_pairs, matcher config: fast)"


@pytest.fixture(scope="module")
def cost(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    scene, work = bench_tta_cost.prepare_scene(tmp_path_factory.mktemp("cost"))
    return bench_tta_cost.measure_case(work, scene, "sg-tiny", reps=1, max_views=4)


def test_tta_cost_case(cost: dict[str, Any]) -> None:
    assert cost["reps"] == 1 and len(cost["references"]) == 1
    ref = cost["references"][0]
    assert ref["fwd_s"] < ref["fwd1_s"] < ref["fwd2_s"] < ref["fwd3_s"]
    assert math.isfinite(cost["ratio_vs_fwd2"]) and cost["ratio_vs_fwd2"] > 0
    assert cost["lora_params"] > 0 and cost["peak_rss_mib"] > 0
    headers, rows = bench_tta_cost.table([cost])
    assert len(rows[0]) == len(headers)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    stages = ("ingest", "baseline", "match", "filter", "select_views", "adapt")
    return bench_pipeline.run(
        tmp_path_factory.mktemp("demo") / "w", iterations=1, num_sample_points=2000, stages=stages
    )


def test_pipeline_rerun_is_cached(pipeline: dict[str, Any]) -> None:
    assert pipeline["exit_codes"] == [0, 0]
    assert all(v["state"] == "done" for v in pipeline["stages_first"].values())
    assert pipeline["all_skipped_on_rerun"] and pipeline["rerun_ratio"] < 1.0
    cx = pipeline["complexity_s"]
    assert cx["total_s"] == pytest.approx(cx["init_s"] + cx["fan_s"] + cx["gdo_s"]) and cx["gdo_s"] > 0
    assert pipeline["adapt_iterations"] == 1


def test_gpu_script_writes_that_it_did_not_run_without_cuda(tmp_path: Path) -> None:
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    out = tmp_path / "gpu.json"
    assert bench_gpu_adapt.main(["--models", "da3-small", "vggt", "pi3", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["ran"] is False and "no CUDA device" in d["reason"]
    assert set(d["paper"]) == {"vggt", "pi3", "da3-giant", "da3-large", "da3-base", "da3-small"}
    assert d["paper"]["da3-giant"]["total_min"] == 1.65
    for model, pkg in (("vggt", "vggt"), ("pi3", "pi3")):
        if importlib.util.find_spec(pkg) is None:
            assert model in d["models_skipped"]
    assert "Not run: no CUDA device" in "\n".join(make_results.gpu_section(d))


def test_make_results_renders_every_section(
    quality: dict[str, Any], ablations: dict[str, Any], cost: dict[str, Any], pipeline: dict[str, Any], tmp_path: Path
) -> None:
    machine = C.machine_record()
    q = {
        "benchmark": "bench_quality",
        "seeds": [TINY["seed"]],
        "wall_s": 1.0,
        "machine": machine,
        "config": {
            "views": 5,
            "synthetic_hw": [96, 128],
            "tta_preset": "sg-tiny",
            "iterations": 1,
            "eval_modes": list(C.FAST_MODES),
            "num_sample_points": 2000,
            "real_image_scale": 0.25,
        },
        "suites": {"synthetic": {"scenes": [quality["scene"]], "summary": quality["summary"]}},
        "da3_small_timing": None,
    }
    shipped = C.sg_tiny_weights_sha256()
    assert shipped is not None and machine["sg_tiny_weights_sha256"] == shipped
    a = {
        "benchmark": "bench_ablations",
        "seeds": [TINY["seed"]],
        "wall_s": 1.0,
        "machine": {**machine, "sg_tiny_weights_sha256": "0" * 64},  # measured with other weights
        "config": {"iterations": 1, "preset_iterations": 50, "eval_modes": list(C.FAST_MODES)},
        "paper_reference": "VGGT on ETH3D",
        "paper_columns": [k for k, _ in bench_ablations.PAPER_COLUMNS],
        "paper_baseline": list(bench_ablations.PAPER_BASELINE),
        "scenes": [ablations["scene"]],
        "summary": ablations["summary"],
    }
    c = {
        "benchmark": "bench_tta_cost",
        "machine": machine,
        "config": {"reps": 1, "target_ratio": 1.25},
        "cases": [cost],
    }
    p = {
        "benchmark": "bench_pipeline",
        "machine": machine,
        "config": {"iterations": 1, "num_sample_points": 2000},
        **pipeline,
    }
    results = tmp_path / "results"
    for name, payload in (("bench_quality", q), ("bench_ablations", a), ("bench_tta_cost", c), ("bench_pipeline", p)):
        C.write_json(name, payload, results / f"{name}.json")
    out = tmp_path / "RESULTS.md"
    assert make_results.main(["--results", str(results), "--out", str(out)]) == 0
    text = out.read_text()
    for heading in (
        "## Where we differ from the paper",
        "## Quality (bench_quality)",
        "## Ablations (bench_ablations)",
        "## TTA iteration cost",
        "## End-to-end demo",
        "## GPU adaptation",
        "### filtering",
    ):
        assert heading in text, heading
    assert "Not run: no GPU" in text and "sg-tiny (baseline)" in text
    assert "- losses, gd, filtering: `ours` scores" in text and "over TTA seeds; outside that range:" in text
    assert "Noise floor: the same variant over TTA seeds spreads" in text
    assert "guard vs GT pose/auc30 on 1 checked scenes" in text or "guard vs GT: no checked scene" in text
    assert "Exported models (bundle adjustment on the filtered matches), pose/auc30 on 1 scenes" in text
    assert "(measured AUC@30, synthetic: baseline" in text and "the paper's values" in text
    # only the section measured with other weights says so, right under its heading
    assert text.count("**Stale:**") == 1 and "- Stale (measured with other sg-tiny weights" in text
    ablations_section = text.split("## Ablations (bench_ablations)\n\n", 1)[1]
    assert ablations_section.startswith("**Stale:** measured with other sg-tiny")


def test_gpu_table_is_one_table_in_the_script_and_results() -> None:
    case = {
        "model": "da3-small", "precision": "bf16", "input_hw": [378, 504], "views": 40, "lora_params_m": 1.18,
        "init_s": 12.0, "fan_s": 0.6, "gdo_50_extrapolated_s": 30.0, "total_50_extrapolated_s": 42.6,
        "peak_memory_gib": 9.5,
    }  # fmt: skip
    d = {
        "ran": True,
        "device": "NVIDIA H100",
        "machine": C.machine_record(),
        "cases": [case],
        "paper": bench_gpu_adapt._paper(),
    }
    headers, rows = bench_gpu_adapt.table_rows(d["cases"], d["paper"])
    assert len(rows[0]) == len(headers)
    cells = dict(zip(headers, rows[0], strict=True))
    assert cells["Total min"] == C.fmt(0.71, 2) and cells["paper Total min"] == C.fmt(0.49, 2)
    section = "\n".join(make_results.gpu_section(d))
    assert C.markdown_table(headers, rows) in section


def test_gpu_script_dry_run_on_the_cpu_measures_every_column(tmp_path: Path) -> None:
    """``--device cpu`` runs the whole measuring path (prepare, baseline, 2 TTA iterations: the first is
    the warm-up the extrapolation leaves out, table):
    what a CUDA run does, minus the CUDA calls."""
    out = tmp_path / "gpu.json"
    argv = ["--device", "cpu", "--models", "da3-small", "--views", "12", "--iterations", "2", "--long-side", "126",
            "--render", "192", "256", "--work", str(tmp_path / "work"), "--out", str(out)]  # fmt: skip
    assert bench_gpu_adapt.main(argv) == 0
    d = json.loads(out.read_text())
    assert d["ran"] is True and d["device"] == "cpu (dry run)"
    (case,) = d["cases"]
    assert case["model"].startswith("da3-small") and case["views"] == 12
    assert case["total_50_extrapolated_s"] > case["init_s"] > 0 and case["lora_params_m"] > 0
    headers, rows = bench_gpu_adapt.table_rows(d["cases"], d["paper"])
    assert "-" not in rows[0][: headers.index("paper GDO min")]  # every measured cell has a value
