"""Train sg-tiny on synthetic clips; deterministic, resumable, and finished by a model card.

``train_tiny(TrainTinyConfig.preset("full"))`` is what ``selfgeom train-tiny --preset full`` runs.

Determinism: one thread (``threads``), the network initialised under ``torch.manual_seed(seed)``,
every batch drawn from one ``torch.Generator`` seeded with ``seed``; the training pool grows on a
fixed schedule (``pool_initial`` scenes, then one more every ``pool_growth_every`` steps), so the
data of step ``s`` depends on ``s`` only, never on how fast a background process rendered it.

Resume: ``run_dir/checkpoint.safetensors`` holds the weights, the AdamW moments and step counts,
the data generator and torch RNG states, and (in its metadata) the config, the loss history and
the best validation result. A run restarted with the same trajectory-defining config continues
bit for bit; another config in the same ``run_dir`` is refused. Only safetensors is used.

Losses (``B`` clips of ``N`` views, targets in the model convention of
:mod:`selfgeom.models.sg_tiny.model`):

- depth: on valid pixels, the log-depth residual ``r = log d - log d*``; the scale-invariant part
  ``e = r - mean_clip(r)`` enters VGGT's aleatoric form ``c |e| - alpha log c`` (``c`` the
  predicted confidence), and ``|mean_clip(r)|`` pins the scene scale (view 0 median depth 1);
- pose: over all pairs ``i < j`` of the clip, the geodesic angle between predicted and true
  relative rotations (radians), the L1 error of the relative translation (normalised units) and
  ``1 - cos`` of its direction;
- field of view: ``|log(fx/W) - log(fx*/W)|``;
- correspondence: for every ordered view pair, cross-entropy of each cell's match logits against
  the GT cell (:func:`~selfgeom.models.sg_tiny.data.pair_cell_labels`), and a smooth L1 (in
  cells) of the final (refined) match against the exact GT pixel where it lands within 1.5 cells.

The cameras are solved from depth and matches (:mod:`selfgeom.models.sg_tiny.solver`), so the
pose losses train the depth head and the descriptors through the solver as well.

Validation (checkpoint selection) uses ``VAL_SEEDS``; the model card's held-out numbers use
``TEST_SEEDS`` and the real scenes, evaluated once at the end.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import multiprocessing
import os
import re
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, safe_open, save_file

from selfgeom.errors import ArtifactError, BadInputError, ConfigError
from selfgeom.eval.pose import evaluate_poses, mean_over_scenes
from selfgeom.eval.scene import GroundTruthScene, PredictedScene, evaluate_scene
from selfgeom.geometry.camera import invert_pose
from selfgeom.models.base import resolve_target_modules
from selfgeom.models.loading import file_sha256, read_checkpoint
from selfgeom.models.sg_tiny.adapter import SGTinyAdapter, save_weights
from selfgeom.models.sg_tiny.data import (
    FOV_RANGE_DEG,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    Clip,
    PoolScene,
    clip_indices,
    load_pool,
    load_pool_scene,
    make_batch,
    make_clip,
    scene_config,
)
from selfgeom.models.sg_tiny.model import (
    SGTiny,
    SGTinyConfig,
    SGTinyPrediction,
    apply_camera_correction,
    intrinsics_from_focal,
)
from selfgeom.schemas.config import StageConfig, config_to_args

logger = logging.getLogger(__name__)

__all__ = [
    "CHECKPOINT_FILE",
    "TrainTinyConfig",
    "evaluate_heldout",
    "evaluate_real_scenes",
    "param_groups",
    "sg_tiny_losses",
    "train_tiny",
]

CHECKPOINT_FILE = "checkpoint.safetensors"
BEST_FILE = "best.safetensors"
REAL_SCENES: tuple[tuple[str, str], ...] = (("strecha", "fountain-P11"), ("middlebury", "templeSparseRing"))
"""(loader kind, directory under ``real_data_dir``) of the real scenes the model card reports."""

_NOT_TRAJECTORY = (
    "device",
    "run_dir",
    "out_dir",
    "real_data_dir",
    "stop_at_step",
    "max_wall_minutes",
    "cache_warmer",
    "pool_dir",
)
"""Fields that do not change the training trajectory (a resumed run may change them)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainTinyConfig(StageConfig):
    """Training of sg-tiny. ``full`` made the shipped weights; ``smoke`` is a seconds-long check."""

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "full": {},
        "smoke": {
            "model": SGTinyConfig.PRESETS["micro"],
            "run_dir": "runs/train-tiny-smoke",
            "out_dir": "runs/train-tiny-smoke/export",
            "real_data_dir": "",
            "n_train_scenes": 2,
            "pool_initial": 2,
            "scene_views": 8,
            "n_val_scenes": 1,
            "n_test_scenes": 1,
            "eval_views": 4,
            "steps": 8,
            "warmup_steps": 2,
            "batch_views": 8,
            "n_views_choices": (3, 4),
            "val_every": 4,
            "checkpoint_every": 4,
            "cache_warmer": False,
            "lr": 2e-3,
        },
    }

    model: SGTinyConfig = dataclasses.field(default_factory=SGTinyConfig)
    seed: int = 0
    """Seed of the initialisation, the batch draws and the photometric jitter."""
    init_from: str = ""
    """Warm start: a safetensors file of sg-tiny weights; tensors whose name and shape fit the
    current architecture are loaded, the rest stay freshly initialised (empty: from scratch)."""
    fresh_lr_scale: float = 1.0
    """In a warm start, the parameters not loaded from ``init_from`` (new modules) train at
    ``lr * fresh_lr_scale``, so they catch up with the trained ones."""
    head_feature_clips: int = 0
    """Train only the camera head (``model.camera_head_depth > 0``, warm start from ``init_from``)
    on this many training clips whose frozen network outputs (camera tokens, solved cameras, focal
    logits) are computed once and cached in ``run_dir``; ``steps`` are then steps over batches of
    the cached clips (0: the full forward every step)."""
    train_only: str = ""
    """Anchored regex over parameter names (e.g. ``^camera_head\\.``): only the matching parameters
    train, the rest stay frozen (empty: every parameter trains)."""
    threads: int = 1
    """Torch CPU threads."""
    device: str = "cpu"
    """Where the network trains (``cuda`` on a GPU machine; batches are drawn on the CPU). Results
    are deterministic per device, but CPU and GPU runs differ numerically."""
    run_dir: str = "runs/train-tiny"
    """Checkpoints, best weights and logs (resumable)."""
    pool_dir: str = "runs/sg-tiny-pool"
    """Cache of rendered scenes (shared between runs; keyed by scene config)."""
    out_dir: str = "data/sg_tiny"
    """Where the best weights and the model card are exported when training ends."""
    real_data_dir: str = "../shared/data/real"
    """Real scenes for the model card (skipped when absent; empty string: skip)."""
    n_train_scenes: int = 960
    """Training scenes: generator seeds ``TRAIN_SEEDS[:n_train_scenes]``."""
    pool_initial: int = 64
    """Training scenes in the pool at step 0."""
    pool_growth_every: int = 3
    """One more training scene enters the pool every this many steps."""
    cache_warmer: bool = True
    """Render upcoming pool scenes in a background process (changes speed only, never results)."""
    scene_views: int = 24
    """Views rendered per pool scene (clips are windows of them)."""
    n_val_scenes: int = 16
    """Validation scenes (``VAL_SEEDS``) that choose the best checkpoint."""
    n_test_scenes: int = 32
    """Test scenes (``TEST_SEEDS``) of the model card."""
    eval_views: int = 8
    """Held-out clips: the first ``eval_views`` views of each scene's trajectory, in order."""
    steps: int = 6000
    """Optimiser steps."""
    batch_views: int = 16
    """Views per step; a step with clips of ``N`` views has ``batch_views // N`` clips."""
    n_views_choices: tuple[int, ...] = (3, 4, 6, 8)
    """Views per training clip, drawn uniformly from these each step."""
    max_stride: int = 2
    """Largest stride between consecutive views of a clip (wider baselines)."""
    photometric: float = 0.1
    """Per-view gain / offset jitter of relative size this (0: off)."""
    lr: float = 1e-3
    """Peak AdamW learning rate (linear warm-up, then cosine decay)."""
    weight_decay: float = 0.05
    """AdamW weight decay."""
    warmup_steps: int = 50
    """Steps of the linear learning-rate warm-up."""
    min_lr_ratio: float = 0.05
    """Final learning rate of the cosine decay, as a share of ``lr``."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    w_depth: float = 1.0
    """Weight of the scale-invariant log-depth loss with confidence (aleatoric)."""
    w_scale: float = 0.5
    """Weight of the mean log-depth scale error."""
    w_rot: float = 1.0
    """Weight of the relative-rotation error of the solved cameras."""
    w_trans: float = 0.5
    """Weight of the relative-translation error of the solved cameras."""
    w_dir: float = 1.0
    """Weight of the translation-direction error."""
    w_fov: float = 1.0
    """Weight of the field-of-view error."""
    w_match: float = 0.5
    """Weight of the cell-match cross-entropy against the GT correspondences."""
    w_match_px: float = 1.0
    """Sub-cell match position (smooth L1 in cells) where the soft match lands near the GT."""
    conf_alpha: float = 0.1
    """Weight of ``-log(confidence)`` in the depth loss (keeps the confidence from collapsing)."""
    val_every: int = 250
    """Validation every this many steps (the best validation AUC@30 is exported)."""
    checkpoint_every: int = 250
    """Resumable checkpoint every this many steps."""
    target_val_auc30: float | None = None
    """Stop early (deterministically) once the validation AUC@30 reaches this."""
    stop_at_step: int | None = None
    """Checkpoint and return after this step of this invocation (for chunked runs); no export."""
    max_wall_minutes: float | None = None
    """Checkpoint and return once this much wall time has passed in this invocation; no export."""

    def validate(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ConfigError(f"TrainTinyConfig: {message}")

        need(1 <= self.n_train_scenes <= len(TRAIN_SEEDS), f"n_train_scenes must be in [1, {len(TRAIN_SEEDS)}]")
        need(1 <= self.pool_initial <= self.n_train_scenes, "pool_initial must be in [1, n_train_scenes]")
        need(
            self.pool_growth_every >= 1 and self.steps >= 1 and self.threads >= 1,
            "steps, threads, pool_growth_every >= 1",
        )
        need(1 <= self.n_val_scenes <= len(VAL_SEEDS), f"n_val_scenes must be in [1, {len(VAL_SEEDS)}]")
        need(1 <= self.n_test_scenes <= len(TEST_SEEDS), "n_test_scenes out of range")
        need(bool(self.n_views_choices) and min(self.n_views_choices) >= 2, "n_views_choices must be >= 2")
        need(max(self.n_views_choices) <= self.batch_views, "batch_views must hold at least one clip")
        need(
            max(self.n_views_choices) <= self.scene_views and 2 <= self.eval_views <= self.scene_views,
            "clips must fit in scene_views",
        )
        need(self.max_stride >= 1 and 0 <= self.warmup_steps < self.steps, "max_stride >= 1, warmup_steps < steps")
        need(self.lr > 0 and 0 < self.min_lr_ratio <= 1 and self.grad_clip > 0, "lr, min_lr_ratio, grad_clip")
        need(self.fresh_lr_scale > 0, "fresh_lr_scale must be > 0")
        need(self.val_every >= 1 and self.checkpoint_every >= 1, "val_every and checkpoint_every >= 1")
        need(
            self.head_feature_clips == 0 or (self.model.camera_head_depth > 0 and bool(self.init_from)),
            "head_feature_clips needs model.camera_head_depth > 0 and init_from (the frozen network)",
        )

    def trajectory_key(self) -> str:
        """Canonical JSON of the fields that determine the trained weights."""
        data = {k: v for k, v in self.to_dict().items() if k not in _NOT_TRAJECTORY}
        return json.dumps(data, sort_keys=True, separators=(",", ":"))

    def pool_size(self, step: int) -> int:
        """Training scenes in the pool at ``step`` (0-based)."""
        return min(self.n_train_scenes, self.pool_initial + step // self.pool_growth_every)

    def lr_at(self, step: int) -> float:
        """Linear warm-up, then cosine decay to ``min_lr_ratio * lr``."""
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        progress = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        return self.lr * (self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def _validate_keep_best(
    model: SGTiny, val_clips: Any, meta: dict[str, Any], run_dir: Path, step: int, label: str
) -> dict[str, Any]:
    """Validate, append the entry to ``meta["val"]`` and export the weights when they are the best so far."""
    mean, _ = evaluate_heldout(model, val_clips)
    entry = {"step": step, **{k: mean[k] for k in ("auc03", "auc30", "abs_rel", "focal_rel_err") if k in mean}}
    meta["val"].append(entry)
    logger.info("%s %d validation %s", label, step, entry)
    if meta["best"] is None or entry["auc30"] > meta["best"]["auc30"]:
        meta["best"] = entry
        save_weights(model, run_dir / BEST_FILE, extra_metadata={"step": str(step)})
    return entry


# ----------------------------------------------------------------------------------------- losses


def _pair_indices(n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    i, j = torch.triu_indices(n, n, offset=1, device=device)
    return i, j


def _relative(T: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """``cam_j_from_cam_i = T_j T_i^-1`` for pairs ``(i, j)``: ``(B, P, 4, 4)``."""
    return T[:, j] @ invert_pose(T[:, i])


def camera_losses(
    cam_from_world: torch.Tensor, focal_over_width: torch.Tensor, gt_cam_from_world: torch.Tensor, gt_focal: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(rot, trans, dir, fov)`` over all pairs ``i < j`` of ``(B, N)`` cameras (module docstring)."""
    n = gt_cam_from_world.shape[1]
    i, j = _pair_indices(n, gt_cam_from_world.device)
    rel_p = _relative(cam_from_world, i, j)
    rel_g = _relative(gt_cam_from_world.to(cam_from_world.dtype), i, j)
    chord = torch.sqrt(((rel_p[..., :3, :3] - rel_g[..., :3, :3]) ** 2).sum(dim=(-1, -2)) + 1e-8)
    rot = (2 * torch.asin((chord / (2 * math.sqrt(2))).clamp(max=1 - 1e-6))).mean()
    t_p, t_g = rel_p[..., :3, 3], rel_g[..., :3, 3]
    trans = (t_p - t_g).abs().sum(-1).mean()
    cos = (t_p * t_g).sum(-1) / (t_p.norm(dim=-1) * t_g.norm(dim=-1) + 1e-6)
    direction = (1 - cos).mean()
    fov = (torch.log(focal_over_width) - torch.log(gt_focal.to(focal_over_width.dtype))).abs().mean()
    return rot, trans, direction, fov


