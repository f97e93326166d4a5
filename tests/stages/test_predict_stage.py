"""Predict stage: adapted predictions in the baseline's schema, and the guard's choice of source."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import selfgeom.stages.predict as predict_module
from selfgeom.artifacts.adapt import read_adapt_result
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.errors import ConfigError
from selfgeom.models.lora import load_lora
from selfgeom.models.registry import get_adapter
from selfgeom.pipeline.layout import RunLayout
from selfgeom.stages.adapt import AdaptConfig, run_adapt
from selfgeom.stages.model_inputs import load_scene_inputs
from selfgeom.stages.predict import PredictConfig, run_predict
from selfgeom.tta.guard import GuardDecision
from selfgeom.tta.loop import predict_all_views

from .adapt_worker import prepare_run

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def adapted(tmp_path_factory) -> tuple[Path, str]:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("adapted")
    layout, scene = prepare_run(root, tmp_path_factory.mktemp("cache"))
    run_adapt(AdaptConfig.preset("smoke", tta={"optim": {"lr": 5e-3}}), layout, scene)
    return root, scene


def _copy(adapted: tuple[Path, str], dst: Path) -> tuple[RunLayout, str]:
    shutil.copytree(adapted[0], dst)
    return RunLayout(dst), adapted[1]


def _guard(layout: RunLayout, scene: str) -> dict:
    return json.loads(layout.guard(scene).read_text())


def _expected_adapted(layout: RunLayout, scene: str):
    record = read_adapt_result(layout, scene)
    adapter = get_adapter(record.model, weights=record.weights)
    load_lora(adapter.module, layout.lora_dir(scene))
    inputs, _, _ = load_scene_inputs(layout, scene, adapter)
    return predict_all_views(adapter, inputs, chunk_size=64)


def test_predict_writes_the_adapted_model_in_the_baseline_schema(adapted, tmp_path) -> None:
    layout, scene = _copy(adapted, tmp_path / "run")
    res = run_predict(PredictConfig(guard=False), layout, scene)
    pred, base = read_predictions(layout, scene, "predict"), read_predictions(layout, scene, "baseline")
    assert pred.image_names == base.image_names
    for name in ("cam_from_world", "K", "depth", "conf"):
        assert (
            getattr(pred, name).shape == getattr(base, name).shape
            and getattr(pred, name).dtype == getattr(base, name).dtype
        )
    info = _guard(layout, scene)
    assert info["source"] == "adapted" and info["checked"] is False and "disabled" in info["reason"]
    want = _expected_adapted(layout, scene)
    assert np.array_equal(pred.depth, want.depth.numpy())
    assert not np.array_equal(pred.depth, base.depth)  # the LoRA moved the model (lr 5e-3, 4 steps)
    assert run_predict(PredictConfig(guard=False), layout, scene).skipped
    assert not run_predict(PredictConfig(guard=True), layout, scene).skipped and res.key


def _fixed_decision(accepted: bool):
    def decide(holdout, baseline, adapted, *, rule):
        assert holdout, "the guard must get the adapt stage's held-out pairs"
        assert rule == PredictConfig().guard_rule
        return GuardDecision(accepted, 2.0, 1.0 if accepted else 3.0, 1.0, 0.5, "constructed", len(holdout), 7)

    return decide


@pytest.mark.parametrize("accepted", [True, False])
def test_guard_decides_between_adapted_and_baseline(adapted, tmp_path, monkeypatch, accepted) -> None:
    layout, scene = _copy(adapted, tmp_path / "run")
    assert read_adapt_result(layout, scene).holdout_pairs, "the fixture scene must have held-out pairs"
    monkeypatch.setattr(predict_module, "guard_decision", _fixed_decision(accepted))
    run_predict(PredictConfig(guard_signal="holdout"), layout, scene)
    pred, base = read_predictions(layout, scene, "predict"), read_predictions(layout, scene, "baseline")
    info = _guard(layout, scene)
    assert info["checked"] is True and info["accepted"] is accepted and info["mvc_base"] == 2.0
    assert info["holdout_pairs"] == sorted(read_adapt_result(layout, scene).holdout_pairs)
    if accepted:
        assert info["source"] == "adapted" and np.array_equal(
            pred.depth, _expected_adapted(layout, scene).depth.numpy()
        )
    else:
        assert info["source"] == "baseline"
        for name in ("cam_from_world", "K", "depth", "conf"):
            assert np.array_equal(getattr(pred, name), getattr(base, name).astype(getattr(pred, name).dtype)), name


@pytest.mark.parametrize("rule", ["combined", "both"])
def test_real_guard_records_its_medians(adapted, tmp_path, rule) -> None:
    layout, scene = _copy(adapted, tmp_path / "run")
    run_predict(PredictConfig(guard_rule=rule, guard_signal="holdout"), layout, scene)
    info = _guard(layout, scene)
    assert info["checked"] and info["n_pairs"] == len(read_adapt_result(layout, scene).holdout_pairs)
    assert info["n_matches"] > 0 and all(
        isinstance(info[k], float) for k in ("mvc_base", "mvc_adapted", "ec_base", "ec_adapted")
    )
    m_b, m_a, e_b, e_a = (info[k] for k in ("mvc_base", "mvc_adapted", "ec_base", "ec_adapted"))
    if rule == "both":
        assert info["accepted"] == (m_a <= m_b and e_a <= e_b and (m_a < m_b or e_a < e_b))
    else:
        assert info["accepted"] == (m_a * e_a < m_b * e_b)
    assert info["rule"] == rule and info["source"] == ("adapted" if info["accepted"] else "baseline")


def test_guard_file_values_that_are_not_finite_become_null() -> None:
    from selfgeom.schemas.config import canonical_json
    from selfgeom.stages.predict import _json_ready

    info = {"mvc_baseline_px": float("inf"), "ec_adapted_px": float("nan"), "n_pairs": 1, "accepted": False}
    assert canonical_json(_json_ready(info)) == (
        '{"accepted":false,"ec_adapted_px":null,"mvc_baseline_px":null,"n_pairs":1}'
    )


def test_reference_signal_decides_where_colmap_registers_and_falls_back_otherwise(
    adapted, tmp_path, monkeypatch
) -> None:
    """``guard_signal="reference"``: the COLMAP reference's poses decide where it registered
    enough views, the held-out residuals where it did not or where there is no reference; the
    reference's key enters the stage key; the runner narrows the config when the reference failed."""
    from selfgeom.pipeline.stages import get_spec, narrow_config
    from selfgeom.stages.colmap_reference import ColmapReferenceConfig, run_colmap_reference

    layout, scene = _copy(adapted, tmp_path / "run")
    alone = run_predict(PredictConfig(guard_signal="reference"), layout, scene)  # no reference on disk yet
    assert _guard(layout, scene)["signal"] == "holdout"
    run_colmap_reference(ColmapReferenceConfig.preset("small-images"), layout, scene)
    low = run_predict(PredictConfig(guard_signal="reference", guard_min_registered=0.01), layout, scene)
    assert low.key != alone.key
    info = _guard(layout, scene)
    assert info["checked"] and info["signal"] == "reference" and info["ref_registered"] >= 1
    assert "COLMAP reference" in info["reason"] and info["accepted"] == (info["source"] == "adapted")
    assert info["accepted"] == (info["ref_auc_adapted"] > info["ref_auc_base"])
    with monkeypatch.context() as m:  # consensus whose adjustments disagree: COLMAP decides before support
        m.setattr(predict_module, "consensus_decision", lambda *a, **k: None)
        run_predict(PredictConfig(guard_min_registered=0.01), layout, scene)
        assert _guard(layout, scene)["signal"] == "reference"
    holdout = run_predict(PredictConfig(guard_signal="holdout"), layout, scene)
    assert holdout.key != low.key and _guard(layout, scene)["signal"] == "holdout"
    strict = PredictConfig(guard_signal="reference", guard_min_registered=1.0)
    registered = info["ref_registered"] == len(read_predictions(layout, scene, "baseline").image_names)
    run_predict(strict, layout, scene)
    info = _guard(layout, scene)
    assert info["signal"] == ("reference" if registered else "holdout")
    if not registered:
        assert "held-out residuals decide" in info["reason"]
    spec = get_spec("predict")
    assert narrow_config(spec, strict, {"adapt", "baseline", "filter"}).guard_signal == "holdout"
    assert narrow_config(spec, strict, {"adapt", "colmap_reference"}) is strict
    with pytest.raises(ConfigError, match="guard_min_registered"):
        PredictConfig(guard_min_registered=0.0)


