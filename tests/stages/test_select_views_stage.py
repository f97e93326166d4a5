"""The select_views stage: GRV on the baseline rotations of a small synthetic scene, stored as JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from selfgeom.artifacts.predictions import read_predictions
from selfgeom.artifacts.select_views import read_selected_views
from selfgeom.datasets.registry import load_synthetic
from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate
from selfgeom.errors import ArtifactError, BadInputError, ConfigError
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.pipeline.layout import RunLayout
from selfgeom.stages.baseline import BaselineConfig, run_baseline
from selfgeom.stages.ingest import IngestConfig, ingest
from selfgeom.stages.select_views import SelectViewsConfig, run_select_views, select_views
from selfgeom.tta.fan import grv_select, so3_bins


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunLayout, str]:
    torch.set_num_threads(1)
    cfg = SyntheticSceneConfig.preset("demo", n_views=6, seed=200001, gt_points=0)
    manifest = load_synthetic(Path(load_or_generate(cfg, tmp_path_factory.mktemp("cache")).root))
    layout = RunLayout(tmp_path_factory.mktemp("run"))
    ingest(IngestConfig(), layout, manifest)
    run_baseline(BaselineConfig(), layout, manifest.scene_id)
    return layout, manifest.scene_id


def _rotations(layout: RunLayout, scene: str) -> torch.Tensor:
    return torch.from_numpy(read_predictions(layout, scene).cam_from_world[:, :3, :3].copy())


def test_selection_matches_grv_on_the_baseline(run: tuple[RunLayout, str]) -> None:
    layout, scene = run
    result = run_select_views(SelectViewsConfig(), layout, scene)
    assert not result.skipped and run_select_views(SelectViewsConfig(), layout, scene).skipped
    sel = read_selected_views(layout, scene)
    R = _rotations(layout, scene)
    g = grv_select(R, math.radians(15.0))
    assert sel.target == sel.grv_target == g.target and sel.candidates == g.candidates
    assert sel.target_mode == "grv" and sel.num_bins == 12 and sel.bin_width_deg == 15.0
    assert sel.view_names == read_predictions(layout, scene).image_names and sel.target_name == sel.view_names[g.target]
    assert list(sel.active_bins) == g.active_bins.tolist() and list(sel.entropy) == g.entropy.tolist()
    assert list(sel.bins) == so3_bins(R, g.target, math.radians(15.0)).tolist()
    assert sel.angles_deg[sel.target] == 0.0 and all(0.0 <= a <= 180.0 for a in sel.angles_deg)
    # every view's bin is its angle to the target over the bin width; counts are the target's row
    for v, (b, a) in enumerate(zip(sel.bins, sel.angles_deg, strict=True)):
        assert b == (-1 if v == sel.target else min(int(a // 15.0 + 1e-9), 11))
    assert sum(sel.bin_counts) == len(sel.view_names) - 1
    assert sel.bin_counts == tuple(np.bincount([b for b in sel.bins if b >= 0], minlength=12).tolist())
    raw = json.loads(layout.selected_views(scene).read_text())
    assert raw["stage_key"] == result.key and raw["target"] == sel.target


def test_variants_recompute_and_record(run: tuple[RunLayout, str]) -> None:
    layout, scene = run
    g30 = grv_select(_rotations(layout, scene), math.radians(30.0))
    wide = run_select_views(SelectViewsConfig.preset("bin30"), layout, scene)
    assert not wide.skipped
    sel = read_selected_views(layout, scene)
    assert sel.num_bins == 6 and sel.target == g30.target and max(sel.bins) < 6
    run_select_views(SelectViewsConfig(target="fixed0"), layout, scene)
    fixed = read_selected_views(layout, scene)
    assert fixed.target == 0 and fixed.target_mode == "fixed0" and fixed.bins[0] == -1
    assert fixed.grv_target == grv_select(_rotations(layout, scene), math.radians(15.0)).target
    assert fixed.bin_counts == tuple(np.bincount([b for b in fixed.bins if b >= 0], minlength=12).tolist())


def test_bad_inputs(run: tuple[RunLayout, str], tmp_path: Path) -> None:
    _, scene = run
    with pytest.raises(BadInputError, match="at least two views"):
        select_views(axis_angle_to_rotmat(torch.zeros(1, 3, dtype=torch.float64)), ("a",), SelectViewsConfig(), scene)
    with pytest.raises(ConfigError):
        SelectViewsConfig(bin_width_deg=-1.0)
    with pytest.raises(ArtifactError, match="baseline"):
        run_select_views(SelectViewsConfig(), RunLayout(tmp_path / "empty"), scene)
    with pytest.raises(ArtifactError, match="select_views"):
        read_selected_views(RunLayout(tmp_path / "empty"), scene)