def sg_tiny_losses(pred: SGTinyPrediction, batch: Clip, cfg: TrainTinyConfig) -> dict[str, torch.Tensor]:
    """Loss terms and their weighted ``total`` (see the module docstring)."""
    valid = batch.valid
    count = valid.sum(dim=(1, 2, 3)).clamp_min(1)
    r = torch.where(valid, torch.log(pred.depth) - torch.log(batch.depth.clamp_min(1e-6)), torch.zeros_like(pred.depth))
    shift = r.sum(dim=(1, 2, 3)) / count
    e = (r - shift[:, None, None, None]).abs()
    conf = pred.depth_conf
    aleatoric = torch.where(valid, conf * e - cfg.conf_alpha * torch.log(conf), torch.zeros_like(e))
    depth = (aleatoric.sum(dim=(1, 2, 3)) / count).mean()
    scale = shift.abs().mean()

    rot, trans, direction, fov = camera_losses(
        pred.cam_from_world, pred.focal_over_width, batch.cam_from_world, batch.focal_over_width
    )
    labels = batch.match_cell
    logits = pred.match_logits
    has = labels >= 0
    if bool(has.any()):
        match = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=-1)
        cell = cfg.model.patch_size / 2
        # sub-cell precision where the soft match sits in the right neighbourhood
        err = (pred.match_uv - batch.match_uv).abs() / cell
        near = has & (err.amax(dim=-1) < 1.5)
        match_px = (
            F.smooth_l1_loss(err[near], torch.zeros_like(err[near]), beta=0.25) if bool(near.any()) else err.sum() * 0.0
        )
    else:
        match = logits.sum() * 0.0
        match_px = match
    total = (
        cfg.w_depth * depth
        + cfg.w_scale * scale
        + cfg.w_rot * rot
        + cfg.w_trans * trans
        + cfg.w_dir * direction
        + cfg.w_fov * fov
        + cfg.w_match * match
        + cfg.w_match_px * match_px
    )
    return {
        "total": total,
        "depth": depth,
        "scale": scale,
        "rot": rot,
        "trans": trans,
        "dir": direction,
        "fov": fov,
        "match": match,
        "match_px": match_px,
    }