def test_consensus_signal_adjusts_from_both_models_and_falls_back(adapted, tmp_path, monkeypatch) -> None:
    """``guard_signal="consensus"`` (default): the kept matches are bundle-adjusted from the baseline's
    and from the adapted cameras; the agreement with those adjustments decides, and where they
    disagree (and no COLMAP reference decides) the agreement with the one that kept more observations."""
    from selfgeom.tta import guard as guard_module

    layout, scene = _copy(adapted, tmp_path / "run")
    n_views = len(read_predictions(layout, scene, "baseline").image_names)
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def spy(refined_base, refined_adapted, indices, baseline, adapted, **kwargs):
        seen.append((refined_base, refined_adapted, indices))
        return guard_module.consensus_decision(refined_base, refined_adapted, indices, baseline, adapted, **kwargs)

    monkeypatch.setattr(predict_module, "consensus_decision", spy)
    run_predict(PredictConfig(), layout, scene)
    info = _guard(layout, scene)
    ((T_b, T_a, idx),) = seen
    assert T_b.shape == T_a.shape == (len(idx), 4, 4) and len(idx) >= 0.8 * n_views
    assert not np.allclose(T_b, read_predictions(layout, scene, "baseline").cam_from_world[idx])  # adjusted
    if info["signal"] == "consensus":
        assert info["consensus_auc"] >= PredictConfig().guard_consensus_min_auc and info["ba_observations_base"] > 0
        assert info["accepted"] == (info["ref_auc_adapted"] > info["ref_auc_base"])
        assert "bundle adjustments" in info["reason"] and info["ref_registered"] == len(idx)
    else:  # both adjustments ran (the spy was called) and there is no COLMAP reference: support decides
        assert info["signal"] == "support"
    # adjustments that disagree: the support verdict where one adjustment kept more observations (no
    # COLMAP reference here); on this small scene both may keep the same, and then the held-out residuals decide
    monkeypatch.setattr(predict_module, "consensus_decision", lambda *a, **k: None)
    run_predict(PredictConfig(guard_consensus_min_auc=0.5), layout, scene)
    info = _guard(layout, scene)
    assert "the bundle adjustments from the two models' cameras disagree" in info["reason"]
    assert info["signal"] == (
        "support" if info["ba_observations_base"] != info["ba_observations_adapted"] else "holdout"
    )
    # fewer observations in the adjustment from the adapted cameras: the baseline's is the reference
    from selfgeom.export import colmap as colmap_module

    build = colmap_module.build_model
    built_models: list = []

    def adapted_start_keeps_fewer(*args, **kwargs):
        built = build(*args, **kwargs)
        built_models.append(built)
        if len(built_models) == 2:  # the adjustment from the adapted cameras
            rec, base_obs = built.reconstruction, built_models[0].reconstruction.compute_num_observations()
            while rec.compute_num_observations() >= base_obs:
                rec.delete_point3D(min(rec.point3D_ids()))
        return built

    monkeypatch.setattr(colmap_module, "build_model", adapted_start_keeps_fewer)
    run_predict(PredictConfig(guard_consensus_min_auc=0.4), layout, scene)  # a new key: the stage runs again
    info = _guard(layout, scene)
    assert (
        info["signal"] == "support" and "bundle adjustment of the matches from the baseline cameras" in info["reason"]
    )
    assert info["ba_observations_base"] > info["ba_observations_adapted"] > 0
    assert info["accepted"] == (info["ref_auc_adapted"] > info["ref_auc_base"])
    assert info["ref_registered"] >= 0.8 * n_views
    assert info["source"] == ("adapted" if info["accepted"] else "baseline")
    with pytest.raises(ConfigError, match="guard_consensus_min_auc"):
        PredictConfig(guard_consensus_min_auc=0.0)
