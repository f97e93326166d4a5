"""Task runners for the batch flow: threads, a local Dask cluster, or an existing Dask scheduler.

One scene is one Dask task (its stages run inside it, see :mod:`selfgeom.pipeline.flows`).
GPU pinning: with ``RunConfig.scene_gpus() > 0`` scene tasks are submitted under
``dask.annotate(resources={"GPU": n})``, so a worker runs as many scenes at once as the GPU
resources it advertises allow. Workers of an existing cluster are started with
``--resources GPU=1`` and their own ``CUDA_VISIBLE_DEVICES`` (docs/pipeline.md); workers of the
local cluster (``gpu_ids`` given) advertise ``GPU=1`` and get the ids of ``gpu_ids`` in turn from
:class:`PinGPU`, before any task runs (so before torch initialises CUDA).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import distributed
from distributed.diagnostics.plugin import WorkerPlugin

from selfgeom.pipeline.config import RunConfig

if TYPE_CHECKING:
    from prefect.task_runners import TaskRunner

__all__ = ["PinGPU", "gpu_annotation", "local_cluster", "make_task_runner", "scene_slots", "uses_dask"]

logger = logging.getLogger(__name__)


class PinGPU(WorkerPlugin):
    """Worker plugin: worker ``i`` of a local cluster sees only GPU ``gpu_ids[i % len(gpu_ids)]``."""

    name = "selfgeom-pin-gpu"

    def __init__(self, gpu_ids: Sequence[int]) -> None:
        self.gpu_ids = tuple(int(g) for g in gpu_ids)

    def setup(self, worker: Any) -> None:
        index = int(worker.name) if str(worker.name).isdigit() else 0
        gpu = self.gpu_ids[index % len(self.gpu_ids)]
        os.environ["CUDA_VISIBLE_DEVICES"] = str(gpu)
        logger.info("dask worker %s pinned to GPU %d", worker.name, gpu)


def local_cluster(n_workers: int, gpu_ids: Sequence[int] = (), threads_per_worker: int = 1) -> distributed.LocalCluster:
    """A local cluster of ``n_workers`` worker processes; with ``gpu_ids`` each advertises ``GPU=1`` and is pinned."""
    cluster = distributed.LocalCluster(
        n_workers=n_workers,
        processes=True,
        threads_per_worker=threads_per_worker,
        resources={"GPU": 1} if gpu_ids else None,
        dashboard_address=None,
        silence_logs=logging.WARNING,
    )
    if gpu_ids:
        with distributed.Client(cluster) as client:
            client.register_plugin(PinGPU(gpu_ids))
    return cluster


def uses_dask(config: RunConfig) -> bool:
    return bool(config.dask_address or config.dask_workers)


def scene_slots(config: RunConfig, n_scenes: int) -> int:
    """How many scenes the batch flow keeps in flight: ``concurrency``, else what the runner can hold."""
    if config.concurrency is not None:
        return config.concurrency
    if config.dask_workers:
        return config.dask_workers
    if config.dask_address:
        return max(n_scenes, 1)  # the scheduler queues them by worker resources
    return 1


def make_task_runner(config: RunConfig, n_scenes: int) -> TaskRunner:
    """The task runner for :func:`selfgeom.pipeline.flows.batch_flow` under ``config``."""
    if config.dask_address:
        from prefect_dask import DaskTaskRunner

        return DaskTaskRunner(address=config.dask_address)
    if config.dask_workers:
        from prefect_dask import DaskTaskRunner

        return DaskTaskRunner(
            cluster_class=local_cluster,
            cluster_kwargs={"n_workers": config.dask_workers, "gpu_ids": tuple(config.gpu_ids)},
        )
    from prefect.task_runners import ThreadPoolTaskRunner

    return ThreadPoolTaskRunner(max_workers=scene_slots(config, n_scenes))


@contextlib.contextmanager
def gpu_annotation(config: RunConfig) -> Iterator[None]:
    """``dask.annotate(resources={"GPU": n})`` when scenes go to a Dask cluster and need GPUs, else nothing."""
    if uses_dask(config) and config.scene_gpus() > 0:
        import dask

        with dask.annotate(resources={"GPU": config.scene_gpus()}):
            yield
    else:
        yield
