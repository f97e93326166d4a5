"""Ingest stage: validate a scene's images and GT files and freeze its manifest in the run.

Output: ``<scene>/ingest/manifest.json`` with an absolute ``root``. The key covers the config, the
manifest's content and the content digest (path, size, sha256) of every image and GT file, so an
edited input or manifest re-ingests and everything downstream recomputes, while a file copied
back unchanged (a new mtime) keeps every key.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Literal

from selfgeom.datasets.images import image_size, validate_image
from selfgeom.errors import BadInputError, ConfigError
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.spec import StageSpec
from selfgeom.pipeline.store import StageResult, make_stage_key, run_stage
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest

logger = logging.getLogger(__name__)

__all__ = ["CODE_VERSION", "SPEC", "IngestConfig", "ingest"]

CODE_VERSION = "ingest-1"


@dataclasses.dataclass(frozen=True, kw_only=True)
class IngestConfig(StageConfig):
    check_images: Literal["decode", "header"] = dataclasses.field(
        default="decode", metadata={"help": "decode every image fully, or read only its header"}
    )
    min_views: int = dataclasses.field(default=2, metadata={"help": "fewest usable views a scene may have"})

    def validate(self) -> None:
        if self.min_views < 2:
            raise ConfigError("IngestConfig.min_views must be >= 2 (multi-view methods need two views)")


def _input_files(manifest: SceneManifest) -> list[Path]:
    files = [manifest.resolve(v.image_path) for v in manifest.views]
    for v in manifest.views:
        if v.gt is not None:
            files += [manifest.resolve(p) for p in (v.gt.depth_path, v.gt.mask_path) if p is not None]
    if manifest.gt is not None and manifest.gt.geometry_path is not None:
        files.append(manifest.resolve(manifest.gt.geometry_path))
    missing = [p for p in files if not p.exists()]
    if missing:
        raise BadInputError(
            f"{len(missing)} input files are missing (first: {missing[0]})", scene=manifest.scene_id,
            path=missing[0], fix="restore the files or reload the scene from its dataset",
        )
    return files


def ingest(config: IngestConfig, layout: RunLayout, manifest: SceneManifest) -> StageResult:
    """Validate ``manifest`` (images decode, sizes match, enough views) and store it in the run."""
    sid = manifest.scene_id
    if len(manifest.views) < config.min_views:
        raise BadInputError(
            f"scene has {len(manifest.views)} views, fewer than {config.min_views}", scene=sid,
            fix="add views or lower min_views",
        )
    files = _input_files(manifest)
    key = make_stage_key(
        "ingest", CODE_VERSION, {"ingest": config.to_dict(), "manifest": manifest.to_dict()}, raw_inputs=files
    )

    def write(out: Path) -> dict[str, float]:
        check = validate_image if config.check_images == "decode" else image_size
        for v in manifest.views:
            path = manifest.resolve(v.image_path)
            w, h = check(path, scene=sid)
            if (w, h) != (v.width, v.height):
                raise BadInputError(
                    f"image is {w}x{h} but the manifest says {v.width}x{v.height}", scene=sid, path=path,
                    fix="reload the scene so the manifest matches the files",
                )
        frozen = dataclasses.replace(manifest, root=str(Path(manifest.root).resolve()))
        frozen.save(layout.manifest(sid, within=out))
        return {}

    return run_stage(layout, sid, "ingest", key, write)


SPEC = StageSpec("ingest", "ingest", ingest, IngestConfig, takes_manifest=True, outputs=("manifest.json",))