# ------------------------------------------------------------------------------------- evaluation


def heldout_clips(scenes: Sequence[PoolScene], n_views: int, patch_size: int, *, stride: int = 1) -> list[Clip]:
    """One clip per scene: trajectory views ``0, stride, ..., (n_views - 1) * stride``, in order."""
    return [make_clip(s, clip_indices(s.images.shape[0], n_views, stride, 0), patch_size) for s in scenes]


@torch.no_grad()
def evaluate_heldout(model: SGTiny, clips: Sequence[Clip]) -> tuple[dict[str, float], list[dict[str, float]]]:
    """DA3-protocol pose AUC and Sim(3)-scaled depth AbsRel per clip, and their unweighted mean.

    Per-scene keys: ``auc01 .. auc30``, ``abs_rel``, ``delta_1_25``, ``abs_rel_median_scaled``,
    ``focal_rel_err`` (|fx - fx*| / fx*). A degenerate Sim(3) leaves the depth keys out.
    """
    was_training = model.training
    model.eval()
    per_scene = []
    for clip in clips:
        device = next(model.parameters()).device
        out = model(clip.images.to(device))
        pred = SGTinyPrediction(**{f.name: getattr(out, f.name).detach().cpu() for f in dataclasses.fields(out)})
        h, w = clip.images.shape[-2:]
        K_pred = intrinsics_from_focal(pred.focal_over_width[0], h, w).double().numpy()
        K_gt = intrinsics_from_focal(clip.focal_over_width[0].double(), h, w).numpy()
        result = evaluate_scene(
            PredictedScene(
                cam_from_world=pred.cam_from_world[0].double().numpy(), K=K_pred, depth=pred.depth[0].double().numpy()
            ),
            GroundTruthScene(
                cam_from_world=clip.cam_from_world[0].double().numpy(),
                K=K_gt,
                image_hw=(h, w),
                depth=clip.depth[0].double().numpy(),
                valid=clip.valid[0].numpy(),
            ),
            "synthetic",
            modes=("pose", "depth"),
        )
        m = dict(result.metrics["pose"])
        if "depth" in result.metrics:
            d = result.metrics["depth"]
            m.update(abs_rel=d["abs_rel"], delta_1_25=d["delta_1_25"], abs_rel_median_scaled=d["abs_rel_median_scaled"])
        m["focal_rel_err"] = float(
            ((pred.focal_over_width[0] - clip.focal_over_width[0]).abs() / clip.focal_over_width[0]).mean()
        )
        per_scene.append(m)
    model.train(was_training)
    return mean_over_scenes(per_scene), per_scene


