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

import torch

from selfgeom.artifacts.ingest import read_manifest
from selfgeom.artifacts.predictions import write_predictions
from selfgeom.datasets.images import read_image_rgb
from selfgeom.models.base import VFMOutput
from selfgeom.models.registry import get_adapter, model_code_version, weights_path
from selfgeom.models.runtime import AllViewsConfig, ModelRunConfig, keyed_config, parse_model_options
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "SPEC", "BaselineConfig", "run_baseline"]

CODE_VERSION = "baseline-1"


@dataclasses.dataclass(frozen=True, kw_only=True)
class BaselineConfig(ModelRunConfig, AllViewsConfig):
    seed: int = dataclasses.field(default=0, metadata={"help": "torch seed for the forward pass"})


def run_baseline(config: BaselineConfig, layout: RunLayout, scene: str) -> StageResult:
    """Run the frozen model on all views of the ingested ``scene`` and store its predictions."""
    from selfgeom.tta.loop import predict_all_views

    manifest = read_manifest(layout, scene)
    weights = weights_path(config.model, config.weights)
    key = make_stage_key(
        "baseline",
        f"{CODE_VERSION}+{model_code_version(config.model)}",
        keyed_config(config, config.model),
        upstream_keys=SPEC.upstream_keys(layout, scene),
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
        write_predictions(
            layout.predictions(scene, "baseline", within=out), pred, manifest.view_names, model=config.model,
            stage_key=key.digest,
        )  # fmt: skip
        return {}

    return run_stage(layout, scene, "baseline", key, write)


SPEC = StageSpec("baseline", "baseline", run_baseline, BaselineConfig, ("ingest",), outputs=("predictions.zarr",))
