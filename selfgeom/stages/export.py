"""Export stage: the adapted (or baseline) predictions as a COLMAP model with real multi-view tracks,
a fused point cloud, and copies of the predictions and the LoRA adapter.

Output (``layout.export_dir(scene)``):

- ``sparse/`` (binary) and ``sparse_txt/`` (text): the model built from the predictions
  (:func:`selfgeom.export.colmap.build_reconstruction`) on tracks of the filter stage's kept
  matches (:func:`selfgeom.export.tracks.build_tracks`); with ``run_ba`` also ``sparse_ba/``,
  the same model after pycolmap bundle adjustment (the predictions stay untouched in ``sparse/``);
- ``points.ply``: the fused cloud of confident depth pixels (:mod:`selfgeom.export.ply`);
- ``predictions.zarr``: a copy of the source predictions; ``lora/``: a copy of the adapt stage's
  LoRA (source ``predict`` only, when the adapt stage has one);
- ``export.json``: counts and reprojection errors before/after BA.

The key covers the config and the ingest, match, filter and source stages' keys. Atomic by
:func:`~selfgeom.pipeline.store.run_stage`: a killed export leaves no partial output.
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

from selfgeom.datasets.images import read_image_rgb
from selfgeom.errors import ArtifactError, ConfigError
from selfgeom.export.colmap import build_reconstruction, mean_reprojection_error, run_bundle_adjustment, write_model
from selfgeom.export.ply import fused_point_cloud, write_ply
from selfgeom.export.tracks import PairKeypointMatches, build_tracks
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage, upstream_key
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import StageConfig
from selfgeom.stages.baseline import read_predictions
from selfgeom.stages.filter import read_filtered
from selfgeom.stages.ingest import read_manifest
from selfgeom.stages.match import read_matches

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "EXPORT_FILES", "ExportConfig", "read_export_info", "run_export"]

CODE_VERSION = "export-2"

EXPORT_FILES = {
    "sparse": "sparse",
    "sparse_txt": "sparse_txt",
    "sparse_ba": "sparse_ba",
    "ply": "points.ply",
    "predictions": "predictions.zarr",
    "lora": "lora",
    "info": "export.json",
}
"""Names inside ``layout.export_dir(scene)``."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExportConfig(StageConfig):
    source: Literal["predict", "baseline"] = dataclasses.field(
        default="predict", metadata={"help": "prediction set to export (adapted or frozen model)"}
    )
    min_track_length: int = dataclasses.field(default=2, metadata={"help": "fewest views a track must span"})
    max_reproj_px: float = dataclasses.field(
        default=8.0, metadata={"help": "drop track observations reprojecting farther (original px)"}
    )
    ply_keep_fraction: float = dataclasses.field(
        default=0.5, metadata={"help": "share of the most confident depth pixels fused into points.ply"}
    )
    ply_voxel_fraction: float = dataclasses.field(
        default=0.005, metadata={"help": "points.ply voxel edge as a fraction of the median depth"}
    )
    run_ba: bool = dataclasses.field(default=True, metadata={"help": "also write a bundle-adjusted model (sparse_ba/)"})
    ba_refine_focal: bool = dataclasses.field(default=False, metadata={"help": "let BA refine the focal lengths"})
    ba_max_iterations: int = dataclasses.field(default=100, metadata={"help": "Ceres iterations of the BA"})

    def validate(self) -> None:
        if self.min_track_length < 2:
            raise ConfigError(f"ExportConfig.min_track_length must be >= 2, got {self.min_track_length}")
        if not self.max_reproj_px > 0:
            raise ConfigError(f"ExportConfig.max_reproj_px must be > 0, got {self.max_reproj_px}")
        if not 0.0 < self.ply_keep_fraction <= 1.0 or not self.ply_voxel_fraction > 0.0:
            raise ConfigError("ExportConfig: ply_keep_fraction must be in (0, 1] and ply_voxel_fraction > 0")
        if self.ba_max_iterations < 1:
            raise ConfigError(f"ExportConfig.ba_max_iterations must be >= 1, got {self.ba_max_iterations}")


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
    return obj


def run_export(config: ExportConfig, layout: RunLayout, scene: str) -> StageResult:
    """Export the ``config.source`` predictions of ``scene`` (see the module docstring)."""
    key = make_stage_key(
        "export", CODE_VERSION, config,
        upstream_keys=[upstream_key(layout, scene, s) for s in ("ingest", "match", "filter", config.source)],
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

        kept = [PairKeypointMatches(p.i, p.j, p.idx_i[p.keep], p.idx_j[p.keep]) for p in filtered.usable_pairs()]
        tracks = build_tracks(kept, [len(k) for k in matches.keypoints_px], min_track_length=config.min_track_length)
        model = build_reconstruction(
            names, image_hw, pred.K, input_hw, pred.cam_from_world, pred.depth, tracks, matches.keypoints_px,
            images=images, max_reproj_px=config.max_reproj_px, min_track_length=config.min_track_length,
        )  # fmt: skip
        rec = model.reconstruction
        root = layout.export_dir(scene, within=out)
        write_model(rec, root / EXPORT_FILES["sparse"], root / EXPORT_FILES["sparse_txt"])
        t_model = time.monotonic()
        info: dict[str, object] = {
            "scene": scene,
            "source": config.source,
            "num_cameras": rec.num_cameras(),
            "num_images": rec.num_images(),
            "num_points": rec.num_points3D(),
            "num_observations": int(rec.compute_num_observations()),
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
            "mean_reproj_px": mean_reprojection_error(rec),
            "num_kept_matches": int(sum(len(p.idx_i) for p in kept)),
            "num_tracks": len(tracks),
            "num_tracks_inconsistent": tracks.num_inconsistent,
            "num_tracks_short": tracks.num_short,
            "num_tracks_dropped_reprojection": model.num_tracks_dropped,
            "num_observations_dropped_reprojection": model.num_observations_dropped,
            "ba": None,
        }
        if config.run_ba and rec.num_points3D() > 0:
            ba = run_bundle_adjustment(
                rec, refine_focal_length=config.ba_refine_focal, max_num_iterations=config.ba_max_iterations,
                max_reproj_px=config.max_reproj_px,
            )
            write_model(rec, root / EXPORT_FILES["sparse_ba"])
            info["ba"] = dataclasses.asdict(ba)
        elif config.run_ba:
            info["ba"] = {"skipped": "the model has no 3D points"}
        t_ba = time.monotonic()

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
        logger.info(
            "scene %s: exported %d images, %d points (mean track length %.2f, %.3f px)",
            scene, info["num_images"], info["num_points"], info["mean_track_length"], info["mean_reproj_px"],
        )  # fmt: skip
        return {"model_s": t_model - t0, "ba_s": t_ba - t_model, "ply_copy_s": time.monotonic() - t_ba}

    return run_stage(layout, scene, "export", key, write)


def read_export_info(layout: RunLayout, scene: str) -> dict[str, object]:
    """``export.json`` of the scene's export stage."""
    path = layout.export_dir(scene) / EXPORT_FILES["info"]
    if not path.is_file():
        raise ArtifactError(f"{path} does not exist; run the export stage of scene {scene!r}")
    return json.loads(path.read_text(encoding="utf-8"))
