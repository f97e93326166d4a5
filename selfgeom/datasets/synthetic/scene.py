"""Generate a synthetic scene, write it to disk as a scene manifest, cache it by config.

Disk layout of a scene directory (all paths in ``manifest.json`` are relative to it; the stored
``root`` is ``"."`` and :func:`read_scene_manifest` rebinds it to the directory)::

    manifest.json          SceneManifest (dataset "synthetic", eval_preset "synthetic" or "synthetic-outdoor")
    images/view_000.png    RGB uint8
    depth/view_000.npy     z-depth float32 metres, 0 = invalid (sky), depth_scale 1
    masks/view_000.png     uint8, 1 = invalid depth, 0 = valid (mask_rule "valid_if_ne_1")
    ids/view_000.png       uint16 primitive index + 1, 0 = no surface
    normals/view_000.npy   float32 (H, W, 3) world-frame normals (only with write_normals)
    gt_points.ply          GT point cloud (float32 x y z nx ny nz, binary PLY)

Determinism: all draws come from ``numpy.random.SeedSequence(config.seed)`` children (layout,
image noise) and a seeded ``torch.Generator`` (GT point sampling); rendering uses no random
numbers and no BLAS, so the same config gives the same pixels and depth bytes on every run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from selfgeom.datasets.synthetic.config import GENERATOR_VERSION, SyntheticSceneConfig
from selfgeom.datasets.synthetic.layout import build_layout
from selfgeom.datasets.synthetic.ply import write_ply_points
from selfgeom.datasets.synthetic.primitives import SurfaceSamples, cast_rays, sample_surface
from selfgeom.datasets.synthetic.render import RenderedView, SceneGeometry, one_intra_op_thread, render_view
from selfgeom.errors import ArtifactError, SchemaError
from selfgeom.geometry.camera import camera_centers, intrinsics_from_params, project_points, transform_points
from selfgeom.schemas.config import config_hash
from selfgeom.schemas.manifest import SceneGT, SceneManifest, ViewGT, ViewRecord, sanitize_scene_id

logger = logging.getLogger(__name__)

__all__ = [
    "SAMPLE_PRESET",
    "SyntheticScene",
    "generate_sample",
    "generate_scene",
    "intrinsics",
    "load_or_generate",
    "read_scene_manifest",
    "write_scene",
]

SAMPLE_PRESET = "demo"
"""The preset shipped in ``data/sample_scene``."""

_MANIFEST = "manifest.json"
_EVAL_PRESET = {"indoor": "synthetic", "outdoor": "synthetic-outdoor"}
"""Reconstruction-metric constants per scene kind (see :mod:`selfgeom.eval.presets`)."""
_VISIBILITY_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class SyntheticScene:
    """A generated scene in memory."""

    config: SyntheticSceneConfig
    geometry: SceneGeometry
    K: torch.Tensor
    """``(3, 3)`` float64, shared by all views."""
    cam_from_world: torch.Tensor
    """``(V, 4, 4)`` float64."""
    views: tuple[RenderedView, ...]
    gt_points: SurfaceSamples
    """GT point cloud (world frame) after the ``gt_coverage`` filter."""

    @property
    def scene_id(self) -> str:
        c = self.config
        return sanitize_scene_id(f"synthetic-{c.kind}-{c.trajectory}-s{c.seed}-{c.key()[:8]}")

    def view_name(self, index: int) -> str:
        return f"view_{index:03d}"


def intrinsics(config: SyntheticSceneConfig) -> torch.Tensor:
    """``K`` ``(3, 3)`` float64: ``fx = fy = W / (2 tan(fov/2))``, principal point at the image centre
    (``((W - 1) / 2, (H - 1) / 2)`` in centre-origin pixels)."""
    f = torch.tensor(config.focal_px, dtype=torch.float64)
    cx = torch.tensor((config.width - 1) / 2.0, dtype=torch.float64)
    cy = torch.tensor((config.height - 1) / 2.0, dtype=torch.float64)
    return intrinsics_from_params(f, f, cx, cy)


def _observed(
    geometry: SceneGeometry, samples: SurfaceSamples, K: torch.Tensor, cam_from_world: torch.Tensor, hw: tuple[int, int]
) -> torch.Tensor:
    """``(M,)`` bool: the sample is inside some view's image and nothing lies in front of it."""
    h, w = hw
    seen = torch.zeros(samples.points_world.shape[0], dtype=torch.bool)
    centres = camera_centers(cam_from_world)
    for v in range(cam_from_world.shape[0]):
        todo = torch.nonzero(~seen).flatten()
        if todo.numel() == 0:
            break
        p = samples.points_world[todo]
        uv, z = project_points(transform_points(cam_from_world[v], p), K)
        inside = (z > 1e-6) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
        todo, p, z = todo[inside], p[inside], z[inside]
        if todo.numel() == 0:
            continue
        directions = (p - centres[v]) / z[:, None]  # camera-frame z component 1: t is z-depth
        hits = cast_rays(geometry.primitives, centres[v][None], directions)
        seen[todo] = hits.t >= z * (1.0 - _VISIBILITY_TOL)
    return seen


