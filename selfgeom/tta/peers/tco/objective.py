"""TCO (arXiv 2604.03878) in the GT-free setting of the Self-Geometry comparison, as an
:class:`~selfgeom.tta.objectives.Objective`.

The frozen model's own prediction of the batch's views (LoRA off, eval mode, no gradients;
computed once per view set) is the prior; the LoRA model is pulled towards it while a multi-view
photometric term asks for consistency. Terms (facts from cvlab-stonybrook/TCO, code our own), with
poses of both predictions re-expressed relative to the batch's view 0 (TCO canonicalises to the
first view) as camera-to-world ``[R | c]``:

- ``rot``: mean geodesic angle (rad) between predicted and prior ``R`` (TCO's ``angle`` type).
- ``trans``: TCO's ``normed_l1``: camera centres divided by their mean norm (+1e-8) over the
  batch, mean absolute difference (scale-free).
- ``intrinsics``: ``(2 (SL1(fx) + SL1(fy)) + SL1(cx) + SL1(cy)) / 6`` in model px (Smooth-L1,
  ``beta = 1``).
- ``depth``: TCO's scale-shift-invariant depth term: one least-squares scale and shift for all
  batch views mapping the prediction onto the prior, fitted on the prior pixels whose confidence
  is at or above the ``depth_confidence_quantile`` quantile, then L1 over all valid pixels.
  Deviation: TCO weights each pixel ``c |e| - log c`` by the predicted confidence ``c``; we
  drop that weighting, so the prior is exactly 0 at the frozen prediction and cannot be lowered
  by inflating the confidence.
- ``photometric``: TCO renders every view from a source view with 2D Gaussian splatting (gsplat)
  of its depth and compares RGB (L1). **We replace the 2DGS-rendered term by our depth-warp
  photometric loss** (:func:`selfgeom.tta.losses.photometric_residuals`, ``alpha`` = SSIM share,
  0 = RGB L1): one source view per iteration, drawn from ``(seed, iteration)`` as TCO draws its
  source group, is warped into every other batch view with that view's depth; plain mean over
  valid pixels that are not hidden in the source (its depth map at the projection is not nearer
  than the point by more than ``occlusion_tol``; TCO's renderer masks by visibility as well).

Weights (``TCOConfig``): ``lambda_pose * (rot + pose_translation_weight * trans) +
lambda_intrinsics * intrinsics + lambda_depth * depth + lambda_photometric * photometric``, one
gradient; the checkpoint metric is that total. History: ``loss_pc`` holds the photometric term and
``loss_bdc`` the depth prior (both unweighted); every term is in the ``terms`` column.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.geometry.camera import invert_pose, project_points, relative_pose, transform_points, unproject_depth_map
from selfgeom.geometry.so3 import geodesic_angle_rad
from selfgeom.matching.filtering import sample_depth
from selfgeom.models.base import VFMAdapter, VFMOutput
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.losses import photometric_residuals, robust_mean
from selfgeom.tta.objectives import Batch, LossTerms, TTAContext
from selfgeom.tta.peers.common import CONTRACT_COLUMNS, TERMS_COLUMN, WeightedSumObjective, frozen_forward, peer_row
from selfgeom.tta.peers.tco.config import TCOConfig

logger = logging.getLogger(__name__)

__all__ = [
    "TCO",
    "TCO_LORA_TARGETS",
    "TCO_TERMS",
    "depth_prior",
    "intrinsics_prior",
    "pose_priors",
    "tco_photometric",
    "visible_in_source",
]

TCO_TERMS: tuple[str, ...] = ("rot", "trans", "intrinsics", "depth", "photometric")

TCO_LORA_TARGETS: Mapping[str, str] = {
    # sg-tiny's MLP is nn.Sequential(fc1, GELU, fc2): mlp.0 and mlp.2
    "sg-tiny": r"^(frame_blocks|global_blocks)\.\d+\.(attn\.qkv|attn\.proj|mlp\.0|mlp\.2)$",
    "vggt": r"^aggregator\.(frame_blocks|global_blocks)\.\d+\.(attn\.qkv|attn\.proj|mlp\.fc1|mlp\.fc2)$",
}
"""TCO's LoRA targets (``qkv``, ``proj``, ``fc1``, ``fc2`` of the frame and global blocks) per adapter."""


def _camera_to_first(cam_from_world: torch.Tensor) -> torch.Tensor:
    """``(N, 4, 4)`` camera-to-world poses in the frame of camera 0."""
    return invert_pose(cam_from_world @ invert_pose(cam_from_world[0]))


