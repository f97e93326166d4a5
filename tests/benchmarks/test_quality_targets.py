"""RESULTS.md's line of the method's targets, computed from a handmade bench_quality suite."""

from __future__ import annotations

import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import bench_quality  # noqa: E402
import make_results  # noqa: E402
import pytest


def _scene(name: str, base: float, adapted: float, accepted: bool, bound: float) -> dict:
    guarded = adapted if accepted else base
    return {
        "scene": name,
        "metrics": {
            "baseline": {"pose/auc30": base, "pose/auc03": 0.0},
            "self-geometry": {"pose/auc30": adapted, "pose/auc03": 0.02},
            "self-geometry+guard": {"pose/auc30": guarded, "pose/auc03": 0.02 if accepted else 0.0},
            "free-bound": {"pose/auc30": bound},
        },
        "time_s": {},
        "guard": {"checked": True, "accepted": accepted},
    }


def test_targets_line_counts_losers_bound_share_and_guard_decisions():
    scenes = [
        _scene("a", 0.2, 0.4, True, 0.5),  # kept gain
        _scene("b", 0.2, 0.1, False, 0.3),  # dropped loss
        _scene("c", 0.4, 0.3, True, 0.5),  # kept loss: loses 25 %
    ]
    summary = bench_quality.suite_summary(scenes)
    text = make_results.acceptance_lines(summary, scenes)[0]
    # guarded AUC@30: (0.4 + 0.2 + 0.3) / 3 = 0.3 vs 0.8 / 3: +12.5 %
    assert "+12 %" in text or "+13 %" in text
    assert "1 of 3 scenes lose > 10 % of their AUC@30 (c)" in text
    # bound gain 1.3/3 - 0.8/3 = 0.5/3; guarded gain 0.1/3: share 0.2
    assert "gain reached: 0.200" in text
    assert "guard right on 2 of 3" in text


def test_targets_line_is_absent_without_a_guarded_row():
    scenes = [_scene("a", 0.2, 0.4, True, 0.5)]
    summary = bench_quality.suite_summary(scenes)
    summary["self-geometry+guard"]["metrics"] = {}
    assert make_results.acceptance_lines(summary, scenes) == []


def test_matcher_comparison_uses_the_scenes_both_runs_have():
    a = [_scene("a", 0.2, 0.4, True, 0.5), _scene("b", 0.2, 0.1, False, 0.3)]
    b = [_scene("b", 0.2, 0.3, True, 0.4), _scene("c", 0.5, 0.6, True, 0.7)]

    def run(scenes, backend):
        return {
            "config": {"matcher_backend": backend},
            "machine": {},
            "suites": {"synthetic": {"scenes": scenes, "summary": bench_quality.suite_summary(scenes)}},
        }

    lines = make_results.matcher_comparison_section(run(a, "lightglue"), run(b, "sift"), "bench_quality_sift")
    text = "\n".join(lines)
    assert "(1 scenes)" in text  # only "b" is in both
    assert "ALIKED + LightGlue vs SIFT (1 scenes)" in text
    assert "| ALIKED + LightGlue: guard right (vs GT AUC@30) | 1 of 1 |" in text  # dropped a loss
    assert "| SIFT (`bench_quality_sift.json`): +Self-Geometry | 1 |" in text
    assert make_results.matcher_comparison_section(run(a[:1], "lightglue"), run(b[1:], "sift"), "x") == []


def test_recorded_commands_carry_no_machine_directory(tmp_path):
    import _common as C

    shared = C.REPO.parent / "shared" / "data" / "real"
    cmd = C.python_cmd("bench_export.py", "--work-dir", str(tmp_path), "--real", str(shared), "--n", "3")
    assert cmd.endswith("benchmarks/bench_export.py --work-dir DIR --real ../shared/data/real --n 3")
    assert str(tmp_path) not in cmd


def test_other_guard_rules_and_signals_are_scored_on_the_recorded_medians():
    a = _scene("a", 0.2, 0.4, True, 0.5)  # MVC much better, EC slightly worse: combined keeps, both drops
    a["guard"].update(mvc_base=8.0, mvc_adapted=4.0, ec_base=1.0, ec_adapted=1.2, rule="combined")
    b = _scene("b", 0.3, 0.2, True, 0.4)  # both better, GT worse; the COLMAP reference rejects it
    b["guard"].update(mvc_base=3.0, mvc_adapted=1.0, ec_base=1.0, ec_adapted=0.5, rule="combined")
    b["guard_reference"] = {"checked": True, "accepted": False}
    assert bench_quality.other_rule_decision(a["guard"], "both")["accepted"] is False
    assert bench_quality.other_rule_decision(a["guard"], "combined")["accepted"] is True
    assert bench_quality.other_rule_decision({"checked": False}, "both") is None
    lines = [x for x in make_results.other_guard_lines([a, b]) if x]
    assert lines[0].startswith("`predict.guard_signal = reference`")  # no consensus verdict: no line of it
    assert "right on 2 (kept 1 gains, dropped 1 losses)" in lines[0]
    assert lines[1].startswith("Held-out residuals alone")
    assert "right on 1 (kept 1 gains, dropped 0 losses)" in lines[1]  # combined keeps a's gain and b's loss
    assert "right on 0 (kept 0 gains, dropped 0 losses)" in lines[2]  # both: drops a's gain, keeps b's loss
    assert "on 1 checked scenes: right on 1" in lines[3]
    assert make_results._guard_rule([a, b]) == "`combined`"
    # a consensus verdict is scored on the scenes it decided
    c = _scene("c", 0.3, 0.5, True, 0.4)
    c["guard"].update(signal="consensus", mvc_base=1.0, mvc_adapted=2.0, ec_base=1.0, ec_adapted=1.0)
    lines = [x for x in make_results.other_guard_lines([a, b, c]) if x]
    assert lines[0].startswith("Bundle-adjustment consensus signal") and "on 1 checked scenes: right on 1" in lines[0]
    v = bench_quality.suite_summary([a, b, c])["guard_holdout_vs_gt"]
    assert (v["n_scenes"], v["right"], v["rejected_gain"]) == (3, 1, 1)  # the held-out verdict drops c's gain


