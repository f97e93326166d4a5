"""The pipeline commands of the CLI: run (dataset dir / manifest / config file), status, deploy, errors."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from selfgeom.cli import build_parser, main
from selfgeom.pipeline.config import RunConfig


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    import torch

    from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate

    torch.set_num_threads(1)
    cfg = SyntheticSceneConfig.preset("demo", trajectory="walk", n_views=4, width=160, height=120, gt_points=20_000)
    return Path(load_or_generate(cfg, tmp_path_factory.mktemp("scenes")).root)


@pytest.fixture(autouse=True)
def wide_terminal(monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "250")


def _run(work: Path, source: str, *extra: str) -> int:
    return main(["run", source, "--preset", "smoke", "--work-dir", str(work), "--torch-threads", "1", *extra])


def test_options_come_from_the_configs() -> None:
    text = build_parser()._subparsers._group_actions[0].choices["run"].format_help()  # type: ignore[union-attr]
    for flag in ("--dask-address", "--dask-workers", "--engine", "--adapt.tta.optim.iterations", "--dataset.kind",
                 "--stages", "--concurrency", "--evaluate.num-sample-points"):  # fmt: skip
        assert flag in text, flag


def test_run_a_scene_then_status(tmp_path, scene_dir, capsys) -> None:
    work = tmp_path / "work"
    assert _run(work, str(scene_dir), "--stages", "match") == 0
    out = capsys.readouterr().out
    assert "1 of 1 scenes complete" in out
    (scene,) = [p.name for p in work.iterdir() if not p.name.startswith(("_", "."))]

    assert main(["status", str(work)]) == 0
    out = capsys.readouterr().out
    assert scene in out and "done" in out and "pending" in out

    assert main(["status", str(work), "--format", "json"]) == 0
    (status,) = json.loads(capsys.readouterr().out)
    assert status["scene"] == scene
    assert {k: v["state"] for k, v in status["stages"].items() if v["state"] != "pending"} == {
        "ingest": "done", "match": "done",
    }  # fmt: skip

    # The same run from its manifest file and from a config file: everything is cached.
    assert _run(work, str(scene_dir / "manifest.json"), "--stages", "match") == 0
    assert "cached" in capsys.readouterr().out
    config = tmp_path / "run.json"
    saved = RunConfig.preset(
        "smoke", work_dir=str(work), stages=["match"], torch_threads=1,
        dataset={"kind": "synthetic", "root": str(scene_dir)},
    )  # fmt: skip
    config.write_text(saved.to_json())
    assert main(["run", str(config)]) == 0
    out = capsys.readouterr().out
    assert "cached" in out and "done" not in out


def test_failures_give_exit_codes_and_reasons(tmp_path, scene_dir, capsys) -> None:
    assert _run(tmp_path / "w", str(tmp_path / "missing")) == 2
    assert "dataset directory does not exist" in capsys.readouterr().err
    assert main(["run", "--preset", "smoke", "--stages", "fly"]) == 2
    assert "unknown stages" in capsys.readouterr().err

    bad = tmp_path / "bad"
    shutil.copytree(scene_dir, bad)
    (bad / "depth" / "view_000.npy").unlink()
    assert _run(tmp_path / "w2", str(bad), "--stages", "match") == 1
    out = capsys.readouterr().out
    assert "BadInputError" in out and "view_000.npy" in out and "0 of 1 scenes complete" in out


def test_deploy_without_serving(tmp_path, scene_dir, capsys) -> None:
    code = main(["deploy", "--dataset", str(scene_dir.parent), "--cron", "15 3 * * 1", "--no-serve",
                 "--run.work-dir", str(tmp_path / "nightly")])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "selfgeom-batch/selfgeom-nightly" in out and "15 3 * * 1" in out


def test_train_tiny_progress_follows_the_trainers_step_lines() -> None:
    import inspect
    import logging

    from rich.console import Console
    from rich.progress import Progress

    from selfgeom.cli import _TrainingBar
    from selfgeom.models.sg_tiny import train

    assert '"step %d/%d %s (%.0f s)"' in inspect.getsource(train)  # the records the bar reads
    with Progress(console=Console(file=open(os.devnull, "w"))) as display:
        bar = _TrainingBar(display, echo=False)
        record = logging.LogRecord(
            "t", logging.INFO, "", 0, "step %d/%d %s (%.0f s)", (30, 3500, "total=0.5", 12.0), None
        )
        bar.handle(record)
        (task,) = display.tasks
        assert (task.completed, task.total) == (30, 3500) and "total=0.5" in task.description