def generate_scene(config: SyntheticSceneConfig) -> SyntheticScene:
    """Lay out, render and sample the GT of a scene; a pure function of ``config``.

    Runs with one torch intra-op thread (see :mod:`.render`).
    """
    with one_intra_op_thread():
        return _generate(config)


def _generate(config: SyntheticSceneConfig) -> SyntheticScene:
    layout_ss, noise_ss, points_ss = np.random.SeedSequence(config.seed).spawn(3)
    layout = build_layout(config, np.random.default_rng(layout_ss))
    K = intrinsics(config)
    noise_rng = np.random.default_rng(noise_ss)
    views = tuple(
        render_view(
            layout.geometry, K, T, config.height, config.width, noise_sigma=config.noise_sigma, noise_rng=noise_rng
        )
        for T in layout.cam_from_world
    )
    gen = torch.Generator().manual_seed(int(points_ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))
    samples = sample_surface(layout.geometry.primitives, config.gt_points, gen)
    if config.gt_coverage == "observed":
        keep = _observed(layout.geometry, samples, K, layout.cam_from_world, (config.height, config.width))
        samples = SurfaceSamples(samples.points_world[keep], samples.normals_world[keep], samples.prim_id[keep])
    logger.info(
        "synthetic %s scene: %d views %dx%d, %d primitives, %d GT points",
        config.kind,
        config.n_views,
        config.width,
        config.height,
        layout.geometry.primitives.count,
        samples.points_world.shape[0],
    )
    return SyntheticScene(
        config=config,
        geometry=layout.geometry,
        K=K,
        cam_from_world=layout.cam_from_world,
        views=views,
        gt_points=samples,
    )


def _matrix(t: torch.Tensor) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(x) for x in row) for row in t.tolist())


def _prepare_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and any(out_dir.iterdir()):
        manifest = out_dir / _MANIFEST
        is_ours = False
        if manifest.is_file():
            try:
                is_ours = json.loads(manifest.read_text(encoding="utf-8")).get("dataset") == "synthetic"
            except (OSError, json.JSONDecodeError):
                is_ours = False
        if not (overwrite and is_ours):
            raise ArtifactError(
                f"{out_dir} is not empty"
                + ("" if is_ours else " and is not a synthetic scene directory")
                + "; choose an empty directory"
                + (" or pass overwrite=True" if is_ours else "")
            )
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)