def test_reference_agreement_below_the_registration_threshold_is_scored_apart():
    a = _scene("a", 0.2, 0.4, True, 0.5)  # 8 of 12 registered: recorded, not used by the guard
    a["guard_reference"] = {"checked": False, "registered": 8, "views": 12, "below_threshold": {"accepted": False}}
    b = _scene("b", 0.3, 0.2, True, 0.4)
    b["guard_reference"] = {"checked": True, "accepted": False, "registered": 12, "views": 12}
    c = _scene("c", 0.3, 0.5, True, 0.4)
    c["guard_reference"] = {"checked": False, "registered": 2, "views": 12}  # too few: no verdict at all
    for sc in (a, c):  # held-out medians that the combined rule accepts
        sc["guard"].update(mvc_base=2.0, mvc_adapted=1.0, ec_base=1.0, ec_adapted=1.0)
    signal = bench_quality.with_reference_signal([a, b, c])
    assert [s["guard_signal_reference"]["accepted"] for s in signal] == [True, False, True]  # a, c: held-out
    v = bench_quality.guard_vs_gt(bench_quality.with_reference_any([a, b, c]), guard_key="guard_reference_any")
    assert (v["n_scenes"], v["rejected_gain"], v["rejected_loss"]) == (2, 1, 1)
    lines = [x for x in make_results.other_guard_lines([a, b, c]) if x]
    assert lines[-1].startswith("COLMAP-agreement signal wherever the reference registered 3 or more views")


def test_bound_sentence_names_the_kept_starts():
    a, b = _scene("a", 0.2, 0.4, True, 0.5), _scene("b", 0.3, 0.2, True, 0.4)
    d = {"suites": {"synthetic": {"scenes": [a, b]}}}
    assert make_results._bound_sentence(d).endswith("(L-BFGS, from the baseline).")
    a["bound"], b["bound"] = {"start": "adapted"}, {"start": "baseline"}
    text = make_results._bound_sentence(d)
    assert "from the adapted predictions" in text and text.endswith("adapted on 1, baseline on 1 scenes).")
    d["config"] = {"free_parameter_bound": {"steps": 300, "rounds": 4}}
    assert "(L-BFGS, 300 iterations in 4 rounds" in make_results._bound_sentence(d)


def test_bound_vs_tta_lines_split_the_scenes():
    a, b, c = _scene("a", 0.2, 0.4, True, 0.5), _scene("b", 0.3, 0.2, True, 0.1), _scene("c", 0.3, 0.3, True, 0.3)
    for sc, bound in ((a, 0.5), (b, 0.1), (c, 0.3001)):
        sc["metrics"]["free-bound"] = {"pose/auc30": bound}
    (line, _) = make_results.bound_vs_tta_lines([a, b, c])
    assert "above on 1 (a 0.500 vs 0.400)" in line and "below on 1 (b 0.100 vs 0.200)" in line


def test_merge_adds_the_other_runs_suites_and_names_it():
    a, b = _scene("a", 0.2, 0.4, True, 0.5), _scene("b", 0.3, 0.2, True, 0.4)
    for sc in (a, b):
        sc["views"] = 12
    head = {"machine": {"git": {"commit": "c1"}}, "wall_s": 60.0}
    syn = {**head, "config": {"real_scenes": []}, "suites": {"synthetic": {"scenes": [a]}}}
    real = {**head, "config": {"real_scenes": ["fountain-P11"]}, "suites": {"real": {"scenes": [b]}}}
    merged = bench_quality.merge_runs(syn, real, "bench_quality.py --scenes 0")
    assert list(merged["suites"]) == ["synthetic", "real"] and merged["config"]["real_scenes"] == ["fountain-P11"]
    assert merged["merged_from"] == [{"suites": ["real"], "command": "bench_quality.py --scenes 0", "wall_s": 60.0}]
    for suite in merged["suites"].values():
        suite["summary"] = bench_quality.suite_summary(suite["scenes"])
    config = {**merged["config"], "views": 12, "synthetic_hw": [192, 256], "tta_preset": "sg-tiny", "iterations": 100,
              "num_sample_points": 1000, "real_image_scale": 1.0}  # fmt: skip
    text = "\n".join(make_results.quality_section({**merged, "seeds": [1], "config": config}))
    assert "The real suite(s) come from the run `bench_quality.py --scenes 0` (wall 1.0 min" in text
    with pytest.raises(SystemExit, match="different commits"):
        bench_quality.merge_runs(syn, {**real, "machine": {"git": {"commit": "c2"}}}, "x")
