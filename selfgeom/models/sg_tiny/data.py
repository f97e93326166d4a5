"""sg-tiny training and held-out data: a cached pool of synthetic scenes and clip batches from it.

Seed ranges (the only place they are defined): training scenes use generator seeds
``TRAIN_SEEDS = [0, 10_000)``, held-out scenes ``HELDOUT_SEEDS = [100_000, 110_000)``, split into
``VAL_SEEDS`` (checkpoint selection during training) and ``TEST_SEEDS`` (the model card's
held-out metrics, never looked at during training); no held-out layout is seen in training. Each seed fixes a whole
:class:`~selfgeom.datasets.synthetic.SyntheticSceneConfig` through :func:`scene_config` (kind,
trajectory, field of view, clutter, noise), so a seed list describes a data set exactly.

Scenes are rendered once at the model's input size (no resampling) and cached as one safetensors
file per scene (uint8 images, float32 depth, float64 poses and ``K``).

Clip targets are in the model's output convention (see :mod:`selfgeom.models.sg_tiny.model`):
world frame = the clip's first view, lengths divided by the median valid depth of that view.
Pixel convention: centre-origin (the centre of the top-left pixel is ``(0, 0)``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import uuid
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from selfgeom.datasets.synthetic import GENERATOR_VERSION, SyntheticSceneConfig, generate_scene
from selfgeom.errors import ArtifactError, ConfigError
from selfgeom.geometry.camera import invert_pose
from selfgeom.geometry.epipolar import reproject_pixels
from selfgeom.models.sg_tiny.model import cell_grid

logger = logging.getLogger(__name__)

__all__ = [
    "FOV_RANGE_DEG",
    "HELDOUT_SEEDS",
    "TEST_SEEDS",
    "TRAIN_SEEDS",
    "VAL_SEEDS",
    "Clip",
    "PoolScene",
    "clip_indices",
    "load_pool",
    "load_pool_scene",
    "make_batch",
    "make_clip",
    "pair_cell_labels",
    "scene_config",
]

TRAIN_SEEDS = range(10_000)
HELDOUT_SEEDS = range(100_000, 110_000)
VAL_SEEDS = range(100_000, 100_016)
TEST_SEEDS = range(100_016, 110_000)
FOV_RANGE_DEG = (30.0, 80.0)
"""Horizontal field of view of the generated scenes (uniform); the focal head's training range."""

_CONFIG_STREAM = 0x5347_5459  # "SGTY": separates these draws from the generator's own use of the seed


