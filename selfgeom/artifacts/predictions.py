"""Per-view predictions (Zarr ``view_predictions``) of the frozen model (``baseline``) and the
adapted one (``predict``): z-depth, confidence, ``K`` in pixels of the model input and
``cam_from_world`` (OpenCV), at the model's input resolution."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from selfgeom.models.base import VFMOutput
from selfgeom.pipeline.layout import PredictionStage, RunLayout
from selfgeom.schemas.artifacts import PREDICTIONS, create_view_arrays, open_view_arrays, write_view

__all__ = ["Predictions", "read_predictions", "write_predictions"]


@dataclasses.dataclass(frozen=True)
class Predictions:
    """One prediction set read back: ``cam_from_world (N,4,4)``, ``K (N,3,3)``, ``depth``/``conf (N,h,w)``."""

    image_names: tuple[str, ...]
    cam_from_world: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    conf: np.ndarray

    def to_output(self, device: str | torch.device = "cpu") -> VFMOutput:
        """The predictions as a float32 :class:`~selfgeom.models.base.VFMOutput` on ``device``."""

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=torch.float32)

        return VFMOutput(
            cam_from_world=t(self.cam_from_world), K=t(self.K), depth=t(self.depth), depth_conf=t(self.conf)
        )


def read_predictions(layout: RunLayout, scene: str, stage: PredictionStage = "baseline") -> Predictions:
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


def write_predictions(
    path: Path,
    pred: VFMOutput,
    image_names: Sequence[str],
    *,
    model: str,
    stage_key: str,
    extra_attrs: Mapping[str, Any] | None = None,
) -> None:
    """Store ``pred`` (one view per name, at its own resolution) as a new ``view_predictions`` group;
    its attributes name the ``model`` and the input size, then ``extra_attrs``."""
    h, w = (int(s) for s in pred.depth.shape[-2:])
    group = create_view_arrays(
        path, PREDICTIONS, len(image_names), h, w, image_names=image_names, stage_key=stage_key,
        extra_attrs={"model": model, "input_hw": [h, w], **(extra_attrs or {})},
    )  # fmt: skip
    for i in range(len(image_names)):
        write_view(
            group, i, depth=pred.depth[i].cpu().numpy(), conf=pred.depth_conf[i].cpu().numpy(),
            K=pred.K[i].double().cpu().numpy(), cam_from_world=pred.cam_from_world[i].double().cpu().numpy(),
        )  # fmt: skip
