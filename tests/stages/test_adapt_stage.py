"""Adapt stage: outputs (peft LoRA, history table, result.json), caching, and SIGKILL resume.

The resume test kills a subprocess adapting the scene right after its first checkpoint, then runs
the stage again: the resumed run ends with byte-identical LoRA weights and the same history
(``time_s`` aside) as an uninterrupted run in another run root.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from selfgeom.artifacts.adapt import read_adapt_result, read_history
from selfgeom.models.base import resolve_target_modules
from selfgeom.models.lora import ADAPTER_CONFIG_FILE, ADAPTER_WEIGHTS_FILE
from selfgeom.models.registry import get_adapter
from selfgeom.pipeline.layout import RunLayout
from selfgeom.schemas.artifacts import HISTORY_SCHEMA
from selfgeom.stages.adapt import AdaptConfig, run_adapt

from .adapt_worker import prepare_run

pytestmark = pytest.mark.usefixtures("one_torch_thread")

WORKER = Path(__file__).with_name("adapt_worker.py")


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> tuple[Path, str]:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("prepared")
    _, scene = prepare_run(root, tmp_path_factory.mktemp("cache"))
    return root, scene


def _copy(prepared: tuple[Path, str], dst: Path) -> tuple[RunLayout, str]:
    root, scene = prepared
    shutil.copytree(root, dst)
    return RunLayout(dst), scene


def _config(iterations: int = 4, every: int = 2) -> AdaptConfig:
    return AdaptConfig.preset("smoke", tta={"optim": {"iterations": iterations}, "checkpoint_every": every})


def test_adapt_writes_lora_history_result_and_skips_when_current(prepared, tmp_path) -> None:
    layout, scene = _copy(prepared, tmp_path / "run")
    res = run_adapt(_config(), layout, scene)
    assert not res.skipped
    lora = layout.lora_dir(scene)
    assert (lora / ADAPTER_CONFIG_FILE).is_file() and (lora / ADAPTER_WEIGHTS_FILE).is_file()
    table = read_history(layout, scene)
    assert table.schema.remove_metadata().equals(HISTORY_SCHEMA) and table.num_rows == 4
    rows = table.to_pylist()
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3]
    record = read_adapt_result(layout, scene)
    adapter = get_adapter("sg-tiny")
    expected = resolve_target_modules(adapter.module, adapter.qkv_target_regex)
    assert record.iterations == 4 and record.model == "sg-tiny" and sorted(record.lora_targets) == sorted(expected)
    assert record.target == json.loads(rows[0]["views"])[0]
    assert set(map(tuple, record.holdout_pairs)).isdisjoint(map(tuple, record.train_pairs))
    best = [r for r in rows if r["is_best"]]
    if record.best_iteration is not None and record.best_iteration < record.iterations:
        assert best and best[-1]["iteration"] == record.best_iteration
    elif record.best_iteration == record.iterations:  # fixed-batch selection kept the state after the last step
        assert record.best_metric is not None and record.best_metric <= min(
            r["select_metric"] for r in rows if r["select_metric"] is not None and not math.isnan(r["select_metric"])
        )
    assert not any(p.name.startswith("checkpoint") for p in layout.stage_dir(scene, "adapt").iterdir())
    again = run_adapt(_config(), layout, scene)
    assert again.skipped and again.key == res.key
    assert not run_adapt(_config(iterations=3), layout, scene).skipped


def _worker(root: Path, scene: str, config: AdaptConfig, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(WORKER), str(root), scene, config.to_json(), *extra],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )


def _rows(layout: RunLayout, scene: str) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "time_s"} for r in read_history(layout, scene).to_pylist()]


def test_sigkill_after_a_checkpoint_resumes_to_the_same_result(prepared, tmp_path) -> None:
    config = _config(iterations=5, every=2)
    ref_layout, scene = _copy(prepared, tmp_path / "ref")
    run_adapt(config, ref_layout, scene)

    layout, _ = _copy(prepared, tmp_path / "killed")
    proc = _worker(layout.root, scene, config, "--kill-after-checkpoint", "1")
    assert proc.returncode == -9, proc.stderr[-2000:]
    partial = layout.stage_partial(scene, "adapt")
    assert (partial / "checkpoint.json").is_file()
    assert json.loads((partial / "checkpoint.json").read_text())["tensors"] == "checkpoint-000002.safetensors"
    assert not layout.stage_dir(scene, "adapt").exists()

    res = run_adapt(config, layout, scene)  # resumes at iteration 2
    assert not res.skipped
    a = (ref_layout.lora_dir(scene) / ADAPTER_WEIGHTS_FILE).read_bytes()
    b = (layout.lora_dir(scene) / ADAPTER_WEIGHTS_FILE).read_bytes()
    assert a == b
    r1, r2 = _rows(ref_layout, scene), _rows(layout, scene)
    assert len(r1) == len(r2) == 5
    for x, y in zip(r1, r2, strict=True):
        assert {k: v for k, v in x.items() if not (isinstance(v, float) and math.isnan(v))} == {
            k: v for k, v in y.items() if not (isinstance(v, float) and math.isnan(v))
        }
    assert read_adapt_result(layout, scene).best_iteration == read_adapt_result(ref_layout, scene).best_iteration
