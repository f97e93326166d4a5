"""Baseline stage: the frozen VFM's predictions for every view of a scene.

Output: ``<scene>/baseline/predictions.zarr`` (schema ``view_predictions``): z-depth, confidence,
``K`` (pixels of the model input) and ``cam_from_world`` (OpenCV) per view, at the model's input
resolution. Views beyond ``chunk_size`` are predicted in chunks that each contain view 0
(:func:`selfgeom.tta.loop.predict_all_views`, as the predict stage does). The key covers the model
name and its code version, its options, the device type and resolved precision
(:func:`selfgeom.models.runtime.keyed_config`), the weights file's fingerprint and the ingested
manifest.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import torch

from selfgeom.datasets.images import read_image_rgb
from selfgeom.errors import ConfigError
from selfgeom.models.base import VFMOutput
from selfgeom.models.runtime import Precision, keyed_config, parse_model_options
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage, upstream_key
from selfgeom.schemas.artifacts import PREDICTIONS, create_view_arrays, open_view_arrays, write_view
from selfgeom.schemas.config import StageConfig
from selfgeom.stages.ingest import read_manifest

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "BaselineConfig", "Predictions", "read_predictions", "run_baseline"]

CODE_VERSION = "baseline-1"


@dataclasses.dataclass(frozen=True, kw_only=True)
class BaselineConfig(StageConfig):
    model: str = dataclasses.field(default="sg-tiny", metadata={"help": "model registry name"})
    weights: str | None = dataclasses.field(
        default=None, metadata={"help": "local weights file or directory (None: the shipped sg-tiny weights)"}
    )
    device: str = dataclasses.field(
        default="auto", metadata={"help": "torch device: auto (CUDA when available), cpu, cuda, cuda:N"}
    )
    precision: Precision = dataclasses.field(
        default="auto", metadata={"help": "auto: the official inference precision (bf16 on CUDA for VGGT, π3, DA3)"}
    )
    model_options: tuple[str, ...] = dataclasses.field(
        default=(), metadata={"help": "adapter options KEY=VALUE, e.g. long_side=252"}
    )
    chunk_size: int = dataclasses.field(
        default=64, metadata={"help": "views per forward (each chunk includes view 0); more views are chunked"}
    )
    seed: int = dataclasses.field(default=0, metadata={"help": "torch seed for the forward pass"})

    def validate(self) -> None:
        if self.chunk_size < 2:
            raise ConfigError(f"BaselineConfig.chunk_size must be >= 2, got {self.chunk_size}")
        parse_model_options(self.model_options)


@dataclasses.dataclass(frozen=True)
class Predictions:
    """One prediction set read back: ``cam_from_world (N,4,4)``, ``K (N,3,3)``, ``depth``/``conf (N,h,w)``."""

    image_names: tuple[str, ...]
    cam_from_world: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    conf: np.ndarray


def _weights_path(config: BaselineConfig) -> Path | None:
    if config.weights is not None:
        return Path(config.weights)
    if config.model == "sg-tiny":
        from selfgeom.models.sg_tiny.adapter import default_weights_path

        return default_weights_path()
    return None


def run_baseline(config: BaselineConfig, layout: RunLayout, scene: str) -> StageResult:
    """Run the frozen model on all views of the ingested ``scene`` and store its predictions."""
    from selfgeom.models.registry import get_adapter, model_code_version
    from selfgeom.tta.loop import predict_all_views

    manifest = read_manifest(layout, scene)
    weights = _weights_path(config)
    key = make_stage_key(
        "baseline", f"{CODE_VERSION}+{model_code_version(config.model)}", keyed_config(config, config.model),
        upstream_keys=[upstream_key(layout, scene, "ingest")],
        raw_inputs=[] if weights is None else [weights],
    )

    def write(out: Path) -> dict[str, float]:
        torch.manual_seed(config.seed)
        adapter = get_adapter(
            config.model, weights=weights, device=config.device, precision=config.precision,
            **parse_model_options(config.model_options),
        )  # fmt: skip
        images = [read_image_rgb(manifest.resolve(v.image_path), scene=scene) for v in manifest.views]
        inputs = adapter.preprocess(images)
        pred: VFMOutput = predict_all_views(adapter, inputs, chunk_size=config.chunk_size)
        h, w = inputs.input_hw
        group = create_view_arrays(
            layout.predictions(scene, "baseline", within=out), PREDICTIONS, len(images), h, w,
            image_names=manifest.view_names, stage_key=key.digest,
            extra_attrs={"model": config.model, "input_hw": [h, w]},
        )
        for i, name in enumerate(manifest.view_names):
            write_view(
                group, i, depth=pred.depth[i].cpu().numpy(), conf=pred.depth_conf[i].cpu().numpy(),
                K=pred.K[i].double().cpu().numpy(), cam_from_world=pred.cam_from_world[i].double().cpu().numpy(),
            )
            logger.debug("scene %s: stored baseline view %s", scene, name)
        return {}

    return run_stage(layout, scene, "baseline", key, write)


def read_predictions(layout: RunLayout, scene: str, stage: str = "baseline") -> Predictions:
    """A complete prediction set of ``scene`` (``baseline`` or ``predict``)."""
    group = open_view_arrays(layout.predictions(scene, stage), require_complete=True, spec=PREDICTIONS)
    views = [group.read_view(i) for i in range(len(group.image_names))]
    return Predictions(
        image_names=tuple(group.image_names),
        cam_from_world=np.stack([v["cam_from_world"] for v in views]),
        K=np.stack([v["K"] for v in views]),
        depth=np.stack([v["depth"] for v in views]),
        conf=np.stack([v["conf"] for v in views]),
    )