def write_scene(scene: SyntheticScene, out_dir: str | Path, *, overwrite: bool = False) -> SceneManifest:
    """Write a scene (layout in the module docstring); ``manifest.json`` is written last.

    Args:
        scene: from :func:`generate_scene`.
        out_dir: an empty or missing directory (or, with ``overwrite``, an older synthetic scene).

    Returns:
        The manifest with ``root`` set to ``out_dir`` (absolute).
    """
    out = Path(out_dir)
    _prepare_dir(out, overwrite)
    c = scene.config
    subdirs = ["images", "depth", "masks", "ids"] + (["normals"] if c.write_normals else [])
    for sub in subdirs:
        (out / sub).mkdir()
    records = []
    for k, view in enumerate(scene.views):
        name = scene.view_name(k)
        Image.fromarray(view.rgb.numpy()).save(out / "images" / f"{name}.png", compress_level=9)
        np.save(out / "depth" / f"{name}.npy", view.depth_m.numpy())
        Image.fromarray((~view.valid).numpy().astype(np.uint8)).save(out / "masks" / f"{name}.png", compress_level=9)
        ids = (view.prim_id.numpy().astype(np.int64) + 1).astype(np.uint16)
        Image.fromarray(ids).save(out / "ids" / f"{name}.png", compress_level=9)
        if c.write_normals:
            np.save(out / "normals" / f"{name}.npy", view.normal_world.numpy())
        gt = ViewGT(
            K=_matrix(scene.K),
            cam_from_world=_matrix(scene.cam_from_world[k]),
            depth_path=f"depth/{name}.npy",
            depth_format="npy",
            depth_scale=1.0,
            depth_invalid_value=0.0,
            mask_path=f"masks/{name}.png",
            mask_rule="valid_if_ne_1",
        )
        records.append(ViewRecord(name=name, image_path=f"images/{name}.png", width=c.width, height=c.height, gt=gt))
    write_ply_points(out / "gt_points.ply", scene.gt_points.points_world.numpy(), scene.gt_points.normals_world.numpy())
    prims = scene.geometry.primitives.specs
    provenance = {
        "generator": "selfgeom.datasets.synthetic",
        "generator_version": GENERATOR_VERSION,
        "config": c.to_dict(),
        "config_key": c.key(),
        "seed": c.seed,
        "world_frame": "metres, z up, floor/ground at z=0",
        "depth": "z-depth float32 metres; 0 = no surface (outdoor sky); valid = depth > 0",
        "gt_points": {
            "count": int(scene.gt_points.points_world.shape[0]),
            "samples": c.gt_points,
            "coverage": c.gt_coverage,
            "sampling": "uniform by area, seeded",
        },
        "ids": "ids/*.png uint16: primitive index + 1, 0 = no surface; primitives[k] describes index k",
        "primitives": [{"kind": p.kind, "object_id": p.object_id} for p in prims],
        "normals": "normals/*.npy float32 world frame" if c.write_normals else None,
    }
    manifest = SceneManifest(
        scene_id=scene.scene_id,
        root=".",
        views=tuple(records),
        gt=SceneGT(geometry_path="gt_points.ply", geometry_kind="points", eval_preset=_EVAL_PRESET[c.kind]),
        dataset="synthetic",
        provenance=provenance,
    )
    manifest.save(out / _MANIFEST)
    return dataclasses.replace(manifest, root=str(out.resolve()))


def read_scene_manifest(scene_dir: str | Path) -> SceneManifest:
    """Load ``scene_dir/manifest.json`` with ``root`` bound to ``scene_dir`` (absolute)."""
    d = Path(scene_dir)
    manifest = SceneManifest.load(d / _MANIFEST)
    return dataclasses.replace(manifest, root=str(d.resolve()))


def _cache_name(config: SyntheticSceneConfig) -> str:
    key = config_hash({"config_key": config.key(), "generator_version": GENERATOR_VERSION})
    return f"{config.kind}-{config.trajectory}-{key[:16]}"


def load_or_generate(config: SyntheticSceneConfig, cache_dir: str | Path) -> SceneManifest:
    """The scene of ``config`` from ``cache_dir``, generated there first if missing.

    The directory name hashes the config and :data:`GENERATOR_VERSION`; generation writes to a
    temporary sibling that is renamed into place, so readers never see a partial scene and
    concurrent generators of the same config both end with one complete copy.

    Raises:
        ArtifactError: the cached directory exists but is incomplete or holds another config.
    """
    cache = Path(cache_dir)
    final = cache / _cache_name(config)
    if not final.exists():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cache / f".tmp-{final.name}-{uuid.uuid4().hex}"
        try:
            write_scene(generate_scene(config), tmp)
            try:
                os.rename(tmp, final)
            except OSError:
                if not (final / _MANIFEST).is_file():
                    raise
                logger.info("another process cached %s first; using its copy", final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp)
    return _validated(final, config)


def _validated(final: Path, config: SyntheticSceneConfig) -> SceneManifest:
    fix = f"delete {final} to regenerate it"
    try:
        manifest = read_scene_manifest(final)
    except (SchemaError, OSError, ValueError) as exc:
        raise ArtifactError(f"cached synthetic scene {final} is unreadable: {exc}; {fix}") from exc
    prov = manifest.provenance
    if prov.get("config_key") != config.key() or prov.get("generator_version") != GENERATOR_VERSION:
        raise ArtifactError(f"cached synthetic scene {final} was made from another config or generator; {fix}")
    paths = [v.image_path for v in manifest.views] + [
        v.gt.depth_path for v in manifest.views if v.gt and v.gt.depth_path
    ]
    missing = [p for p in paths if not manifest.resolve(p).is_file()]
    if missing:
        raise ArtifactError(f"cached synthetic scene {final} lacks {missing[:3]}; {fix}")
    return manifest


def generate_sample(out_dir: str | Path) -> SceneManifest:
    """(Re)generate the shipped sample scene (preset :data:`SAMPLE_PRESET`) into ``out_dir``."""
    return write_scene(generate_scene(SyntheticSceneConfig.preset(SAMPLE_PRESET)), out_dir, overwrite=True)
