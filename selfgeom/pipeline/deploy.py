"""A scheduled Prefect deployment of the batch flow over a dataset directory.

Each scheduled run lists the dataset's scenes afresh (new scenes are picked up) and every stage
of a finished scene skips on its key, so a nightly run processes only what is new or changed.
:func:`serve_deployment` runs the schedule in this process (``prefect.serve``; it needs a
Prefect API: a ``prefect server start`` and ``PREFECT_API_URL``, see docs/pipeline.md).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING, Any, ClassVar

from selfgeom.errors import ConfigError
from selfgeom.pipeline.config import RunConfig, dataset_from_path
from selfgeom.schemas.config import StageConfig

if TYPE_CHECKING:
    from prefect.deployments.runner import RunnerDeployment

__all__ = ["DeployConfig", "build_deployment", "serve_deployment"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DeployConfig(StageConfig):
    """A cron-scheduled batch run over a dataset directory."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        name: {"run": RunConfig.PRESETS[name]} for name in ("demo", "paper", "fast", "smoke")
    }

    dataset: str | None = dataclasses.field(
        default=None, metadata={"help": "dataset directory (a scene or a folder of scenes); required"}
    )
    kind: str | None = dataclasses.field(
        default=None, metadata={"help": "dataset loader kind (None: detected from the directory)"}
    )
    cron: str = dataclasses.field(default="0 2 * * *", metadata={"help": "cron schedule (UTC unless timezone set)"})
    timezone: str | None = dataclasses.field(default=None, metadata={"help": "IANA time zone of the schedule"})
    name: str = dataclasses.field(default="selfgeom-nightly", metadata={"help": "deployment name"})
    serve: bool = dataclasses.field(
        default=True, metadata={"help": "serve the schedule in this process (no: print the deployment and exit)"}
    )
    run: RunConfig = dataclasses.field(default_factory=RunConfig, metadata={"help": "the batch run's config"})

    def validate(self) -> None:
        if len(self.cron.split()) != 5:
            raise ConfigError(f"DeployConfig.cron must have 5 fields (min hour day month weekday), got {self.cron!r}")


def build_deployment(config: DeployConfig) -> RunnerDeployment:
    """The batch flow's deployment: ``config.run`` over ``config.dataset`` on ``config.cron``."""
    from prefect.client.schemas.schedules import CronSchedule

    from selfgeom.pipeline.flows import batch_flow

    if not config.dataset:
        raise ConfigError("DeployConfig.dataset: give the dataset directory (--dataset DIR)")
    dataset = dataset_from_path(config.dataset, config.kind)
    run = config.run.replace(dataset=dataset.to_dict())
    schedule = CronSchedule(cron=config.cron, timezone=config.timezone)
    return batch_flow.to_deployment(
        name=config.name,
        schedule=schedule,
        parameters={"config": run.to_dict()},
        description=f"selfgeom batch over {dataset.root} ({dataset.kind}) into {run.work_dir}",
        tags=["selfgeom"],
    )


def serve_deployment(deployment: RunnerDeployment) -> None:
    """Run the deployment's schedule in this process until interrupted."""
    from prefect import serve

    logger.info("serving deployment %s", deployment.name)
    serve(deployment)
