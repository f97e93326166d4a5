"""``RunConfig``: one batch run — which scenes, which stages, every stage's config, how to execute.

``model`` / ``weights`` / ``model_options`` set the network of both ``baseline`` and ``adapt`` (they
must agree: the adapted model is a LoRA on the baseline's; ``predict`` uses adapt's); ``device``
and ``precision`` apply to every stage that runs a model (``match`` takes the device only); use
:meth:`RunConfig.stage_config` for the config a stage actually runs with. Stage keys hold the
device *type* and the resolved precision (:mod:`selfgeom.models.runtime`), so ``--device auto``
and ``--device cpu`` share artifacts on a machine without a GPU.

The nested stage configs are the stage functions' own config types (re-exported here for the
layers above the pipeline, the CLI and the demo), so a run's keys are exactly those of calling
the stages by hand. Execution fields (engine, Dask, retries, threads, CPU allocator) do not
enter any stage key: changing them never recomputes anything.

Presets:

- ``demo``: CPU, sg-tiny, ALIKED + LightGlue matches at 1024 px and threshold 0.7 (SIFT where the packaged
  weights are missing), the full sg-tiny TTA preset with one training pair kept per view by the guard's split (see
  the comment on ``_DEMO``; adapt is the longest stage, and fewer iterations leave the sample scene's poses where
  they were) on one torch thread (the benchmarks' setting), COLMAP's ``small-images`` preset (global
  mapping: the incremental mapper registers few of the sample scene's 192x144 views); evaluation
  samples 100,000 surface points instead of the protocol's 1,000,000 (stated under the demo's table).
- ``paper``: the paper's TTA settings (``TTAConfig`` preset ``paper``), full protocol evaluation.
- ``fast``: like ``demo`` with 10 TTA iterations and 20,000 evaluation points.
- ``smoke``: for tests: 512 SIFT keypoints, the TTA ``smoke`` preset, pose + depth metrics only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal, get_args

from selfgeom.datasets.registry import DETECT_ORDER, MANIFEST_FILE, DatasetConfig, detect_kind
from selfgeom.errors import BadInputError, ConfigError
from selfgeom.matching.base import MatcherConfig
from selfgeom.models.runtime import Precision, canonical_model_options, resolve_device
from selfgeom.pipeline.allocator import CpuAllocator
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.stages import STAGE_ORDER
from selfgeom.schemas.config import StageConfig
from selfgeom.stages.adapt import AdaptConfig
from selfgeom.stages.baseline import BaselineConfig
from selfgeom.stages.colmap_reference import ColmapReferenceConfig
from selfgeom.stages.evaluate import EvaluateConfig
from selfgeom.stages.export import ExportConfig
from selfgeom.stages.filter import FilterStageConfig
from selfgeom.stages.ingest import IngestConfig
from selfgeom.stages.predict import PredictConfig
from selfgeom.stages.select_views import SelectViewsConfig
from selfgeom.tta.config import ObjectiveName, TTAConfig

__all__ = [
    "DETECT_ORDER",
    "AdaptConfig",
    "BaselineConfig",
    "ColmapReferenceConfig",
    "Engine",
    "EvaluateConfig",
    "ExportConfig",
    "FilterStageConfig",
    "IngestConfig",
    "PredictConfig",
    "RunConfig",
    "SelectViewsConfig",
    "dataset_from_path",
]

Engine = Literal["plain", "prefect"]

OBJECTIVES: tuple[str, ...] = get_args(ObjectiveName)
"""TTA methods ``RunConfig.objective`` can name."""


def _tta(name: str, **changes: Any) -> dict[str, Any]:
    return TTAConfig.preset(name, **changes).to_dict()


_SMALL_COLMAP = ColmapReferenceConfig.PRESETS["small-images"]
# The demo's small synthetic renders: ALIKED + LightGlue (SIFT, with the reason logged, where the packaged weights
# are missing), with the renders enlarged to 1024 px and the match threshold raised to 0.7 (at 384 px / 0.1 it links
# views that see different sides of the room, and those all-wrong pairs survive the filter). Its pair graph is
# sparse (20 usable pairs over 12 views), so the guard keeps at least one training pair per view
# (``GuardConfig.min_train_pairs_per_view``; the sg-tiny TTA preset leaves it at 0): with any pair free to be held
# out, two of six TTA seeds starved a view of supervision and their adaptation gained +5 % or was dropped.
# Over six TTA seeds (benchmarks/bench_demo_matchers.py, one torch thread) the guard kept the adaptation on 6 of 6,
# AUC@30 0.22 -> 0.47 (+112 %, every seed >= +10 %; SIFT on the same settings: 0.45, 6 of 6), and the exported
# model reached 0.922 on every seed (SIFT: 0.65-0.72).
_DEMO_MATCHER: dict[str, Any] = {"backend": "auto", "filter_threshold": 0.7, "min_image_side_px": 1024}
_DEMO_GUARD: dict[str, Any] = {"min_train_pairs_per_view": 1}
# One torch thread, as every benchmark runs: the adaptation's trajectory is chaotic in the floats' last bits, so
# another thread count lands elsewhere (two threads: seed 0 0.189, dropped by the guard; six seeds 0.415 after the
# guard, 5 of 6 >= +10 %), and one thread makes the demo print what benchmarks/RESULTS.md records.
_DEMO: dict[str, Any] = {
    "torch_threads": 1,
    "matcher": _DEMO_MATCHER,
    "adapt": {"tta": _tta("sg-tiny", guard=_DEMO_GUARD)},
    "colmap_reference": _SMALL_COLMAP,
    "evaluate": {"num_sample_points": 100_000},
}
_FAST: dict[str, Any] = {
    "torch_threads": 1,
    "matcher": _DEMO_MATCHER,
    "adapt": {"tta": _tta("sg-tiny", optim={"iterations": 10}, guard=_DEMO_GUARD)},
    "colmap_reference": _SMALL_COLMAP,
    "evaluate": {"num_sample_points": 20_000},
}
# smoke: seconds per stage, so SIFT (ALIKED + LightGlue, the default, takes several seconds per small scene on a CPU)
_SMOKE: dict[str, Any] = {
    "matcher": {"backend": "sift", "max_keypoints": 512},
    "adapt": {"tta": _tta("smoke")},
    "colmap_reference": _SMALL_COLMAP,
    "evaluate": {"num_sample_points": 5_000, "modes": ["pose", "sim3", "depth"]},
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunConfig(StageConfig):
    """A batch run over a dataset (or one scene) into ``work_dir``."""

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "demo": _DEMO,
        "paper": {"adapt": {"tta": _tta("paper")}},
        "fast": _FAST,
        "smoke": _SMOKE,
    }

    work_dir: str = dataclasses.field(default="runs/selfgeom", metadata={"help": "run root (artifacts per scene)"})
    dataset: DatasetConfig | None = dataclasses.field(
        default=None, metadata={"help": "the scenes to process (None: scenes already ingested in work_dir)"}
    )
    stages: tuple[str, ...] = dataclasses.field(
        default=STAGE_ORDER, metadata={"help": "stages to run (their upstream stages are added)"}
    )
    model: str | None = dataclasses.field(
        default=None, metadata={"help": "model of baseline and adapt (None: each stage's own setting)"}
    )
    weights: str | None = dataclasses.field(
        default=None, metadata={"help": "weights of baseline and adapt (None: each stage's own setting)"}
    )
    device: str | None = dataclasses.field(
        default=None,
        metadata={
            "help": "torch device of every stage that runs a model (baseline, match, adapt, predict): auto (CUDA "
            "when available), cpu, cuda, cuda:N; None: each stage's own setting (auto)"
        },
    )
    precision: Precision | None = dataclasses.field(
        default=None,
        metadata={
            "help": "autocast of baseline, adapt and predict: auto (bf16 on CUDA for VGGT, π3, DA3 as their "
            "official code; fp32 on the CPU), fp32 or bf16; None: each stage's own setting"
        },
    )
    model_options: tuple[str, ...] | None = dataclasses.field(
        default=None,
        metadata={
            "help": "adapter options KEY=VALUE of baseline and adapt (predict uses adapt's), e.g. long_side=252; "
            "None: each stage's own setting"
        },
    )
    objective: str | None = dataclasses.field(
        default=None,
        metadata={
            "help": "TTA method: self-geometry (adapt.tta as configured), free-geometry or tco (their own "
            "TTA presets: LoRA targets, rank, optimiser, schedule); None: adapt.tta as configured"
        },
    )
    ingest: IngestConfig = dataclasses.field(default_factory=IngestConfig)
    baseline: BaselineConfig = dataclasses.field(default_factory=BaselineConfig)
    matcher: MatcherConfig = dataclasses.field(default_factory=MatcherConfig)
    filter: FilterStageConfig = dataclasses.field(default_factory=FilterStageConfig)
    select_views: SelectViewsConfig = dataclasses.field(default_factory=SelectViewsConfig)
    adapt: AdaptConfig = dataclasses.field(default_factory=AdaptConfig)
    predict: PredictConfig = dataclasses.field(default_factory=PredictConfig)
    export: ExportConfig = dataclasses.field(default_factory=ExportConfig)
    colmap_reference: ColmapReferenceConfig = dataclasses.field(default_factory=ColmapReferenceConfig)
    evaluate: EvaluateConfig = dataclasses.field(default_factory=EvaluateConfig)

    engine: Engine = dataclasses.field(
        default="plain", metadata={"help": "plain: in-process loop; prefect: Prefect flows (retries, fan-out, UI)"}
    )
    concurrency: int | None = dataclasses.field(
        default=None,
        metadata={"help": "scenes in flight at once, prefect engine (None: 1 on threads, one per Dask worker)"},
    )
    dask_address: str | None = dataclasses.field(
        default=None, metadata={"help": "Dask scheduler tcp://host:port to fan scenes out to (prefect engine)"}
    )
    dask_workers: int = dataclasses.field(
        default=0, metadata={"help": "start a local Dask cluster of this many worker processes (0: none)"}
    )
    gpu_ids: tuple[int, ...] = dataclasses.field(
        default=(), metadata={"help": "local Dask cluster: CUDA devices given to the workers in turn (one each)"}
    )
    gpus_per_scene: int | None = dataclasses.field(
        default=None,
        metadata={"help": "Dask: GPU resources one scene task needs (None: 1 if gpu_ids is given, else 0)"},
    )
    retries: int = dataclasses.field(default=2, metadata={"help": "retries of a stage after a transient error"})
    retry_delay_s: tuple[float, ...] = dataclasses.field(
        default=(2.0, 10.0), metadata={"help": "seconds before each retry (the last value repeats)"}
    )
    torch_threads: int | None = dataclasses.field(
        default=None, metadata={"help": "torch.set_num_threads per scene run (None: leave torch's default)"}
    )
    cpu_allocator: CpuAllocator = dataclasses.field(
        default="auto",
        metadata={
            "help": "glibc malloc settings of the process: compact returns freed blocks above 1 MiB to the OS "
            "(a lower peak for the large models on the CPU, at some speed), default leaves glibc's; auto: "
            "compact when baseline or adapt runs a model other than sg-tiny on the CPU"
        },
    )

    def validate(self) -> None:
        if self.objective not in (None, *OBJECTIVES):
            raise ConfigError(f"RunConfig.objective must be one of {list(OBJECTIVES)}, got {self.objective!r}")
        unknown = [s for s in self.stages if s not in STAGE_ORDER]
        if unknown:
            raise ConfigError(f"RunConfig.stages: unknown stages {unknown}; stages are {list(STAGE_ORDER)}")
        if not self.stages:
            raise ConfigError("RunConfig.stages must name at least one stage")
        if self.concurrency is not None and self.concurrency < 1:
            raise ConfigError(f"RunConfig.concurrency must be >= 1, got {self.concurrency}")
        if self.dask_workers < 0 or self.retries < 0 or (self.gpus_per_scene or 0) < 0:
            raise ConfigError("RunConfig.dask_workers, retries and gpus_per_scene must be >= 0")
        if self.dask_address is not None and self.dask_workers:
            raise ConfigError("RunConfig: give dask_address (an existing cluster) or dask_workers (a local one)")
        if (self.dask_address or self.dask_workers) and self.engine != "prefect":
            raise ConfigError("RunConfig: Dask fan-out needs engine='prefect'")
        if self.gpu_ids and not self.dask_workers:
            raise ConfigError("RunConfig.gpu_ids pins the workers of a local cluster: set dask_workers too")
        if self.dask_workers and self.scene_gpus() > (1 if self.gpu_ids else 0):
            raise ConfigError(
                "RunConfig: local Dask workers advertise GPU=1 only when gpu_ids is given; "
                f"a scene asking for {self.scene_gpus()} GPU(s) would never be scheduled"
            )
        if not self.retry_delay_s or any(d < 0 for d in self.retry_delay_s):
            raise ConfigError("RunConfig.retry_delay_s must be non-empty and >= 0")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ConfigError("RunConfig.torch_threads must be >= 1 or None")
        base = (self.model or self.baseline.model, self.weights or self.baseline.weights)
        adapt = (self.model or self.adapt.model, self.weights or self.adapt.weights)
        if base != adapt:
            raise ConfigError(
                f"RunConfig: baseline runs {base[0]!r} (weights {base[1]!r}) but adapt runs {adapt[0]!r} "
                f"(weights {adapt[1]!r}); set --model / --weights for both"
            )
        if self.model_options is None and canonical_model_options(self.baseline.model_options) != (
            canonical_model_options(self.adapt.model_options)
        ):
            raise ConfigError(
                f"RunConfig: baseline.model_options {list(self.baseline.model_options)} differ from "
                f"adapt.model_options {list(self.adapt.model_options)}; set --model-options for both"
            )

    def scene_gpus(self) -> int:
        """GPU resources a scene task asks Dask for."""
        if self.gpus_per_scene is not None:
            return self.gpus_per_scene
        return 1 if self.gpu_ids else 0

    def layout(self) -> RunLayout:
        return RunLayout(self.work_dir)

    def stage_config(self, stage: str) -> StageConfig:
        """The config ``stage`` runs with: its nested config, with ``model`` / ``weights`` applied."""
        from selfgeom.pipeline.stages import get_spec

        config: StageConfig = getattr(self, get_spec(stage).config_field)
        changes: dict[str, Any] = {}
        if stage in ("baseline", "adapt", "predict"):
            changes.update({k: v for k, v in (("device", self.device), ("precision", self.precision)) if v is not None})
        if stage == "match" and self.device is not None:
            changes["device"] = resolve_device(self.device).type if self.device != "auto" else "auto"
        if stage in ("baseline", "adapt"):
            network = (("model", self.model), ("weights", self.weights), ("model_options", self.model_options))
            changes.update({k: v for k, v in network if v is not None})
            if stage == "adapt" and self.objective in ("free-geometry", "tco"):
                changes["tta"] = TTAConfig.preset(self.objective).to_dict()
            elif stage == "adapt" and self.objective == "self-geometry":
                changes["tta"] = {"objective": "self-geometry"}
        if changes:
            config = config.replace(**changes)
        return config


def dataset_from_path(path: str | Path, kind: str | None = None, **fields: Any) -> DatasetConfig:
    """A :class:`DatasetConfig` for a scene directory, a directory of scenes, or a ``manifest.json``.

    Without ``kind`` the kind is detected (:func:`~selfgeom.datasets.registry.detect_kind`: the
    first of :data:`DETECT_ORDER` that finds a scene there; one ETH3D / ScanNet++ scene directory
    becomes its dataset root and that scene); other fields (frame sampling ...) are
    ``DatasetConfig``'s defaults unless ``fields`` set them.
    """
    p = Path(path).expanduser().absolute()
    if p.is_file() and p.name == MANIFEST_FILE:
        p, kind = p.parent, kind or "synthetic"
    if not p.is_dir():
        raise BadInputError("dataset directory does not exist", path=p, fix="give a scene directory or a manifest.json")
    if kind is None:
        detected = detect_kind(p)
        if detected is None:
            raise BadInputError(
                f"no scene of any kind {list(DETECT_ORDER)} found",
                path=p,
                fix="point at a scene directory (images/ or a manifest.json) or give --dataset.kind",
            )
        kind, p, scenes = detected
        if scenes and "scenes" not in fields:
            fields = {**fields, "scenes": scenes}
    return DatasetConfig.from_dict({"kind": kind, "root": str(p), **fields})
