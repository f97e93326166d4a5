"""Shared test fixtures: the ../shared reference data and hypothesis profiles."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings

# The content-digest cache of input files (selfgeom.pipeline.digests) lives in a temporary directory for
# the session, not in the user's ~/.cache (subprocesses of the tests inherit it).
os.environ.setdefault("SELFGEOM_CACHE_DIR", tempfile.mkdtemp(prefix="selfgeom-digests-"))

settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=60, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only reference material beside the checkout; tests needing it skip without it."""
    if not SHARED.is_dir():
        pytest.skip("../shared is not present beside the checkout")
    return SHARED


@pytest.fixture(scope="session")
def real_data_dir(shared_dir: Path) -> Path:
    path = shared_dir / "data" / "real"
    if not path.is_dir():
        pytest.skip("../shared/data/real is not present")
    return path


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a module: two threads on a shared 2-core box are several times slower
    (use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ``make test-fast`` runs ``-m "not slow"``: besides the tests marked slow in their modules, these are marked
# here (each took 2 s or more on the shared 2-core machine: end-to-end stage and pipeline runs, TTA and
# training runs, Prefect, Dask, subprocess crash matrices, real-data and DA3 cross-checks, and every test
# that starts the Prefect server). ``make test`` (CI) runs everything.
SLOW_FILES = frozenset(
    {
        "tests/benchmarks/test_bench_peers.py",
        "tests/benchmarks/test_bench_smoke.py",
        "tests/cli/test_commands.py",
        "tests/datasets/test_real_data.py",
        "tests/datasets/test_synthetic_scene.py",
        "tests/eval/test_da3_crosscheck.py",
        "tests/eval/test_gt_manifest.py",
        "tests/matching/test_filter_ablation.py",
        "tests/models/test_da3.py",
        "tests/pipeline/test_dask.py",
        "tests/pipeline/test_faults.py",
        "tests/pipeline/test_progress.py",
        "tests/pipeline/test_runner.py",
        "tests/pipeline/test_stage_crash.py",
        "tests/report/test_plots.py",
        "tests/report/test_report.py",
        "tests/stages/test_adapt_stage.py",
        "tests/stages/test_colmap_reference_stage.py",
        "tests/stages/test_demo_stages.py",
        "tests/stages/test_evaluate_stage.py",
        "tests/stages/test_export_stage.py",
        "tests/stages/test_filter_stage.py",
        "tests/stages/test_predict_stage.py",
        "tests/stages/test_select_views_stage.py",
        "tests/test_demo.py",
        "tests/tta/test_e2e.py",
        "tests/tta/test_peers.py",
    }
)
SLOW_TESTS = frozenset(
    {
        "tests/datasets/test_synthetic_render.py::test_tilted_plane_depth_matches_closed_form",
        "tests/eval/test_recon.py::test_voxel_down_sample_equals_open3d",
        "tests/matching/test_filtering.py::test_group_thresholds_equal_per_row_thresholds",
        "tests/matching/test_lightglue.py::test_batching_does_not_change_results",
        "tests/matching/test_lightglue.py::test_loaded_weights_take_the_same_path_as_random_init",
        "tests/matching/test_lightglue.py::test_random_init_end_to_end_shapes",
        "tests/matching/test_lightglue.py::test_wrong_checkpoint_is_rejected",
        "tests/matching/test_quality.py::test_real_fountain_epipolar_error_at_quarter_scale",
        "tests/matching/test_sift.py::test_sift_on_rendered_room_against_depth_gt",
        "tests/models/test_loading.py::test_loading_after_lora_injection_or_into_meta_is_refused",
        "tests/models/test_registry.py::test_da3_by_name_on_the_meta_device",
        "tests/models/test_sg_tiny.py::test_clip_targets_are_geometrically_consistent",
        "tests/models/test_sg_tiny.py::test_pair_cell_labels",
        "tests/models/test_sg_tiny.py::test_resume_is_bit_identical",
        "tests/models/test_sg_tiny.py::test_shipped_weights_load_and_beat_random_init",
        "tests/models/test_sg_tiny.py::test_smoke_training_lowers_the_loss_and_writes_a_card",
        "tests/models/test_sg_tiny.py::test_warm_start_into_a_new_module_trains_it_at_its_own_rate",
        "tests/models/test_sg_tiny.py::test_warm_start_records_the_file_and_its_lineage",
        "tests/pipeline/test_fault_matrix.py::test_a_black_scene_evaluate_is_blocked_by_its_failed_colmap_reference",
        "tests/pipeline/test_fault_matrix.py::test_a_prefect_run_on_a_temporary_server_ends_quietly",
        "tests/pipeline/test_fault_matrix.py::test_a_server_still_starting_after_a_timeout_is_waited_for_not_restarted",
        "tests/pipeline/test_fault_matrix.py::test_a_temporary_server_this_process_already_runs_is_reused",
        "tests/pipeline/test_fault_matrix.py::test_an_unreachable_prefect_api_url_is_a_typed_error",
        "tests/pipeline/test_fault_matrix.py::test_bad_images_fail_typed_with_file_names_blocked_stays_blocked",
        "tests/pipeline/test_fault_matrix.py::test_nan_ground_truth",
        "tests/pipeline/test_fault_matrix.py::test_prefect_start_up_timeout_ends_in_a_typed_error",
        "tests/pipeline/test_fault_matrix.py::test_prefect_start_up_timeout_is_retried_with_longer_waits",
        "tests/pipeline/test_fault_matrix.py::test_status_follows_the_keys_content_not_mtime",
        "tests/pipeline/test_run_layout.py::test_any_sanitised_id_is_one_directory_below_root",
        "tests/tta/test_loop.py::test_chunked_forward_for_sg_tiny_agrees_where_the_chunks_share_views",
        "tests/tta/test_loop.py::test_different_seed_changes_the_run",
        "tests/tta/test_loop.py::test_guard_split_never_trains_on_holdout",
        "tests/tta/test_loop.py::test_history_columns_determinism_and_best_state",
        "tests/tta/test_loop.py::test_in_process_resume_equals_uninterrupted",
        "tests/tta/test_losses.py::test_gradcheck_mvc_ec_bdc",
    }
)
SLOW_FIXTURES = frozenset({"prefect_server"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        rel = item.path.relative_to(REPO).as_posix() if item.path.is_relative_to(REPO) else ""
        node = f"{rel}::{item.originalname}" if hasattr(item, "originalname") else ""
        if rel in SLOW_FILES or node in SLOW_TESTS or SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """Under ``-m "not slow"`` the slow modules are not even imported (their imports cost seconds)."""
    if config.getoption("markexpr", "") != "not slow" or not collection_path.is_relative_to(REPO):
        return None
    return True if collection_path.relative_to(REPO).as_posix() in SLOW_FILES else None