def pose_priors(cam: torch.Tensor, cam_prior: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rot, trans)``: mean geodesic angle (rad) and normed-L1 centre term of ``(N, 4, 4)``
    ``cam_from_world`` against the prior's (both relative to view 0)."""
    if cam.shape != cam_prior.shape or cam.ndim != 3 or cam.shape[-2:] != (4, 4):
        raise ShapeError(
            f"pose_priors needs two (N, 4, 4) pose stacks, got {tuple(cam.shape)}, {tuple(cam_prior.shape)}"
        )
    p, q = _camera_to_first(cam), _camera_to_first(cam_prior.detach())
    rot = geodesic_angle_rad(p[:, :3, :3], q[:, :3, :3]).mean()
    c, c0 = p[:, :3, 3], q[:, :3, 3]
    c = c / (c.norm(dim=-1).mean() + 1e-8)
    c0 = c0 / (c0.norm(dim=-1).mean() + 1e-8)
    return rot, (c - c0).abs().mean()


def intrinsics_prior(K: torch.Tensor, K_prior: torch.Tensor) -> torch.Tensor:
    """TCO's intrinsics term of ``(N, 3, 3)`` ``K`` against the prior (px, Smooth-L1 ``beta = 1``)."""
    if K.shape != K_prior.shape or K.shape[-2:] != (3, 3):
        raise ShapeError(f"intrinsics_prior needs two (N, 3, 3) stacks, got {tuple(K.shape)}, {tuple(K_prior.shape)}")
    K_prior = K_prior.detach()

    def sl1(i: int, j: int) -> torch.Tensor:
        return F.smooth_l1_loss(K[:, i, j], K_prior[:, i, j], beta=1.0)

    return (2.0 * (sl1(0, 0) + sl1(1, 1)) + sl1(0, 2) + sl1(1, 2)) / 6.0


def depth_prior(
    depth: torch.Tensor, depth_prior_: torch.Tensor, conf_prior: torch.Tensor, *, quantile: float
) -> torch.Tensor:
    """Scale-shift-aligned L1 of ``(N, H, W)`` depth against the prior (module docstring).

    The scale is ``cov / var`` of the alignment pixels (1 if their variance vanishes), the shift
    ``mean_prior - scale * mean_pred``; both stay in the graph, as in TCO. NaN if no pixel is valid.
    """
    if not depth.shape == depth_prior_.shape == conf_prior.shape or depth.ndim != 3:
        raise ShapeError(
            f"depth_prior needs (N, H, W) depth, prior and confidence alike, got {tuple(depth.shape)}, "
            f"{tuple(depth_prior_.shape)}, {tuple(conf_prior.shape)}"
        )
    prior, conf = depth_prior_.detach(), conf_prior.detach()
    valid = torch.isfinite(prior) & (prior > 0) & torch.isfinite(depth) & torch.isfinite(conf)
    if not bool(valid.any()):
        return depth.new_full((), float("nan"))
    align = valid & (conf >= torch.quantile(conf[valid], quantile))
    d, g = depth[align], prior[align]
    dc, gc = d - d.mean(), g - g.mean()
    var = (dc * dc).mean()
    scale = torch.where(var > 1e-12, (dc * gc).mean() / var.clamp_min(1e-12), torch.ones_like(var))
    shift = g.mean() - scale * d.mean()
    return (scale * depth[valid] + shift - prior[valid]).abs().mean()


def visible_in_source(
    depth_tgt: torch.Tensor,
    depth_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    *,
    rel_tol: float,
) -> torch.Tensor:
    """``(*B, H, W)`` bool: the target pixel's surface point (lifted with the target depth) is not
    hidden in the source view, i.e. its source z-depth is at most ``(1 + rel_tol)`` times the source
    depth map at its projection (nearest pixel). No gradient (a mask)."""
    with torch.no_grad():
        h, w = depth_tgt.shape[-2:]
        points = unproject_depth_map(depth_tgt.clamp_min(1e-8), K_tgt).reshape(*depth_tgt.shape[:-2], h * w, 3)
        points = transform_points(relative_pose(cam_from_world_src, cam_from_world_tgt), points)
        uv, z = project_points(points, K_src)
        seen = sample_depth(depth_src, uv, mode="nearest")
        return (torch.isfinite(seen) & (z <= seen * (1.0 + rel_tol))).reshape(depth_tgt.shape)