@torch.no_grad()
def evaluate_real_scenes(adapter: SGTinyAdapter, real_data_dir: str | Path) -> dict[str, dict[str, Any]]:
    """Pose AUC (DA3 protocol) and focal error on each of :data:`REAL_SCENES` present under ``real_data_dir``.

    The real scenes ship no GT depth, so no depth metric is computed. Missing scenes are
    reported as ``{"skipped": reason}``.
    """
    from selfgeom.datasets.images import read_image_rgb
    from selfgeom.datasets.registry import load_scene

    out: dict[str, dict[str, Any]] = {}
    for kind, name in REAL_SCENES:
        root = Path(real_data_dir) / name if real_data_dir else None
        if root is None or not root.is_dir():
            out[name] = {"skipped": f"{root} not found"}
            continue
        manifest = load_scene(kind, root, max_frames=None)
        images, gt_poses, gt_focal = [], [], []
        for v in manifest.views:
            images.append(read_image_rgb(manifest.resolve(v.image_path), scene=manifest.scene_id))
            if v.gt is None or v.gt.cam_from_world is None or v.gt.K is None:
                raise BadInputError(f"view {v.name} has no GT camera", scene=manifest.scene_id)
            gt_poses.append(np.array(v.gt.cam_from_world, dtype=np.float64))
            gt_focal.append(v.gt.K[0][0] / v.width)
        inputs = adapter.preprocess(images)
        pred = adapter(inputs)
        pose = evaluate_poses(pred.cam_from_world.double(), np.stack(gt_poses))
        f_pred = pred.K[:, 0, 0].double() / inputs.input_hw[1]
        f_gt = torch.tensor(gt_focal, dtype=torch.float64)
        out[name] = {
            **pose.auc,
            "n_views": len(images),
            "input_hw": list(inputs.input_hw),
            "focal_rel_err": float(((f_pred - f_gt).abs() / f_gt).mean()),
        }
    return out


# ------------------------------------------------------------------------------------ checkpoints


def _save_checkpoint(
    path: Path, model: SGTiny, opt: torch.optim.AdamW, gen: torch.Generator, meta: dict[str, Any]
) -> None:
    tensors: dict[str, torch.Tensor] = {
        f"model.{k}": v.detach().cpu().clone().contiguous() for k, v in model.state_dict().items()
    }
    params = list(model.parameters())
    for idx, p in enumerate(params):
        state = opt.state.get(p, {})
        for key in ("exp_avg", "exp_avg_sq", "step"):
            if key in state:
                tensors[f"optim.{idx}.{key}"] = state[key].detach().cpu().clone().contiguous()
    tensors["rng.data"] = gen.get_state()
    tensors["rng.torch"] = torch.get_rng_state()
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex}-{path.name}")
    save_file(tensors, str(tmp), metadata={"meta": json.dumps(meta, sort_keys=True)})
    os.replace(tmp, path)


def _load_checkpoint(path: Path, model: SGTiny, opt: torch.optim.AdamW, gen: torch.Generator) -> dict[str, Any]:
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads((f.metadata() or {})["meta"])
    t = load_file(str(path))
    model.load_state_dict({k[len("model.") :]: v for k, v in t.items() if k.startswith("model.")}, strict=True)
    for idx, p in enumerate(model.parameters()):
        # AdamW keeps its moments beside the parameter and its step count on the CPU
        state = {
            key: t[f"optim.{idx}.{key}"].to(p.device if key != "step" else "cpu")
            for key in ("exp_avg", "exp_avg_sq", "step")
            if f"optim.{idx}.{key}" in t
        }
        if state:
            opt.state[p] = state
    gen.set_state(t["rng.data"])
    torch.set_rng_state(t["rng.torch"])
    return meta


def _warm_pool(seeds: list[int], pool_dir: str, width: int, height: int, n_views: int) -> None:
    """Background renderer (a separate, niced process): fills the cache ahead of the trainer."""
    os.nice(10)
    torch.set_num_threads(1)
    for seed in seeds:
        load_pool_scene(seed, pool_dir, width=width, height=height, n_views=n_views)


# --------------------------------------------------------------------------------------- training


def _fitting_tensors(model: SGTiny, path: Path) -> dict[str, torch.Tensor]:
    """The tensors of the safetensors file ``path`` whose name and shape fit ``model`` (``init_from``)."""
    given = read_checkpoint(path, require_safetensors=True).state_dict
    own = model.state_dict()
    return {k: v for k, v in given.items() if k in own and own[k].shape == v.shape}


def _warm_start(model: SGTiny, path: Path) -> set[str]:
    """Load :func:`_fitting_tensors` into ``model`` and return their names; the rest keeps its
    fresh initialisation."""
    fits = _fitting_tensors(model, path)
    model.load_state_dict(fits, strict=False)
    own = model.state_dict()
    logger.info(
        "sg-tiny warm start from %s: %d of %d tensors loaded, fresh: %s",
        path,
        len(fits),
        len(own),
        sorted(k for k in own if k not in fits),
    )
    return set(fits)


def param_groups(model: SGTiny, loaded: set[str] | None, fresh_lr_scale: float) -> list[dict[str, Any]]:
    """Optimizer groups with an ``lr_scale``: one group, or after a warm start that left some
    parameters fresh (``loaded``: the names it loaded), the loaded ones at 1 and the fresh ones at
    ``fresh_lr_scale``."""
    named = [(k, p) for k, p in model.named_parameters() if p.requires_grad]
    if loaded is None or all(k in loaded for k, _ in named):
        return [{"params": [p for _, p in named], "lr_scale": 1.0}]
    return [
        {"params": [p for k, p in named if k in loaded], "lr_scale": 1.0},
        {"params": [p for k, p in named if k not in loaded], "lr_scale": fresh_lr_scale},
    ]


def _freeze_all_but(model: SGTiny, pattern: str) -> None:
    """Freeze every parameter whose name ``pattern`` (anchored regex) does not match.

    Raises:
        ConfigError: the pattern matches no parameter.
    """
    regex = re.compile(pattern)
    trained = [k for k, _ in model.named_parameters() if regex.match(k)]
    if not trained:
        raise ConfigError(f"TrainTinyConfig.train_only {pattern!r} matches no parameter of sg-tiny")
    for k, p in model.named_parameters():
        p.requires_grad_(k in trained)
    logger.info("sg-tiny: training %d of %d parameter tensors (%s)", len(trained), len(list(model.parameters())), pattern)


def _param_count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def train_tiny(config: TrainTinyConfig) -> Path:
    """Train (or resume) sg-tiny, export the best weights and write the model card.

    Returns:
        ``out_dir/sg_tiny.safetensors`` when training finished; the checkpoint path when it
        stopped early because of ``stop_at_step`` or ``max_wall_minutes`` (rerun to continue).

    Raises:
        ArtifactError: ``run_dir`` holds a checkpoint of another trajectory-defining config.
    """
    cfg = config
    threads_before = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    t_start = time.monotonic()
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    mc = cfg.model
    shape = {"width": mc.image_width, "height": mc.image_height, "n_views": cfg.scene_views}
    train_seeds = list(TRAIN_SEEDS[: cfg.n_train_scenes])

    warmer = None
    if cfg.cache_warmer and cfg.n_train_scenes > cfg.pool_initial:
        ctx = multiprocessing.get_context("spawn")
        later = train_seeds[cfg.pool_initial :] + list(TEST_SEEDS[: cfg.n_test_scenes])
        warmer = ctx.Process(
            target=_warm_pool, args=(later, cfg.pool_dir, mc.image_width, mc.image_height, cfg.scene_views), daemon=True
        )
        warmer.start()
    try:
        if cfg.head_feature_clips:
            return _train_head(cfg, run_dir, shape, train_seeds, t_start)
        return _train(cfg, run_dir, shape, train_seeds, t_start)
    finally:
        torch.set_num_threads(threads_before)
        if warmer is not None and warmer.is_alive():
            warmer.terminate()
            warmer.join(timeout=10)


