"""Export stage: a prediction set's cameras as a COLMAP model refined on the filtered matches, a fused
point cloud, and copies of the predictions and the LoRA adapter.

Output (``layout.export_dir(scene)``, COLMAP's own layout; :func:`selfgeom.artifacts.export.model_dir` is the
path to open):

- ``sparse/0/``: the model, binary and text files (:func:`selfgeom.export.colmap.build_model`:
  cameras at the original image size, tracks of the filter stage's kept matches triangulated with
  the cameras, coarse-to-fine bundle adjustment with a robust loss, focal lengths refined, kept
  only if a GT-free check accepts it);
- ``predicted/``: the output cameras as predicted, with the points they triangulate at the final
  limits (only when ``sparse/0`` holds refined cameras: otherwise it is this model);
- ``points.ply``: the fused cloud of confident depth pixels in the prediction's frame
  (:mod:`selfgeom.export.ply`);
- ``predictions.zarr``: a copy of the source predictions; ``lora/``: a copy of the adapt stage's
  LoRA (source ``predict`` only, when the adapt stage has one);
- ``export.json``: the summary (images, points, track length, reprojection error and focal
  lengths of the predicted and the exported cameras, each refinement round, warnings).

A degenerate model (too few points, zero baseline) fails the stage with
:class:`~selfgeom.export.colmap.ExportDegenerateError`; a rejected refinement or images left
without points are stage warnings (``selfgeom status`` shows them). The key covers the config and
the ingest, match, filter and source stages' keys. Atomic by :func:`~selfgeom.pipeline.store.run_stage`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from selfgeom.artifacts.export import EXPORT_FILES, model_dir
from selfgeom.artifacts.filter import read_filtered
from selfgeom.artifacts.ingest import read_manifest
from selfgeom.artifacts.match import read_matches
from selfgeom.artifacts.predictions import read_predictions
from selfgeom.datasets.images import read_image_rgb
from selfgeom.errors import ArtifactError, ConfigError
from selfgeom.export.colmap import ColmapExportOptions, build_model, intrinsics_at_original_size, write_model
from selfgeom.export.ply import fused_point_cloud, write_ply
from selfgeom.export.tracks import build_tracks
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage, write_stage_warnings
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "SPEC", "ExportConfig", "run_export"]

CODE_VERSION = "export-3"


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExportConfig(StageConfig):
    source: Literal["predict", "baseline"] = dataclasses.field(
        default="predict", metadata={"help": "prediction set to export (adapted or frozen model)"}
    )
    colmap: ColmapExportOptions = dataclasses.field(default_factory=ColmapExportOptions)
    """How the COLMAP model is built and refined."""
    ply_keep_fraction: float = dataclasses.field(
        default=0.5, metadata={"help": "share of the most confident depth pixels fused into points.ply"}
    )
    ply_voxel_fraction: float = dataclasses.field(
        default=0.005, metadata={"help": "points.ply voxel edge as a fraction of the median depth"}
    )

    def validate(self) -> None:
        if not 0.0 < self.ply_keep_fraction <= 1.0 or not self.ply_voxel_fraction > 0.0:
            raise ConfigError("ExportConfig: ply_keep_fraction must be in (0, 1] and ply_voxel_fraction > 0")


def _check_names(what: str, names: tuple[str, ...], expected: tuple[str, ...], scene: str) -> None:
    if tuple(names) != tuple(expected):
        raise ArtifactError(
            f"scene {scene!r}: {what} lists views {list(names)[:4]}..., the manifest {list(expected)[:4]}..."
        )


def _finite_or_none(obj: object) -> object:
    """``obj`` with every non-finite float replaced by None (for strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def run_export(config: ExportConfig, layout: RunLayout, scene: str) -> StageResult:
    """Export the ``config.source`` predictions of ``scene`` (see the module docstring)."""
    key = make_stage_key(
        "export", CODE_VERSION, config,
        upstream_keys=SPEC.upstream_keys(layout, scene, config),
    )  # fmt: skip

    def write(out: Path) -> dict[str, float]:
        t0 = time.monotonic()
        manifest = read_manifest(layout, scene)
        names = manifest.view_names
        pred = read_predictions(layout, scene, config.source)
        matches = read_matches(layout, scene)
        filtered = read_filtered(layout, scene)
        _check_names(f"{config.source} predictions", pred.image_names, names, scene)
        _check_names("the match stage", matches.view_names, names, scene)
        _check_names("the filter stage", filtered.view_names, names, scene)
        images = [read_image_rgb(manifest.resolve(v.image_path), scene=scene) for v in manifest.views]
        image_hw = [(v.height, v.width) for v in manifest.views]
        input_hw = (int(pred.depth.shape[1]), int(pred.depth.shape[2]))

        kept = filtered.kept_keypoint_matches()
        num_keypoints = [len(k) for k in matches.keypoints_px]
        tracks = build_tracks(kept, num_keypoints, min_track_length=config.colmap.min_track_length)
        K = intrinsics_at_original_size(pred.K, input_hw, image_hw)
        model = build_model(
            names, image_hw, K, pred.cam_from_world, matches.keypoints_px, kept, config.colmap,
            images=images, scene=scene,
        )  # fmt: skip
        root = layout.export_dir(scene, within=out)
        write_model(model.reconstruction, root / EXPORT_FILES["model"])
        if model.refined:
            write_model(model.predicted, root / EXPORT_FILES["predicted"])
        t_model = time.monotonic()
        info: dict[str, object] = {
            "scene": scene,
            "source": config.source,
            "model_dir": EXPORT_FILES["model"],
            **model.summary(),
            "num_kept_matches": int(sum(len(p.idx_i) for p in kept)),
            "num_tracks": len(tracks),
            "num_tracks_inconsistent": tracks.num_inconsistent,
        }

        small = np.stack([cv2.resize(im, (input_hw[1], input_hw[0]), interpolation=cv2.INTER_AREA) for im in images])
        points, colours = fused_point_cloud(
            pred.depth, pred.conf, pred.K, pred.cam_from_world, small,
            keep_fraction=config.ply_keep_fraction, voxel_fraction=config.ply_voxel_fraction,
        )  # fmt: skip
        write_ply(root / EXPORT_FILES["ply"], points, colours)
        info["num_ply_points"] = len(points)
        shutil.copytree(layout.predictions(scene, config.source), root / EXPORT_FILES["predictions"])
        lora = layout.lora_dir(scene)
        info["lora"] = config.source == "predict" and lora.is_dir()
        if info["lora"]:
            shutil.copytree(lora, root / EXPORT_FILES["lora"])
        text = json.dumps(_finite_or_none(info), indent=1, sort_keys=True, allow_nan=False)
        atomic_write_bytes(root / EXPORT_FILES["info"], text.encode("utf-8"))
        write_stage_warnings(out, model.warnings)
        logger.info(
            "scene %s: exported %d images, %d points (mean track length %.2f, %.3f px) to %s",
            scene, info["num_images"], info["num_points"], info["mean_track_length"], info["mean_reproj_px"],
            model_dir(layout, scene),
        )  # fmt: skip
        return {"model_s": t_model - t0, "ply_copy_s": time.monotonic() - t_model}

    return run_stage(layout, scene, "export", key, write)


SPEC = StageSpec(
    "export", "export", run_export, ExportConfig, ("ingest", "match", "filter"), source_field="source",
    outputs=("colmap",),
)  # fmt: skip
