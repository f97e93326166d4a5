"""Progress inside long stages reaches a listener: TTA iterations with their losses, matched pairs, COLMAP mapping."""

from __future__ import annotations

from selfgeom import progress
from selfgeom.pipeline.config import RunConfig, dataset_from_path
from selfgeom.pipeline.scene import run_batch


def test_long_stages_report_their_progress(tmp_path, colmap_scene_dir) -> None:
    cfg = RunConfig.preset(
        "smoke", work_dir=str(tmp_path / "work"), torch_threads=1, stages=("adapt", "colmap_reference"),
        dataset=dataset_from_path(colmap_scene_dir).to_dict(),
    )  # fmt: skip
    events: list[progress.Progress] = []
    assert not progress.listening_now()
    with progress.listening(events.append):
        (scene,) = run_batch(cfg).scenes
    assert not progress.listening_now()
    assert scene.stages["adapt"].state == "done" and scene.stages["colmap_reference"].state in ("done", "failed")
    by_task: dict[str, list[progress.Progress]] = {}
    for e in events:
        by_task.setdefault(e.task, []).append(e)
    adapt = by_task["adapt"]
    iterations = cfg.adapt.tta.optim.iterations
    assert [e.done for e in adapt] == list(range(1, iterations + 1)) and {e.total for e in adapt} == {iterations}
    assert any("mvc=" in e.info for e in adapt) and {e.scene for e in adapt} == {scene.scene}  # the losses
    pairs = by_task["match"]
    assert pairs[0].done == 0 and pairs[-1].done == pairs[-1].total == 8 * 7 // 2  # all pairs of 8 views
    colmap = by_task["colmap_reference"]
    assert colmap[0].done == 0 and [e.done for e in colmap] == sorted(e.done for e in colmap)
    if scene.stages["colmap_reference"].state == "done":
        assert colmap[-1].done == colmap[-1].total == 8 + 2
