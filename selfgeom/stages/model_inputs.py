"""What the stages that run the adapted model (adapt, predict) read from their upstreams, made ready
for the model: the ingested views preprocessed for an adapter, and the filter stage's matches of
the usable pairs in model-input px. A helper of those stages, not a stage."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from selfgeom.artifacts.filter import FilteredMatches
from selfgeom.artifacts.ingest import read_manifest
from selfgeom.datasets.images import read_image_rgb
from selfgeom.geometry.conventions import original_to_model_px
from selfgeom.models.base import ModelInput, VFMAdapter
from selfgeom.pipeline.layout import RunLayout
from selfgeom.tta.objectives import MatchPair

__all__ = ["load_scene_inputs", "match_pairs"]


def match_pairs(
    filtered: FilteredMatches, input_hw: tuple[int, int], original_hw: tuple[tuple[int, int], ...]
) -> list[MatchPair]:
    """The verified matches of the usable pairs in model-input px, with the filter's ``keep``.

    Matches the model-free verification rejected are left out: TTA's re-filtering re-decides only
    the baseline-dependent EC / MVC verdicts, and the guard's held-out pairs are scored on the rest."""
    out = []
    for p in filtered.usable_pairs():
        v = np.asarray(p.verified, dtype=bool)
        uv_i = original_to_model_px(p.uv_i[v], original_hw[p.i], input_hw)
        uv_j = original_to_model_px(p.uv_j[v], original_hw[p.j], input_hw)
        out.append(
            MatchPair(
                i=p.i,
                j=p.j,
                uv_i=torch.from_numpy(uv_i).float(),
                uv_j=torch.from_numpy(uv_j).float(),
                keep=torch.from_numpy(np.asarray(p.keep, dtype=bool)[v]),
            )
        )
    return out


def load_scene_inputs(
    layout: RunLayout, scene: str, adapter: VFMAdapter
) -> tuple[ModelInput, torch.Tensor, tuple[str, ...]]:
    """The ingested views preprocessed for ``adapter``, their RGB ``(N, 3, h, w)`` in [0, 1] at the
    model's resolution, and the view names."""
    from selfgeom.models.preprocess import preprocess_images

    manifest = read_manifest(layout, scene)
    images = [read_image_rgb(manifest.resolve(v.image_path), scene=scene) for v in manifest.views]
    inputs = adapter.preprocess(images)
    rule = adapter.input_rule
    unit = (
        inputs
        if rule.normalisation == "unit"
        else preprocess_images(images, dataclasses.replace(rule, normalisation="unit"))
    )
    return inputs, unit.images[0].clamp(0.0, 1.0), tuple(manifest.view_names)