def _train(cfg: TrainTinyConfig, run_dir: Path, shape: dict[str, int], train_seeds: list[int], t_start: float) -> Path:
    val_clips = heldout_clips(
        load_pool(list(VAL_SEEDS[: cfg.n_val_scenes]), cfg.pool_dir, **shape), cfg.eval_views, cfg.model.patch_size
    )
    pool = load_pool(train_seeds[: cfg.pool_initial], cfg.pool_dir, **shape)

    torch.manual_seed(cfg.seed)
    model = SGTiny(cfg.model)
    loaded = _warm_start(model, Path(cfg.init_from)) if cfg.init_from else None
    model = model.to(torch.device(cfg.device))
    model.train()
    if cfg.train_only:
        _freeze_all_but(model, cfg.train_only)
    opt = torch.optim.AdamW(
        param_groups(model, loaded, cfg.fresh_lr_scale), lr=cfg.lr, weight_decay=cfg.weight_decay
    )
    gen = torch.Generator().manual_seed(cfg.seed)
    ckpt = run_dir / CHECKPOINT_FILE
    meta: dict[str, Any] = {
        "trajectory_key": cfg.trajectory_key(),
        "step": 0,
        "wall_s": 0.0,
        "history": [],
        "val": [],
        "best": None,
        "done": False,
    }
    if ckpt.is_file():
        old = _load_checkpoint(ckpt, model, opt, gen)
        if old.get("trajectory_key") != cfg.trajectory_key():
            raise ArtifactError(f"{ckpt} was written by another training config; use another run_dir or delete it")
        meta = old
        logger.info("resuming sg-tiny training at step %d", meta["step"])
    step_origin_wall = float(meta["wall_s"])
    t_invocation = time.monotonic()

    def wall() -> float:
        return step_origin_wall + time.monotonic() - t_invocation

    def validate(step: int) -> None:
        entry = _validate_keep_best(model, val_clips, meta, run_dir, step, "step")
        if cfg.target_val_auc30 is not None and entry["auc30"] >= cfg.target_val_auc30:
            meta["done"] = True

    step = int(meta["step"])
    if step == 0 and cfg.init_from and not meta["val"]:
        validate(0)  # the warm start itself competes for the best checkpoint
    stopped = False
    while step < cfg.steps and not meta["done"]:
        while len(pool) < cfg.pool_size(step):
            pool.append(load_pool_scene(train_seeds[len(pool)], cfg.pool_dir, **shape))
        n_views = cfg.n_views_choices[int(torch.randint(len(cfg.n_views_choices), (1,), generator=gen))]
        batch = make_batch(
            pool,
            gen,
            batch_size=cfg.batch_views // n_views,
            n_views=n_views,
            max_stride=cfg.max_stride,
            photometric=cfg.photometric,
            patch_size=cfg.model.patch_size,
        )
        for group in opt.param_groups:
            group["lr"] = cfg.lr_at(step) * group["lr_scale"]
        if cfg.device != "cpu":
            batch = Clip(**{f.name: getattr(batch, f.name).to(cfg.device) for f in dataclasses.fields(Clip)})
        losses = sg_tiny_losses(model(batch.images), batch, cfg)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        if torch.isfinite(grad_norm):
            opt.step()
        else:  # a degenerate camera solve; deterministic, so a resumed run skips the same step
            logger.warning("sg-tiny step %d: non-finite gradient, update skipped", step + 1)
        step += 1
        meta["history"].append(
            {"step": step, **{k: float(v.detach()) for k, v in losses.items()}, "grad_norm": float(grad_norm)}
        )
        if step % 10 == 0:
            logger.info(
                "step %d/%d %s (%.0f s)",
                step,
                cfg.steps,
                " ".join(f"{k}={float(v.detach()):.4f}" for k, v in losses.items()),
                wall(),
            )
        if step % cfg.val_every == 0 or step == cfg.steps:
            validate(step)
        meta["step"] = step
        invocation_over = (cfg.stop_at_step is not None and step >= cfg.stop_at_step) or (
            cfg.max_wall_minutes is not None and time.monotonic() - t_invocation > 60 * cfg.max_wall_minutes
        )
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or meta["done"] or invocation_over:
            meta["wall_s"] = wall()
            _save_checkpoint(run_dir / CHECKPOINT_FILE, model, opt, gen, meta)
        if invocation_over and step < cfg.steps and not meta["done"]:
            stopped = True
            break
    if stopped:
        logger.info("sg-tiny training paused at step %d; rerun to continue", step)
        return run_dir / CHECKPOINT_FILE
    if meta["best"] is None:
        validate(step)
    return write_model_card(
        cfg,
        meta,
        run_dir / BEST_FILE,
        n_params=_param_count(model),
        train_seeds=train_seeds,
        elapsed_s=time.monotonic() - t_start,
    )


FEATURES_FILE = "head_features.safetensors"


