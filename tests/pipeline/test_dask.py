"""The batch flow on a real local Dask cluster of two worker processes, one "GPU" each.

``CUDA_VISIBLE_DEVICES`` stands in for the GPUs: each worker is pinned to one id, every scene
task asks for ``GPU=1``, so the two scenes run in two different worker processes, each seeing
one device. Results (the matches) equal the plain in-process runner's.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from selfgeom.artifacts.match import read_matches
from selfgeom.pipeline.config import RunConfig, dataset_from_path
from selfgeom.pipeline.scene import run_batch

pytestmark = pytest.mark.usefixtures("prefect_server")


def test_two_scenes_on_two_dask_worker_processes(tmp_path, make_dataset) -> None:
    from selfgeom.pipeline.flows import run_prefect_batch

    data = make_dataset(tmp_path / "data", ["a", "b"])
    cfg = RunConfig.preset(
        "smoke", work_dir=str(tmp_path / "work"), torch_threads=1, engine="prefect", stages=["match"],
        dask_workers=2, gpu_ids=[3, 5], dataset=dataset_from_path(data).to_dict(),
    )  # fmt: skip
    report = run_prefect_batch(cfg)
    assert report.ok, [(s.scene, r.stage, r.message) for s in report.scenes for r in s.failed()]
    assert [s.scene for s in report.scenes] == ["a", "b"]
    pids = {s.pid for s in report.scenes}
    assert len(pids) == 2 and os.getpid() not in pids  # two worker processes, not this one
    assert sorted(s.cuda_visible_devices for s in report.scenes) == ["3", "5"]  # one pinned GPU each

    plain = cfg.replace(work_dir=str(tmp_path / "plain"), engine="plain", dask_workers=0, gpu_ids=[])
    assert run_batch(plain).ok
    for scene in ("a", "b"):
        ma, mb = read_matches(cfg.layout(), scene), read_matches(plain.layout(), scene)
        assert [p.num_matches for p in ma.pairs] == [p.num_matches for p in mb.pairs]
        for pa, pb in zip(ma.pairs, mb.pairs, strict=True):
            np.testing.assert_array_equal(ma.uv(pa)[0], mb.uv(pb)[0])
