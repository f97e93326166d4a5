"""colmap_reference stage: a classical SIFT SfM reconstruction of the ingested images (pycolmap, CPU).

Feature extraction, exhaustive matching with geometric verification, then incremental (or
global, GLOMAP) mapping; the largest model (most registered images, then most points) is kept.
Image names in the model are the scene's view names. It serves as a comparison method
(``colmap`` rows of the evaluate stage) and as pose-only ground truth for scenes without GT
(:mod:`selfgeom.eval.reference`).

Determinism: ``pycolmap.set_random_seed(seed)``, the mapper's ``random_seed`` and
``num_threads`` threads (default 1; more threads are faster but may change the result).

Output (``<scene>/colmap_reference/``): ``sparse/`` (binary model) and ``reference.json``
(registered / unregistered views, points, mean reprojection error and track length, models
found, cameras, timings). A scene where nothing can be reconstructed raises
:class:`ReferenceReconstructionError` (a :class:`~selfgeom.errors.BadInputError`; nothing is
written and the other stages are unaffected).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import pycolmap

from selfgeom import progress
from selfgeom.artifacts.ingest import read_manifest
from selfgeom.errors import BadInputError, ConfigError
from selfgeom.export.colmap import quiet_colmap
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = [
    "CODE_VERSION",
    "ColmapReferenceConfig",
    "ReferenceReconstructionError",
    "run_colmap_reference",
]

CODE_VERSION = "colmap_reference-1"


class ReferenceReconstructionError(BadInputError):
    """COLMAP reconstructed no model of the scene (too few features, matches or overlap)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ColmapReferenceConfig(StageConfig):
    """SIFT SfM with pycolmap. Defaults are COLMAP's own except ``max_image_size`` and threads.

    Preset ``small-images``: global mapping (GLOMAP) and relaxed inlier minimums. Measured on the
    shipped 192x144 sample scene (12 views): incremental mapping with COLMAP's defaults registered
    4 views (AUC@30 0.77 against GT), global mapping 10 (AUC@30 0.78); on a synthetic 256x192
    orbit (12 views) 6 (0.93) against 12 (0.92). Global mapping is not always better: on a
    320x240 walk (10 views, near-planar pairs) it registered all views with wrong poses
    (AUC@30 0.13) where incremental mapping registered 5 exactly (1.0). On templeSparseRing
    (16 views, 640x480) the defaults register 13 views, AUC@30 0.97.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "colmap": {},
        "small-images": {"mapper": "global", "init_min_num_inliers": 30, "abs_pose_min_num_inliers": 15},
    }

    max_image_size: int = dataclasses.field(
        default=1600, metadata={"help": "longest image side for SIFT (images are downscaled; -1: full size)"}
    )
    camera_model: Literal["SIMPLE_RADIAL", "PINHOLE"] = dataclasses.field(
        default="SIMPLE_RADIAL", metadata={"help": "COLMAP camera model to estimate"}
    )
    single_camera: bool = dataclasses.field(default=True, metadata={"help": "one camera shared by all images"})
    mapper: Literal["incremental", "global"] = dataclasses.field(
        default="incremental", metadata={"help": "incremental SfM or global SfM (GLOMAP)"}
    )
    max_num_features: int = dataclasses.field(default=8192, metadata={"help": "SIFT features per image"})
    min_model_size: int = dataclasses.field(default=3, metadata={"help": "fewest registered images of a kept model"})
    init_min_num_inliers: int = dataclasses.field(
        default=100, metadata={"help": "incremental: inliers needed by the initial pair"}
    )
    abs_pose_min_num_inliers: int = dataclasses.field(
        default=30, metadata={"help": "incremental: inliers needed to register a further image"}
    )
    seed: int = dataclasses.field(default=0, metadata={"help": "random seed of COLMAP's RANSAC and mappers"})
    num_threads: int = dataclasses.field(default=1, metadata={"help": "threads (1: deterministic; -1: all cores)"})

    def validate(self) -> None:
        if self.max_image_size != -1 and self.max_image_size < 16:
            raise ConfigError(f"ColmapReferenceConfig.max_image_size must be -1 or >= 16, got {self.max_image_size}")
        if self.max_num_features < 1 or self.min_model_size < 2:
            raise ConfigError("ColmapReferenceConfig: max_num_features must be >= 1 and min_model_size >= 2")
        if self.init_min_num_inliers < 1 or self.abs_pose_min_num_inliers < 1:
            raise ConfigError("ColmapReferenceConfig: inlier minimums must be >= 1")
        if self.num_threads == 0 or self.num_threads < -1:
            raise ConfigError(f"ColmapReferenceConfig.num_threads must be -1 or >= 1, got {self.num_threads}")


def _image_names(paths: list[Path], scene: str) -> tuple[Path, list[str]]:
    """A common image root and each image's path relative to it (COLMAP's image names)."""
    root = Path(os.path.commonpath([str(p.parent) for p in paths]))
    rel = [p.relative_to(root).as_posix() for p in paths]
    if len(set(rel)) != len(rel):
        raise BadInputError("two views share one image file", scene=scene, fix="give every view its own image")
    return root, rel


def _reconstruct(
    config: ColmapReferenceConfig, image_root: Path, names: list[str], work: Path, *, scene: str | None = None
) -> tuple[dict[int, pycolmap.Reconstruction], dict[str, float], int]:
    """Run extraction, matching and mapping in ``work``; returns the models, timings and verified pairs.

    Progress (:mod:`selfgeom.progress`, task ``colmap_reference``): one step each for extraction
    and matching, then one per image the incremental mapper registers (global mapping: at the end).
    """
    total = len(names) + 2

    def step(done: int, info: str) -> None:
        progress.report("colmap_reference", min(done, total), total, scene=scene, info=info)

    db = work / "database.db"
    step(0, "extracting SIFT features")
    pycolmap.set_random_seed(config.seed)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.num_threads = config.num_threads
    extraction.sift.max_num_features = config.max_num_features
    t0 = time.monotonic()
    pycolmap.extract_features(
        db, image_root, image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE if config.single_camera else pycolmap.CameraMode.PER_IMAGE,
        reader_options=pycolmap.ImageReaderOptions(camera_model=config.camera_model),
        extraction_options=extraction, device=pycolmap.Device.cpu,
    )  # fmt: skip
    t1 = time.monotonic()
    step(1, "matching all pairs")
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    t2 = time.monotonic()
    with pycolmap.Database.open(db) as database:
        verified = int(database.num_verified_image_pairs())
    out = work / "models"
    out.mkdir()
    if config.mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.mapper.init_min_num_inliers = config.init_min_num_inliers
        options.mapper.abs_pose_min_num_inliers = config.abs_pose_min_num_inliers
        options.mapper.random_seed = config.seed
        options.triangulation.random_seed = config.seed
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.mapper.random_seed = config.seed
    options.min_model_size = config.min_model_size
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    step(2, f"{config.mapper} mapping")
    if config.mapper == "incremental":
        registered = [0]

        def next_image() -> None:
            registered[0] += 1
            step(2 + registered[0], f"incremental mapping: {registered[0]} images registered")

        models = pycolmap.incremental_mapping(db, image_root, out, options=options, next_image_callback=next_image)
    else:
        models = pycolmap.global_mapping(db, image_root, out, options=options)
    step(total, "mapped")
    timings = {"extract_s": t1 - t0, "match_s": t2 - t1, "map_s": time.monotonic() - t2}
    return dict(models), timings, verified


def run_colmap_reference(config: ColmapReferenceConfig, layout: RunLayout, scene: str) -> StageResult:
    """Reconstruct the ingested ``scene`` with COLMAP and store the largest model."""
    manifest = read_manifest(layout, scene)
    key = make_stage_key("colmap_reference", CODE_VERSION, config, upstream_keys=SPEC.upstream_keys(layout, scene))

    def write(out: Path) -> dict[str, float]:
        paths = [manifest.resolve(v.image_path) for v in manifest.views]
        image_root, names = _image_names(paths, scene)
        view_of = dict(zip(names, manifest.view_names, strict=True))
        with tempfile.TemporaryDirectory(prefix="selfgeom-colmap-") as tmp, quiet_colmap():
            models, timings, verified = _reconstruct(config, image_root, names, Path(tmp), scene=scene)
        if not models:
            raise ReferenceReconstructionError(
                f"COLMAP ({config.mapper} mapping) reconstructed no model of {len(names)} images "
                f"({verified} verified image pairs)",
                scene=scene,
                fix="check image overlap and texture; try the 'small-images' preset or a larger max_image_size",
            )
        best_id = max(sorted(models), key=lambda k: (models[k].num_reg_images(), models[k].num_points3D()))
        rec = models[best_id]
        for image in rec.images.values():
            image.name = view_of[image.name]
        registered = {im.name for im in rec.images.values() if im.has_pose}
        model_dir = layout.colmap_reference_dir(scene, within=out)
        model_dir.mkdir(parents=True)
        rec.write_binary(str(model_dir))
        info = {
            "scene": scene,
            "mapper": config.mapper,
            "num_views": len(names),
            "num_registered": len(registered),
            "registration_ratio": len(registered) / len(names),
            "registered": [v for v in manifest.view_names if v in registered],
            "unregistered": [v for v in manifest.view_names if v not in registered],
            "num_points": rec.num_points3D(),
            "mean_reproj_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None,
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else None,
            "num_models": len(models),
            "model_sizes": sorted((m.num_reg_images() for m in models.values()), reverse=True),
            "num_verified_pairs": verified,
            "cameras": [
                {
                    "camera_id": int(c.camera_id),
                    "model": c.model.name,
                    "width": int(c.width),
                    "height": int(c.height),
                    "params": [float(x) for x in c.params],
                }
                for c in sorted(rec.cameras.values(), key=lambda c: c.camera_id)
            ],
            "timings": timings,
        }
        text = json.dumps(info, indent=1, sort_keys=True, allow_nan=False)
        atomic_write_bytes(layout.colmap_reference_info(scene, within=out), text.encode("utf-8"))
        logger.info(
            "scene %s: COLMAP registered %d of %d views, %d points (%.3f px)",
            scene, len(registered), len(names), rec.num_points3D(), info["mean_reproj_px"] or float("nan"),
        )  # fmt: skip
        return timings

    return run_stage(layout, scene, "colmap_reference", key, write)


SPEC = StageSpec(
    "colmap_reference", "colmap_reference", run_colmap_reference, ColmapReferenceConfig, ("ingest",), long=True,
    outputs=("reference.json", "sparse"),
)  # fmt: skip
