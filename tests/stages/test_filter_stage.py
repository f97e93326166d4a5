"""The filter stage on a small synthetic scene: ingest -> baseline (sg-tiny) -> match (SIFT) -> filter."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import torch.nn.functional as F

from selfgeom.artifacts.filter import read_filtered
from selfgeom.artifacts.ingest import read_manifest
from selfgeom.artifacts.match import read_matches
from selfgeom.artifacts.predictions import Predictions, read_predictions
from selfgeom.datasets.registry import load_synthetic
from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate
from selfgeom.errors import ArtifactError, ConfigError, SchemaError
from selfgeom.eval.gt import ground_truth_from_manifest
from selfgeom.geometry.camera import scale_intrinsics
from selfgeom.geometry.conventions import original_to_model_px
from selfgeom.matching.base import MatcherConfig, SceneMatches, TooFewMatchesError
from selfgeom.matching.quality import label_scene_matches
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.store import read_marker
from selfgeom.schemas.artifacts import read_table, write_table
from selfgeom.stages.baseline import BaselineConfig, run_baseline
from selfgeom.stages.filter import FilterStageConfig, filter_scene, run_filter
from selfgeom.stages.ingest import IngestConfig, ingest
from selfgeom.stages.match import match

MATCHER = MatcherConfig(backend="sift", max_keypoints=512, device="cpu")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # 6 views 192x144 (sg-tiny runs at 128x96): 162 SIFT matches over 4 usable pairs, raw precision 0.89 at 2 px.
    cfg = SyntheticSceneConfig.preset("demo", n_views=6, seed=200000, gt_points=0)
    return Path(load_or_generate(cfg, tmp_path_factory.mktemp("cache")).root)


def _upstream(root: Path, scene_dir: Path, matcher: MatcherConfig = MATCHER) -> tuple[RunLayout, str]:
    torch.set_num_threads(1)
    layout = RunLayout(root)
    manifest = load_synthetic(scene_dir)
    ingest(IngestConfig(), layout, manifest)
    run_baseline(BaselineConfig(), layout, manifest.scene_id)
    match(matcher, layout, manifest.scene_id)
    return layout, manifest.scene_id


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, scene_dir: Path) -> tuple[RunLayout, str]:
    layout, scene = _upstream(tmp_path_factory.mktemp("run"), scene_dir)
    run_filter(FilterStageConfig(), layout, scene)
    return layout, scene


def _gt_labels(layout: RunLayout, scene: str, matches: SceneMatches) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """GT ``(correct, known)`` at 2 px of every pair with matches, by pair index."""
    gt = ground_truth_from_manifest(read_manifest(layout, scene), with_geometry=False)
    D = torch.from_numpy(gt.depth).double()
    D = torch.where(torch.from_numpy(gt.valid) & (D > 0), D, torch.full_like(D, float("nan")))
    lab = label_scene_matches(
        matches, torch.from_numpy(gt.K), torch.from_numpy(gt.cam_from_world), D, gt.image_hw, threshold_px=2.0
    )
    out, start = {}, 0
    for k, p in enumerate(matches.pairs):
        if p.num_matches:
            stop = start + p.num_matches
            out[k] = (lab.correct[start:stop].numpy(), lab.known[start:stop].numpy())
            start = stop
    return out


def test_artifacts_are_consistent_with_the_upstream_stages(run: tuple[RunLayout, str]) -> None:
    layout, scene = run
    fm = read_filtered(layout, scene)
    matches = read_matches(layout, scene)
    pred = read_predictions(layout, scene)
    assert fm.model_hw == pred.depth.shape[1:] == (96, 128) and fm.image_hw == ((144, 192),) * 6
    ok = [k for k, p in enumerate(matches.pairs) if p.status == "ok"]
    assert [p.pair for p in fm.pairs] == ok and len(ok) >= 3
    for p in fm.pairs:
        src = matches.pairs[p.pair]
        assert (
            (p.i, p.j) == (src.i, src.j) and np.array_equal(p.idx_i, src.idx_i) and np.array_equal(p.idx_j, src.idx_j)
        )
        np.testing.assert_array_equal(p.uv_i, matches.keypoints_px[p.i][p.idx_i])
        np.testing.assert_array_equal(p.uv_j, matches.keypoints_px[p.j][p.idx_j])
        assert np.all(p.keep <= p.after_mvc) and np.all(p.after_mvc <= p.after_ec) and np.all(p.keep <= p.verified)
        assert p.n_kept == int((p.verified & p.after_mvc).sum()) * p.usable
        assert np.all(p.ec_px[p.keep] <= p.ec_threshold_px + 1e-4)
        assert np.all(p.mvc_px[p.keep] <= p.mvc_threshold_px + 1e-4) and p.mvc_threshold_px >= 2.0
        assert p.usable == (p.n_kept >= 8) and p.reason == ""
    pairs = read_table(layout.pair_summary(scene), "filter_pairs").to_pydict()
    assert pairs["n_raw"] == [p.n_raw for p in fm.pairs]
    assert pairs["n_after_ec"] == [int(p.after_ec.sum()) for p in fm.pairs]
    assert pairs["n_after_mvc"] == [int(p.after_mvc.sum()) for p in fm.pairs]
    assert pairs["n_verified"] == [int(p.verified.sum()) for p in fm.pairs]
    assert pairs["image_i"] == [fm.view_names[p.i] for p in fm.pairs]
    meta = pq.read_schema(layout.filtered_matches(scene)).metadata
    assert meta[b"stage_key"].decode() == read_marker(layout, scene, "filter").key
    assert meta[b"pixel_convention"] == b"centre-origin"
    counts = fm.match_counts()
    assert np.array_equal(counts, counts.T) and counts[fm.pairs[0].i, fm.pairs[0].j] == fm.pairs[0].n_kept


def test_model_px_follow_the_centre_origin_rule(run: tuple[RunLayout, str]) -> None:
    layout, scene = run
    fm = read_filtered(layout, scene)
    model = fm.to_model_px()
    assert [m.pair for m in model] == [p.pair for p in fm.usable_pairs()]
    p, m = fm.usable_pairs()[0], model[0]
    s = np.array([128 / 192, 96 / 144])
    np.testing.assert_allclose(m.uv_i, (p.uv_i[p.keep] + 0.5) * s - 0.5, atol=1e-5)
    np.testing.assert_allclose(m.uv_j, (p.uv_j[p.keep] + 0.5) * s - 0.5, atol=1e-5)
    # pixel edges map to pixel edges; another model size is one argument away
    np.testing.assert_allclose(original_to_model_px(np.array([[-0.5, -0.5], [191.5, 143.5]]), (144, 192), (96, 128)),
                               [[-0.5, -0.5], [127.5, 95.5]])  # fmt: skip
    big = fm.to_model_px((144, 192))[0]
    np.testing.assert_allclose(big.uv_i, p.uv_i[p.keep], atol=1e-5)


def test_rerun_skips_and_changes_recompute(tmp_path: Path, scene_dir: Path) -> None:
    layout, scene = _upstream(tmp_path / "run", scene_dir)
    first = run_filter(FilterStageConfig(), layout, scene)
    assert not first.skipped and run_filter(FilterStageConfig(), layout, scene).skipped
    raw = run_filter(FilterStageConfig.preset("raw"), layout, scene)
    assert not raw.skipped and raw.key != first.key
    fm = read_filtered(layout, scene)
    assert all(p.keep.all() and np.isnan(p.ec_threshold_px) for p in fm.pairs)
    assert all(np.isfinite(p.ec_px).all() for p in fm.pairs)  # residuals are stored with the filters off too
    run_baseline(BaselineConfig(seed=1), layout, scene)  # a new baseline key cascades
    assert not run_filter(FilterStageConfig.preset("raw"), layout, scene).skipped


def test_filter_beats_raw_precision_against_gt(run: tuple[RunLayout, str]) -> None:
    layout, scene = run
    fm = read_filtered(layout, scene)
    labels = _gt_labels(layout, scene, read_matches(layout, scene))
    correct = np.concatenate([labels[p.pair][0] for p in fm.pairs])
    known = np.concatenate([labels[p.pair][1] for p in fm.pairs])
    keep = np.concatenate([p.keep for p in fm.pairs])
    raw_precision = correct[known].mean()
    precision = correct[keep & known].mean()
    recall = (keep & correct).sum() / correct.sum()
    # measured 0.889 -> 0.929 at recall 0.993 with the shipped sg-tiny
    assert precision >= raw_precision + 0.02 and recall >= 0.9, (raw_precision, precision, recall)


def test_verification_rejects_what_a_wrong_baseline_cannot(run: tuple[RunLayout, str]) -> None:
    """The model-free verification keeps (nearly) every GT-correct match and removes wrong ones whatever
    the baseline predicts: under cameras far from GT it still lifts precision; the default skips it."""
    layout, scene = run
    matches, pred = read_matches(layout, scene), read_predictions(layout, scene)
    labels = _gt_labels(layout, scene, matches)
    on, _ = filter_scene(matches, pred, FilterStageConfig.preset("verified"))
    off, _ = filter_scene(matches, pred, FilterStageConfig())
    assert all(p.verified.all() for p in off)
    correct = np.concatenate([labels[p.pair][0] for p in on])
    known = np.concatenate([labels[p.pair][1] for p in on])
    verified = np.concatenate([p.verified for p in on])
    assert verified[correct & known].mean() >= 0.9 and (~verified[known & ~correct]).mean() >= 0.5
    keep_on = np.concatenate([p.keep for p in on])
    keep_off = np.concatenate([p.keep for p in off])
    assert correct[keep_on & known].mean() >= correct[keep_off & known].mean()
    for a, b in zip(on, off, strict=True):  # EC / MVC verdicts and thresholds do not depend on it
        assert np.array_equal(a.after_mvc, b.after_mvc) and a.ec_threshold_px == b.ec_threshold_px
    with pytest.raises(ConfigError, match="verify_threshold"):
        FilterStageConfig(verify_threshold=0.0)


def test_gt_predictions_give_subpixel_residuals_for_correct_matches(run: tuple[RunLayout, str]) -> None:
    layout, scene = run
    gt = ground_truth_from_manifest(read_manifest(layout, scene), with_geometry=False)
    matches = read_matches(layout, scene)
    depth = torch.from_numpy(np.where(gt.valid, gt.depth, np.nan)).float()
    depth = F.interpolate(depth[:, None], size=(96, 128), mode="nearest")[:, 0].numpy()
    K = scale_intrinsics(torch.from_numpy(gt.K), gt.image_hw, (96, 128)).numpy()
    pred = Predictions(matches.view_names, gt.cam_from_world, K, depth, np.ones_like(depth))
    pairs, hw = filter_scene(matches, pred, FilterStageConfig())
    assert hw == (96, 128)
    labels = _gt_labels(layout, scene, matches)
    correct = np.concatenate([labels[p.pair][0] for p in pairs])
    ec = np.concatenate([p.ec_px for p in pairs])
    mvc = np.concatenate([p.mvc_px for p in pairs])
    keep = np.concatenate([p.keep for p in pairs])
    assert np.median(ec[correct]) < 0.2 and np.median(mvc[correct]) < 0.5  # model px; wrong ones: ~8 / ~70 px
    assert np.median(ec[~correct]) > 2.0
    assert correct[keep].mean() >= 0.98 and keep[correct].mean() >= 0.9


def test_pairs_below_the_minimum_are_marked_and_too_few_fails(run: tuple[RunLayout, str]) -> None:
    layout, scene = run
    fm = read_filtered(layout, scene)
    kept = sorted(p.n_kept for p in fm.pairs)
    cut = kept[len(kept) // 2]
    marked, _ = filter_scene(
        read_matches(layout, scene), read_predictions(layout, scene), FilterStageConfig(min_matches=cut)
    )
    assert any(not p.usable for p in marked) and any(p.usable for p in marked)
    for p in marked:
        assert p.usable == (int((p.after_mvc & p.verified).sum()) >= cut)
        assert p.usable or (not p.keep.any() and p.after_mvc.any() and "min_matches" in p.reason)
    with pytest.raises(TooFewMatchesError) as err:
        run_filter(FilterStageConfig(min_matches=10_000), layout, scene)
    assert err.value.scene == scene and err.value.fix and "filter" in err.value.summary
    # the store discards the output of the other config first; nothing partial is left, upstream stays
    assert read_marker(layout, scene, "filter") is None and not layout.stale_siblings(scene, "filter")
    assert all(read_marker(layout, scene, s) is not None for s in ("ingest", "baseline", "match"))
    assert not run_filter(FilterStageConfig(), layout, scene).skipped  # restore the module's output


def test_scene_without_matches_fails_with_the_typed_error(tmp_path: Path, scene_dir: Path) -> None:
    no_pairs = MATCHER.replace(min_matches=100_000, min_pairs=0)  # every pair "too_few_matches"
    layout, scene = _upstream(tmp_path / "run", scene_dir, no_pairs)
    assert not read_matches(layout, scene).usable_pairs()
    with pytest.raises(TooFewMatchesError, match="0 of 0 matched pairs") as err:
        run_filter(FilterStageConfig(), layout, scene)
    assert err.value.scene == scene and "Fix:" in str(err.value)
    assert not layout.stage_dir(scene, "filter").exists() and not layout.stale_siblings(scene, "filter")
    assert all(read_marker(layout, scene, s) is not None for s in ("ingest", "baseline", "match"))
    shutil.rmtree(layout.stage_dir(scene, "match"))
    with pytest.raises(ArtifactError, match="match"):
        run_filter(FilterStageConfig(), layout, scene)


def test_filter_tables_refuse_bad_rows(run: tuple[RunLayout, str], tmp_path: Path) -> None:
    layout, scene = run
    table = read_table(layout.filtered_matches(scene), "filtered_matches")
    swapped = table.set_column(table.schema.get_field_index("i"), "i", table["j"])
    with pytest.raises(SchemaError, match="i < j"):
        write_table(tmp_path / "m.parquet", swapped, kind="filtered_matches", stage_key="k", config_json="{}")
    with pytest.raises(SchemaError, match="filter_pairs"):
        read_table(layout.filtered_matches(scene), "filter_pairs")
