"""The cron deployment of the batch flow: the deployment object, its schedule and parameters, and two
invocations of its flow over a directory that gains a scene in between (only the new one is computed)."""

from __future__ import annotations

import pytest

from selfgeom.errors import ConfigError
from selfgeom.pipeline.deploy import DeployConfig, build_deployment
from selfgeom.pipeline.scene import BatchReport

pytestmark = pytest.mark.usefixtures("prefect_server")


def test_deployment_schedule_and_runs_pick_up_new_scenes(tmp_path, make_dataset) -> None:
    from prefect.flows import load_flow_from_entrypoint

    data = make_dataset(tmp_path / "data", ["a"])
    cfg = DeployConfig.preset(
        "smoke", dataset=str(data), cron="30 1 * * *", name="nightly-test", serve=False,
        run={"work_dir": str(tmp_path / "work"), "stages": ["match"], "torch_threads": 1},
    )  # fmt: skip
    deployment = build_deployment(cfg)
    assert deployment.name == "nightly-test" and deployment.flow_name == "selfgeom-batch"
    (schedule,) = deployment.schedules
    assert schedule.schedule.cron == "30 1 * * *" and schedule.active
    params = deployment.parameters["config"]
    assert params["dataset"]["root"] == str(data) and params["dataset"]["kind"] == "synthetic"
    assert deployment.entrypoint.endswith("selfgeom/pipeline/flows.py:batch_flow")

    flow = load_flow_from_entrypoint(deployment.entrypoint)
    first = BatchReport.from_dict(flow(**deployment.parameters))
    assert [(s.scene, s.states()) for s in first.scenes] == [("a", {"ingest": "done", "match": "done"})]

    make_dataset(data, ["b"])  # a new scene arrives before the next scheduled run
    second = BatchReport.from_dict(flow(**deployment.parameters))
    assert [(s.scene, s.states()) for s in second.scenes] == [
        ("a", {"ingest": "skipped", "match": "skipped"}),
        ("b", {"ingest": "done", "match": "done"}),
    ]


def test_deploy_config_checks() -> None:
    with pytest.raises(ConfigError, match="dataset"):
        build_deployment(DeployConfig())
    with pytest.raises(ConfigError, match="5 fields"):
        DeployConfig(dataset="x", cron="every night")