def tco_photometric(
    images: torch.Tensor, out: VFMOutput, source: int, *, alpha: float, occlusion_tol: float
) -> torch.Tensor:
    """Mean photometric residual of view ``source`` warped into every other view of ``(V, 3, H, W)``
    ``images`` with that view's depth (:func:`selfgeom.tta.losses.photometric_residuals`), over the
    pixels valid there and :func:`visible_in_source` (TCO's splatting masks by visibility too);
    NaN if none is valid."""
    n = out.n_views
    if images.shape[0] != n or not 0 <= source < n or n < 2:
        raise ShapeError(
            f"tco_photometric needs {n} >= 2 images and a source in [0, {n}), got {tuple(images.shape)}, {source}"
        )
    tgt = torch.tensor([v for v in range(n) if v != source], device=images.device)
    m = tgt.shape[0]
    K_s, T_s = out.K[source].expand(m, 3, 3), out.cam_from_world[source].expand(m, 4, 4)
    r, valid = photometric_residuals(
        images[tgt], images[source].expand(m, -1, -1, -1), out.depth[tgt], out.K[tgt], out.cam_from_world[tgt],
        K_s, T_s, alpha=alpha,
    )  # fmt: skip
    seen = visible_in_source(
        out.depth[tgt], out.depth[source].expand(m, -1, -1), out.K[tgt], out.cam_from_world[tgt], K_s, T_s,
        rel_tol=occlusion_tol,
    )  # fmt: skip
    return robust_mean(r, valid & seen, None)


class TCO(WeightedSumObjective):
    """The TCO objective in the GT-free setting (module docstring)."""

    name = "tco"

    def __init__(self, config: TTAConfig, settings: TCOConfig) -> None:
        self.config = config
        self.settings = settings
        self._priors: dict[tuple[int, ...], VFMOutput] = {}

    def _weight(self, term: str) -> float:
        s = self.settings
        return {"rot": s.lambda_pose, "trans": s.lambda_pose * s.pose_translation_weight, "intrinsics": s.lambda_intrinsics,
                "depth": s.lambda_depth, "photometric": s.lambda_photometric}[term]  # fmt: skip

    def loss_names(self) -> tuple[str, ...]:
        return tuple(k for k in TCO_TERMS if self._weight(k) > 0)

    def history_columns(self) -> tuple[str, ...]:
        return (*CONTRACT_COLUMNS, TERMS_COLUMN)

    def lora_target_regex(self, adapter: VFMAdapter) -> str:
        if adapter.name not in TCO_LORA_TARGETS:
            raise ConfigError(
                f"TCO's LoRA targets are defined for {sorted(TCO_LORA_TARGETS)}, not {adapter.name!r}; add the "
                "adapter's frame/global block qkv, proj, fc1, fc2 pattern to TCO_LORA_TARGETS"
            )
        return TCO_LORA_TARGETS[adapter.name]

    def setup(self, ctx: TTAContext) -> None:
        self._priors = {}

    def prior(self, ctx: TTAContext, batch: Batch) -> VFMOutput:
        """The frozen model's prediction of ``batch``'s views (cached per view tuple)."""
        if batch.views not in self._priors:
            self._priors[batch.views] = frozen_forward(ctx.adapter, batch.inputs)
        return self._priors[batch.views]

    def losses(self, ctx: TTAContext, batch: Batch, out: VFMOutput) -> LossTerms:
        s = self.settings
        prior = self.prior(ctx, batch)
        values: dict[str, torch.Tensor] = {}
        values["rot"], values["trans"] = pose_priors(out.cam_from_world, prior.cam_from_world)
        values["intrinsics"] = intrinsics_prior(out.K, prior.K)
        values["depth"] = depth_prior(out.depth, prior.depth, prior.depth_conf, quantile=s.depth_confidence_quantile)
        terms: dict[str, Any] = {}
        if out.n_views >= 2:
            source = int(np.random.default_rng([self.config.seed, batch.iteration]).integers(out.n_views))
            values["photometric"] = tco_photometric(
                batch.images.to(out.depth.dtype), out, source, alpha=s.photometric_alpha, occlusion_tol=s.occlusion_tol
            )
            terms["photometric_source"] = [batch.views[source]]
        values = {k: v for k, v in values.items() if self._weight(k) > 0}
        terms.update({k: float(v.detach()) for k, v in values.items()})
        contract = {"loss_pc": terms.get("photometric", float("nan")), "loss_bdc": terms.get("depth", float("nan"))}
        skip = None if values else f"no active TCO term for the {out.n_views} views {list(batch.views)}"
        return LossTerms(values=values, logs=peer_row(None, terms, contract), n_matches=0, skip=skip)