def _head_features(
    cfg: TrainTinyConfig, model: SGTiny, pool: list[PoolScene], gen: torch.Generator
) -> list[dict[str, torch.Tensor]]:
    """Batches of clips with the frozen network's camera-head inputs and their GT cameras."""
    batches: list[dict[str, torch.Tensor]] = []
    n_clips = 0
    model.eval()
    with torch.no_grad():
        while n_clips < cfg.head_feature_clips:
            n_views = cfg.n_views_choices[int(torch.randint(len(cfg.n_views_choices), (1,), generator=gen))]
            clip = make_batch(
                pool, gen, batch_size=max(1, cfg.batch_views // n_views), n_views=n_views,
                max_stride=cfg.max_stride, photometric=cfg.photometric, patch_size=cfg.model.patch_size,
            )  # fmt: skip
            _, inputs = model.forward_solved(clip.images.to(cfg.device))
            batches.append(
                {
                    "camera_tokens": inputs.camera_tokens.cpu(),
                    "cam_from_world": inputs.cam_from_world.cpu(),
                    "log_focal": inputs.log_focal.cpu(),
                    "gt_cam_from_world": clip.cam_from_world,
                    "gt_focal": clip.focal_over_width,
                }
            )
            n_clips += clip.images.shape[0]
            if len(batches) % 50 == 0:
                logger.info("camera head features: %d / %d clips", n_clips, cfg.head_feature_clips)
    return batches


def _train_head(
    cfg: TrainTinyConfig, run_dir: Path, shape: dict[str, int], train_seeds: list[int], t_start: float
) -> Path:
    """The camera head alone on cached frozen features (``head_feature_clips``): deterministic,
    resumable like :func:`_train` (the feature cache is kept in ``run_dir``)."""
    val_clips = heldout_clips(
        load_pool(list(VAL_SEEDS[: cfg.n_val_scenes]), cfg.pool_dir, **shape), cfg.eval_views, cfg.model.patch_size
    )
    torch.manual_seed(cfg.seed)
    model = SGTiny(cfg.model)
    _warm_start(model, Path(cfg.init_from))
    model = model.to(torch.device(cfg.device))
    _freeze_all_but(model, r"^camera_head\.")
    gen = torch.Generator().manual_seed(cfg.seed)
    features_path = run_dir / FEATURES_FILE
    features_s = 0.0
    if features_path.is_file():
        flat = load_file(str(features_path))
        batches = [
            {k.split(".", 1)[1]: v for k, v in flat.items() if k.startswith(f"{b}.")}
            for b in sorted({int(k.split(".", 1)[0]) for k in flat})
        ]
    else:
        t_features = time.monotonic()
        pool = load_pool(train_seeds, cfg.pool_dir, **shape)
        batches = _head_features(cfg, model, pool, gen)
        features_s = time.monotonic() - t_features
        tmp = features_path.with_name(f".tmp-{uuid.uuid4().hex}-{features_path.name}")
        save_file({f"{b}.{k}": v.contiguous() for b, batch in enumerate(batches) for k, v in batch.items()}, str(tmp))
        os.replace(tmp, features_path)
    head = model.camera_head
    opt = torch.optim.AdamW(
        [{"params": list(head.parameters()), "lr_scale": 1.0}], lr=cfg.lr, weight_decay=cfg.weight_decay
    )
    draw = torch.Generator().manual_seed(cfg.seed + 1)
    ckpt = run_dir / CHECKPOINT_FILE
    meta: dict[str, Any] = {
        "trajectory_key": cfg.trajectory_key(), "step": 0, "wall_s": 0.0, "history": [], "val": [], "best": None,
        "done": False, "features_s": features_s,
    }  # fmt: skip
    if ckpt.is_file():
        old = _load_checkpoint(ckpt, model, opt, draw)
        if old.get("trajectory_key") != cfg.trajectory_key():
            raise ArtifactError(f"{ckpt} was written by another training config; use another run_dir or delete it")
        meta = old
    t_invocation = time.monotonic()
    wall0 = float(meta["wall_s"])

    def validate(step: int) -> None:
        _validate_keep_best(model, val_clips, meta, run_dir, step, "camera head step")

    step = int(meta["step"])
    if step == 0 and not meta["val"]:
        validate(0)
    head.train()
    while step < cfg.steps:
        batch = batches[int(torch.randint(len(batches), (1,), generator=draw))]
        for group in opt.param_groups:
            group["lr"] = cfg.lr_at(step)
        correction = head(batch["camera_tokens"].to(cfg.device), batch["cam_from_world"].to(cfg.device))
        cam = apply_camera_correction(batch["cam_from_world"].to(cfg.device), correction)
        focal = (batch["log_focal"].to(cfg.device) + correction[..., 6]).exp()
        rot, trans, direction, fov = camera_losses(
            cam, focal, batch["gt_cam_from_world"].to(cfg.device), batch["gt_focal"].to(cfg.device)
        )
        total = cfg.w_rot * rot + cfg.w_trans * trans + cfg.w_dir * direction + cfg.w_fov * fov
        opt.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(list(head.parameters()), cfg.grad_clip)
        if torch.isfinite(grad_norm):
            opt.step()
        step += 1
        terms = {"total": total, "rot": rot, "trans": trans, "dir": direction, "fov": fov}
        meta["history"].append(
            {"step": step, **{k: float(v.detach()) for k, v in terms.items()}, "grad_norm": float(grad_norm)}
        )
        if step % 50 == 0:
            logger.info("camera head step %d/%d %s", step, cfg.steps, " ".join(
                f"{k}={float(v.detach()):.4f}" for k, v in terms.items()))  # fmt: skip
        if step % cfg.val_every == 0 or step == cfg.steps:
            validate(step)
            head.train()
        meta["step"] = step
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            meta["wall_s"] = wall0 + time.monotonic() - t_invocation
            _save_checkpoint(ckpt, model, opt, draw, meta)
    return write_model_card(
        cfg, meta, run_dir / BEST_FILE, n_params=_param_count(model), train_seeds=train_seeds,
        elapsed_s=time.monotonic() - t_start,
    )  # fmt: skip


# ------------------------------------------------------------------------------------- model card

_CARD_METRICS = ("auc03", "auc30", "abs_rel", "abs_rel_median_scaled", "delta_1_25", "focal_rel_err")


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if len(values) < window:
        return values
    kernel = np.ones(window) / window
    return np.convolve(values, kernel, mode="valid")


def _plot_curves(meta: dict[str, Any], path: Path) -> None:
    """Training loss terms (moving average) and validation metrics against the step."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4))
    FigureCanvasAgg(fig)
    ax_loss, ax_val = fig.subplots(1, 2)
    hist = meta["history"]
    steps = np.array([h["step"] for h in hist])
    window = max(1, min(25, len(hist) // 10))
    for key in ("total", "depth", "rot", "trans", "dir", "fov", "match"):
        if not hist or key not in hist[0]:  # the camera head's training has pose and focal terms only
            continue
        values = _smooth(np.array([h[key] for h in hist]), window)
        ax_loss.plot(steps[len(steps) - len(values) :], values, label=key)
    ax_loss.set_yscale("log")
    ax_loss.set_xlabel("step")
    ax_loss.set_title(f"training losses (moving average of {window})")
    ax_loss.legend(fontsize=8)
    val = meta["val"]
    vsteps = [v["step"] for v in val]
    for key in ("auc30", "auc03"):
        ax_val.plot(vsteps, [v.get(key, float("nan")) for v in val], marker="o", label=key)
    ax_val.set_xlabel("step")
    ax_val.set_ylabel("pose AUC")
    ax_val.set_title("validation (VAL_SEEDS)")
    ax_val.legend(fontsize=8, loc="upper left")
    ax_depth = ax_val.twinx()
    ax_depth.plot(
        vsteps, [v.get("abs_rel", float("nan")) for v in val], marker="s", color="tab:green", label="abs_rel (Sim(3))"
    )
    ax_depth.set_yscale("log")
    ax_depth.set_ylabel("depth AbsRel")
    ax_depth.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(str(path), dpi=90)


def _train_command(cfg: TrainTinyConfig) -> str:
    """The command line that reproduces ``cfg``'s weights: the ``full`` preset plus the options that
    change the trajectory (the warm-start file by its name: the card records its sha256)."""
    named = dataclasses.replace(cfg, init_from=Path(cfg.init_from).name) if cfg.init_from else cfg
    options = config_to_args(named, TrainTinyConfig.preset("full"), skip=frozenset(_NOT_TRAJECTORY))
    return " ".join(["selfgeom train-tiny --preset full", *options])


def _init_record(cfg: TrainTinyConfig) -> dict[str, Any] | None:
    """File name, sha256 and load counts of the warm-start weights (None without one)."""
    if not cfg.init_from:
        return None
    path = Path(cfg.init_from)
    model = SGTiny(cfg.model)
    record: dict[str, Any] = {
        "file": path.name,
        "sha256": file_sha256(path),
        "loaded": len(_fitting_tensors(model, path)),
        "total": len(model.state_dict()),
    }
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata() or {}
    if "train_config" in metadata:  # sg-tiny weights exported by this trainer: record their lineage
        try:
            record["trained_with"] = _train_command(TrainTinyConfig.from_json(metadata["train_config"]))
        except ConfigError:  # written by a trainer whose config had other fields: keep it verbatim
            record["trained_with"] = f"train_tiny({metadata['train_config']})"
        record["trained_step"] = int(metadata.get("train_step", "0"))
    return record


def _fmt(value: Any) -> str:
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def _matching_memory_note(mc: SGTinyConfig, n_views: int = 24) -> str:
    """The card's line on the all-pairs logits' float32 memory at the training resolution."""
    cell = mc.patch_size // 2
    p = (mc.image_height // cell) * (mc.image_width // cell)
    n2 = n_views * n_views
    text = f"all-pairs matching holds N^2 P^2 logits (P = {p} cells at {mc.image_width}x{mc.image_height})"
    if not mc.fine_dim:
        return f"{text}: about {n2 * p * p * 4 / 1e6:.0f} MB at {n_views} views"
    q = (mc.image_height * 4 // mc.patch_size) * (mc.image_width * 4 // mc.patch_size)
    return (
        f"{text} and N^2 P Q refinement logits (Q = {q} positions): about {n2 * p * p * 4 / 1e6:.0f} + "
        f"{n2 * p * q * 4 / 1e6:.0f} MB at {n_views} views"
    )


def _markdown(card: dict[str, Any]) -> str:
    tr, syn, base = card["training"], card["heldout_synthetic"], card["heldout_synthetic_random_init"]
    wide = card["heldout_synthetic_wide"]
    lines = [
        "# sg-tiny model card",
        "",
        "selfgeom's own small multi-view geometry model (VGGT-style: camera token per view, alternating",
        "frame / global attention with fused `qkv` linears, depth + confidence head, focal head; cameras",
        "solved from all-pairs learned correspondences, refined on a finer grid, by a differentiable robust",
        "Sim(3) + PnP, each pair averaged with its reverse, chained over a spanning tree of the views).",
        "Trained only on procedural synthetic scenes; a real but imperfect model meant as the CPU default",
        "and as the starting point for test-time adaptation.",
        "",
        "## Architecture",
        "",
        f"- parameters: {card['n_params']:,}; weights `sg_tiny.safetensors` (float32, {card['weights_bytes']:,} bytes)",
        f"- config: `{json.dumps(card['architecture'], sort_keys=True)}`",
        f"- input rule: {card['input_rule']}",
        f"- LoRA targets: `{card['qkv_target_regex']}` ({card['n_qkv']} modules)",
        f"- conventions: {card['conventions']}",
        "",
        "## Training",
        "",
        f"- command: `{tr['command']}`",
        *(
            [
                (
                    f"- warm start: `{tr['init_from']['file']}` (sha256 `{tr['init_from']['sha256'][:16]}…`): "
                    f"{tr['init_from']['loaded']} of {tr['init_from']['total']} tensors loaded (name and shape fit)"
                    + (
                        f"; that file was trained with `{tr['init_from']['trained_with']}`"
                        f" (step {tr['init_from']['trained_step']})"
                        if "trained_with" in tr["init_from"]
                        else ""
                    )
                )
            ]
            if tr.get("init_from")
            else []
        ),
        (
            f"- steps: {tr['steps_done']} of {tr['steps']} (best validation checkpoint: step {tr['best_step']})"
            + (
                "; stopped before the end of its learning-rate schedule (rerunning the command in the same"
                " run directory resumes it)"
                if tr["steps_done"] < tr["steps"]
                else ""
            )
        ),
        (
            f"- wall time: {tr['wall_s'] / 60:.1f} min of training on {tr['threads']} CPU thread(s)"
            + (f" (+{tr['features_s'] / 60:.1f} min computing the cached features)" if tr.get("features_s") else "")
            + f" (+{tr['card_s']:.0f} s model card)"
        ),
        f"- data: {tr['data']}",
        f"- losses: {tr['losses']}",
        "- curves: `curves.png`",
        "",
        "## Held-out synthetic scenes",
        "",
        f"{syn['description']}",
        "",
        "| model | " + " | ".join(_CARD_METRICS) + " |",
        "|---|" + "---|" * len(_CARD_METRICS),
        "| sg-tiny | " + " | ".join(_fmt(syn["mean"].get(k, "n/a")) for k in _CARD_METRICS) + " |",
        "| random init | " + " | ".join(_fmt(base["mean"].get(k, "n/a")) for k in _CARD_METRICS) + " |",
        f"| sg-tiny, view stride {wide['stride']} | "
        + " | ".join(_fmt(wide["mean"].get(k, "n/a")) for k in _CARD_METRICS)
        + " |",
        "",
        f"The view-stride row takes trajectory views 0, s, 2s, ... (s = {wide['stride']}) of the same scenes;",
        "s = 2 gives about twice the baseline and rotation between neighbours, as in the 12-view",
        "benchmark scenes and the sample scene.",
        "",
        "`abs_rel` is scaled by the Sim(3) of the pose alignment (DA3 protocol); `abs_rel_median_scaled`",
        "uses one median scale per view. Per-scene values are in `model_card.json`.",
        "",
        "## Real scenes",
        "",
        "Pose AUC (DA3 protocol) over all views of each scene; these scenes ship no GT depth.",
        "",
        "| scene | views | input | auc03 | auc30 | focal_rel_err |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in card["real"].items():
        if "skipped" in m:
            lines.append(f"| {name} | skipped: {m['skipped']} | | | | |")
        else:
            lines.append(
                f"| {name} | {m['n_views']} | {m['input_hw'][1]}x{m['input_hw'][0]} | {_fmt(m['auc03'])} "
                f"| {_fmt(m['auc30'])} | {_fmt(m['focal_rel_err'])} |"
            )
    lines += ["", "## Limits", "", *[f"- {x}" for x in card["limits"]], ""]
    return "\n".join(lines)


KEPT_SECTION = "## Releases"
"""The model card's hand-written section (the release history), carried over when a card is rewritten."""


def _kept_sections(md: Path) -> str:
    """The existing card's text from :data:`KEPT_SECTION` on (``""`` without a card or that section)."""
    if not md.is_file():
        return ""
    text = md.read_text(encoding="utf-8")
    at = text.find(f"\n{KEPT_SECTION}\n")
    return "" if at < 0 else text[at + 1 :]


def _losses_note(cfg: TrainTinyConfig) -> str:
    """The model card's description of what was trained on which losses."""
    cameras = "pairwise relative rotation geodesic + translation L1 + direction (1-cos) of the {} cameras, log focal L1"
    schedule = "AdamW with warm-up and cosine decay"
    if cfg.head_feature_clips:
        return (
            f"the camera head alone (every other tensor frozen as loaded from the warm start) on "
            f"{cfg.head_feature_clips} training clips whose frozen outputs (camera tokens, solved cameras, "
            f"focal) were computed once: {cameras.format('corrected')}; {schedule}"
        )
    return (
        f"confidence-weighted scale-invariant log-depth L1 + scene-scale term, {cameras.format('solved')}, "
        f"all-pairs cell match cross-entropy + sub-cell match smooth L1; {schedule}"
    )


def write_model_card(
    cfg: TrainTinyConfig,
    meta: dict[str, Any],
    best_path: Path,
    *,
    n_params: int,
    train_seeds: list[int],
    elapsed_s: float,
) -> Path:
    """Export the best weights to ``out_dir`` and write ``model_card.{json,md}`` and ``curves.png``.

    Held-out metrics: ``TEST_SEEDS[:n_test_scenes]`` (first ``eval_views`` views each) for the
    trained and a randomly initialised network, plus the real scenes found under ``real_data_dir``.
    """
    t0 = time.monotonic()
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    adapter = SGTinyAdapter(weights=best_path)
    shape = {"width": cfg.model.image_width, "height": cfg.model.image_height, "n_views": cfg.scene_views}
    test_seeds = list(TEST_SEEDS[: cfg.n_test_scenes])
    test_scenes = load_pool(test_seeds, cfg.pool_dir, **shape)
    test_clips = heldout_clips(test_scenes, cfg.eval_views, cfg.model.patch_size)
    mean, per_scene = evaluate_heldout(adapter.model, test_clips)
    base_mean, _ = evaluate_heldout(SGTinyAdapter(cfg.model, random_init=True, seed=cfg.seed + 1).model, test_clips)
    wide_stride = 2 if (cfg.eval_views - 1) * 2 < cfg.scene_views else 1
    wide_mean, _ = evaluate_heldout(
        adapter.model, heldout_clips(test_scenes, cfg.eval_views, cfg.model.patch_size, stride=wide_stride)
    )
    real = evaluate_real_scenes(adapter, cfg.real_data_dir)

    weights = out_dir / "sg_tiny.safetensors"
    save_weights(
        adapter.model, weights, extra_metadata={"train_step": str(meta["best"]["step"]), "train_config": cfg.to_json()}
    )
    _plot_curves(meta, out_dir / "curves.png")
    kinds = {}
    for seed in test_seeds:
        c = scene_config(seed, **shape)
        kinds[f"{c.kind}-{c.trajectory}"] = kinds.get(f"{c.kind}-{c.trajectory}", 0) + 1
    card = {
        "model": "sg-tiny",
        "n_params": n_params,
        "weights_bytes": weights.stat().st_size,
        "architecture": cfg.model.to_dict(),
        "input_rule": dataclasses.asdict(adapter.input_rule),
        "qkv_target_regex": adapter.qkv_target_regex,
        "n_qkv": len(resolve_target_modules(adapter.module, adapter.qkv_target_regex)),
        "conventions": (
            "cam_from_world OpenCV, world = view 0 (identity); lengths in units of view 0's median "
            "depth; K from the predicted fx/W with square pixels of the original image and the principal "
            "point at ((w-1)/2, (h-1)/2) (centre-origin pixels); depth = z-depth; confidence = 1 + exp(.)"
        ),
        "training": {
            "command": _train_command(cfg),
            "init_from": _init_record(cfg),
            "config": cfg.to_dict(),
            "steps": cfg.steps,
            "steps_done": meta["step"],
            "best_step": meta["best"]["step"],
            "best_val": meta["best"],
            "wall_s": meta["wall_s"],
            "features_s": meta.get("features_s"),
            "threads": cfg.threads,
            "card_s": 0.0,
            "data": (
                f"{len(train_seeds)} synthetic scenes, generator seeds {train_seeds[0]}..{train_seeds[-1]} "
                f"(TRAIN_SEEDS), {cfg.scene_views} views at {cfg.model.image_width}x{cfg.model.image_height}, "
                f"indoor/outdoor x walk/orbit, FoV {FOV_RANGE_DEG[0]:g}-{FOV_RANGE_DEG[1]:g} deg; clips of "
                f"{list(cfg.n_views_choices)} views, stride <= {cfg.max_stride}, random view order; validation "
                f"seeds {VAL_SEEDS.start}..{VAL_SEEDS.start + cfg.n_val_scenes - 1}"
            ),
            "losses": _losses_note(cfg),
            "val_curve": meta["val"],
        },
        "heldout_synthetic": {
            "description": (
                f"{len(test_seeds)} held-out scenes (TEST_SEEDS {test_seeds[0]}..{test_seeds[-1]}, "
                f"never used in training or checkpoint selection; {dict(sorted(kinds.items()))}), "
                f"first {cfg.eval_views} trajectory views of each, in order; metrics averaged over scenes."
            ),
            "mean": mean,
            "per_scene": [{"seed": s, **m} for s, m in zip(test_seeds, per_scene, strict=True)],
        },
        "heldout_synthetic_random_init": {"mean": base_mean},
        "heldout_synthetic_wide": {"stride": wide_stride, "mean": wide_mean},
        "real": real,
        "limits": [
            "trained on synthetic rooms and streets only; real-image accuracy is far lower (see the real-scene table)",
            f"focal lengths outside a {FOV_RANGE_DEG[0]:g}-{FOV_RANGE_DEG[1]:g} degree horizontal FoV were never seen",
            "look-around (pure rotation) trajectories were not trained on",
            (
                "poses are solved from predicted depth and matches: a view that shares no content with any "
                "other view cannot be placed, and a wrong match cluster can flip a pair's pose"
            ),
            _matching_memory_note(cfg.model),
            "input 128 px long side: fine structure below ~2 px at that scale is not resolved",
        ],
    }
    card["training"]["card_s"] = time.monotonic() - t0
    card["training"]["elapsed_s_this_invocation"] = elapsed_s + card["training"]["card_s"]
    (out_dir / "model_card.json").write_text(json.dumps(card, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    md = out_dir / "model_card.md"
    kept = _kept_sections(md)
    md.write_text(_markdown(card).rstrip("\n") + "\n" + (f"\n{kept}" if kept else ""), encoding="utf-8")
    logger.info("sg-tiny exported to %s (held-out auc30 %.3f)", weights, mean.get("auc30", float("nan")))
    return weights