def scene_config(seed: int, *, width: int, height: int, n_views: int) -> SyntheticSceneConfig:
    """The synthetic scene of ``seed``: indoor (60 %) or outdoor, walk or orbit, varied FoV and clutter.

    ``look_around`` trajectories are left out: their baseline is a few centimetres, so the
    translation direction the DA3 pose AUC scores is undefined.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, _CONFIG_STREAM]))
    kind = "indoor" if rng.uniform() < 0.6 else "outdoor"
    trajectory = "walk" if rng.uniform() < 0.5 else "orbit"
    return SyntheticSceneConfig(
        kind=kind,
        trajectory=trajectory,
        n_views=n_views,
        width=width,
        height=height,
        fov_deg=round(float(rng.uniform(*FOV_RANGE_DEG)), 3),
        seed=seed,
        n_objects=int(rng.integers(6, 17)),
        noise_sigma=round(float(rng.uniform(0.0, 3.0)), 3),
        texture_scale=round(float(rng.uniform(0.6, 1.6)), 3),
        gt_points=0,
    )


@dataclasses.dataclass(frozen=True)
class PoolScene:
    """One rendered scene: ``V`` views of ``H x W``."""

    seed: int
    images: torch.Tensor
    """``(V, H, W, 3)`` uint8 RGB."""
    depth_m: torch.Tensor
    """``(V, H, W)`` float32 z-depth, 0 = invalid (sky)."""
    cam_from_world: torch.Tensor
    """``(V, 4, 4)`` float64."""
    K: torch.Tensor
    """``(3, 3)`` float64, shared by the views."""


def _cache_path(pool_dir: Path, config: SyntheticSceneConfig) -> Path:
    return pool_dir / f"scene-{config.seed:06d}-g{GENERATOR_VERSION}-{config.key()[:16]}.safetensors"


def load_pool_scene(seed: int, pool_dir: str | Path, *, width: int, height: int, n_views: int) -> PoolScene:
    """The scene of ``seed`` from ``pool_dir``, rendered and cached there first if missing."""
    config = scene_config(seed, width=width, height=height, n_views=n_views)
    path = _cache_path(Path(pool_dir), config)
    if not path.is_file():
        scene = generate_scene(config)
        tensors = {
            "images": torch.stack([v.rgb for v in scene.views]).contiguous(),
            "depth_m": torch.stack([v.depth_m for v in scene.views]).contiguous(),
            "cam_from_world": scene.cam_from_world.contiguous(),
            "K": scene.K.contiguous(),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".tmp-{uuid.uuid4().hex}-{path.name}")
        save_file(tensors, str(tmp), metadata={"config": config.to_json()})
        os.replace(tmp, path)
    try:
        t = load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for truncated files
        raise ArtifactError(f"cached sg-tiny pool scene {path} is unreadable ({exc}); delete it to regenerate") from exc
    expected = {
        "images": (n_views, height, width, 3),
        "depth_m": (n_views, height, width),
        "cam_from_world": (n_views, 4, 4),
        "K": (3, 3),
    }
    for name, shape in expected.items():
        if name not in t or tuple(t[name].shape) != shape:
            raise ArtifactError(f"cached sg-tiny pool scene {path} has a bad {name!r}; delete it to regenerate")
    return PoolScene(seed=seed, images=t["images"], depth_m=t["depth_m"], cam_from_world=t["cam_from_world"], K=t["K"])


def load_pool(
    seeds: range | list[int], pool_dir: str | Path, *, width: int, height: int, n_views: int
) -> list[PoolScene]:
    """:func:`load_pool_scene` for every seed, in order (logs progress every 20 scenes)."""
    out = []
    for k, seed in enumerate(seeds):
        out.append(load_pool_scene(seed, pool_dir, width=width, height=height, n_views=n_views))
        if (k + 1) % 20 == 0:
            logger.info("sg-tiny pool: %d / %d scenes ready", k + 1, len(seeds))
    return out


@dataclasses.dataclass(frozen=True)
class Clip:
    """``B`` clips of ``N`` views in the model convention (world = view 0, unit median depth of view 0)."""

    images: torch.Tensor
    """``(B, N, 3, H, W)`` float32 RGB in [0, 1]."""
    depth: torch.Tensor
    """``(B, N, H, W)`` float32 normalised z-depth, 0 where invalid."""
    valid: torch.Tensor
    """``(B, N, H, W)`` bool."""
    cam_from_world: torch.Tensor
    """``(B, N, 4, 4)`` float32, view 0 identity, translations normalised."""
    focal_over_width: torch.Tensor
    """``(B, N)`` float32 ``fx / W``."""
    match_cell: torch.Tensor
    """``(B, N, N, P)`` int64 GT correspondences on the model's ``patch_size / 2`` cell grid
    (:func:`pair_cell_labels`; -1 where there is none)."""
    match_uv: torch.Tensor
    """``(B, N, N, P, 2)`` float32 exact GT matched pixels."""


def clip_indices(n_scene_views: int, n_views: int, stride: int, start: int) -> torch.Tensor:
    """``(n_views,)`` int64 view indices ``start, start + stride, ...`` of a trajectory."""
    last = start + (n_views - 1) * stride
    if n_views < 2 or stride < 1 or start < 0 or last >= n_scene_views:
        raise ConfigError(f"clip of {n_views} views, stride {stride} from {start} does not fit {n_scene_views} views")
    return start + stride * torch.arange(n_views)


def pair_cell_labels(
    depth: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, cell: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """GT correspondences between every ordered pair of views on a grid of ``cell``-pixel cells.

    Each cell stands for its representative pixel (:func:`~.model.cell_grid`).

    Args:
        depth: ``(N, H, W)`` z-depth (0 = invalid), any unit consistent with ``cam_from_world``.
        K: ``(3, 3)``; cam_from_world: ``(N, 4, 4)``.
        cell: the cell size in pixels (``H`` and ``W`` divisible by it).

    Returns:
        ``labels (N, N, P)`` int64, ``[i, j, p]`` the cell of view ``j`` that sees cell ``p`` of
        view ``i``'s surface point, -1 when it is invalid, outside view ``j``, occluded there or
        ``i = j``; ``uv (N, N, P, 2)`` float32 its exact pixel in view ``j`` (centre-origin).
    """
    n, h, w = depth.shape
    gh, gw = h // cell, w // cell
    _, cell_uv = cell_grid(gh, gw, cell, dtype=torch.int64, device=depth.device)
    uu, vv = cell_uv.unbind(-1)
    p = vv.numel()
    uv = cell_uv.to(torch.float64).expand(n, n, p, 2)
    z = depth[:, vv, uu].to(torch.float64)[:, None].expand(n, n, p)
    T = cam_from_world.to(torch.float64)
    K64 = K.to(torch.float64).expand(n, n, 3, 3)
    uv_j, z_j = reproject_pixels(uv, z, K64, T[:, None].expand(n, n, 4, 4), K64, T[None].expand(n, n, 4, 4))
    col, row = torch.floor(uv_j[..., 0] + 0.5).long(), torch.floor(uv_j[..., 1] + 0.5).long()
    inside = (z > 0) & (z_j > 1e-6) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    d_j = depth[torch.arange(n)[None, :, None], row.clamp(0, h - 1), col.clamp(0, w - 1)].to(torch.float64)
    visible = inside & (d_j > 0) & (z_j <= 1.03 * d_j) & ~torch.eye(n, dtype=torch.bool)[..., None]
    label = torch.div(row, cell, rounding_mode="floor") * gw + torch.div(col, cell, rounding_mode="floor")
    return torch.where(visible, label, torch.full_like(label, -1)), uv_j.to(torch.float32)


def make_clip(scene: PoolScene, indices: torch.Tensor, patch_size: int) -> Clip:
    """The clip of ``scene`` views ``indices`` (``(N,)``; the first one is the reference), ``B = 1``."""
    images = scene.images[indices].permute(0, 3, 1, 2).to(torch.float32) / 255.0
    depth = scene.depth_m[indices]
    valid = depth > 0
    ref_depth = depth[0][valid[0]]
    if ref_depth.numel() == 0:
        raise ArtifactError(f"sg-tiny pool scene {scene.seed}: reference view {int(indices[0])} has no valid depth")
    scale = float(ref_depth.median())
    T = scene.cam_from_world[indices]
    rel = T @ invert_pose(T[0])
    rel[:, :3, 3] /= scale
    fx_over_w = float(scene.K[0, 0]) / scene.images.shape[2]
    depth = depth / scale  # the same unit as the normalised translations (the labels need both)
    labels, uv = pair_cell_labels(depth, scene.K, rel, patch_size // 2)
    return Clip(
        images=images[None],
        depth=depth[None],
        valid=valid[None],
        cam_from_world=rel.to(torch.float32)[None],
        focal_over_width=torch.full((1, len(indices)), fx_over_w, dtype=torch.float32),
        match_cell=labels[None],
        match_uv=uv[None],
    )


def _stack(clips: list[Clip]) -> Clip:
    return Clip(**{f.name: torch.cat([getattr(c, f.name) for c in clips]) for f in dataclasses.fields(Clip)})


def make_batch(
    pool: list[PoolScene],
    gen: torch.Generator,
    *,
    batch_size: int,
    n_views: int,
    max_stride: int,
    photometric: float,
    patch_size: int,
) -> Clip:
    """A random training batch: for each item a scene, a stride in ``[1, max_stride]``, a window
    start, a random order of the window's views (the first is the reference), and a per-view
    gain / offset jitter of relative size ``photometric`` (0 disables it). All draws use ``gen``.
    """
    clips = []
    for _ in range(batch_size):
        scene = pool[int(torch.randint(len(pool), (1,), generator=gen))]
        n_scene = scene.images.shape[0]
        stride_max = max(1, min(max_stride, (n_scene - 1) // (n_views - 1)))
        stride = int(torch.randint(1, stride_max + 1, (1,), generator=gen))
        start = int(torch.randint(n_scene - (n_views - 1) * stride, (1,), generator=gen))
        window = clip_indices(n_scene, n_views, stride, start)
        order = window[torch.randperm(n_views, generator=gen)]
        clip = make_clip(scene, order, patch_size)
        if photometric > 0:
            gain = 1.0 + photometric * (2 * torch.rand((1, n_views, 1, 1, 1), generator=gen) - 1)
            offset = 0.5 * photometric * (2 * torch.rand((1, n_views, 1, 1, 1), generator=gen) - 1)
            clip = dataclasses.replace(clip, images=(clip.images * gain + offset).clamp(0.0, 1.0))
        clips.append(clip)
    return _stack(clips)
