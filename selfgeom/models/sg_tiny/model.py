"""sg-tiny: a small multi-view geometry transformer in the spirit of VGGT, sized for a 2-core CPU.

Architecture (shapes for ``B`` clips of ``N`` views, input ``H x W``, patch ``p``):

- A convolutional stem of stride-2 3x3 convolutions (``log2 p`` of them) turns each view into a
  ``(H/p) x (W/p)`` grid of ``dim``-wide patch tokens; fixed 2D sine-cosine position codes are
  added, so any ``H, W`` divisible by ``p`` runs. The stem's intermediate maps are the depth
  head's skip connections.
- Each view's sequence is ``[camera token, registers, patches]``. View 0 (the reference) gets its
  own learned camera and register tokens; every other view shares a second set (as in VGGT).
- ``depth`` pairs of blocks alternate frame-wise attention (tokens of one view) and global
  attention (all tokens of all views). Every attention has one fused ``qkv`` ``nn.Linear``
  (``frame_blocks.{i}.attn.qkv``, ``global_blocks.{i}.attn.qkv``): the LoRA targets.
- Correspondences between every ordered pair of views: descriptors on a grid of ``p / 2``-pixel
  cells (the stem's stride ``p / 2`` map fused with the upsampled patch tokens, so they see both
  local texture and the other views) are correlated into ``match_logits``, supervised with GT
  correspondences in training; a local soft-argmax gives sub-cell matches, weighted by their
  peak probability mass and a mutual check (:func:`soft_correspondences`). Each match is then
  refined (:func:`refine_matches`): descriptors at stride ``p / 4`` (the stem's stride ``p / 4``
  map fused with the upsampled coarse descriptors) are correlated under a Gaussian prior around
  the coarse match, and their soft-argmax moves it (coarse cells of ``p / 2`` pixels alone left
  a median match error of 4 px between neighbouring views at 128 x 96).
- Cameras are solved, not regressed (:mod:`selfgeom.models.sg_tiny.solver`): per view pair a
  robust weighted Sim(3) between the cells lifted with their depth and their matches lifted
  with the other view's depth, refined by a robust PnP (Gauss-Newton on the reprojection
  error), averaged with the inverse of the reverse pair's fit, then chained from view 0 over a
  maximum spanning tree of the match support. Every step is differentiable, so pose losses (in
  training) and test-time adaptation reach the depth head, the descriptors and the attention
  (LoRA) through the geometry. The solver's per-view scale makes the views' depth maps mutually
  consistent: ``depth`` is divided by it.
- A focal head (MLP on each view's final camera token) gives ``log(fx / W)``. Depth head: a
  U-Net style decoder from the patch tokens back to ``H x W``, with ``depth = exp(.)`` and
  ``conf = 1 + exp(.)``.

Output conventions (selfgeom): ``cam_from_world`` ``(B, N, 4, 4)`` OpenCV axes, the world frame is
view 0's camera (its pose is exactly the identity), lengths in the scene's normalised unit: the
median z-depth of view 0 is 1 (translations and depth share it). Intrinsics: square pixels,
``fx = fy = focal_over_width * W`` and the principal point at the image centre, which in
selfgeom's centre-origin pixels (the centre of the top-left pixel is ``(0, 0)``) is
``((W - 1) / 2, (H - 1) / 2)``. Images enter as RGB in [0, 1]; ImageNet normalisation is applied
inside :meth:`SGTiny.forward`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from selfgeom.errors import ConfigError, ShapeError
from selfgeom.geometry.camera import intrinsics_from_params, unproject_pixels
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.models.sg_tiny.solver import (
    chain_poses,
    refine_pair_reprojection,
    robust_pair_sim3,
    symmetrize_pair_fits,
)
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = [
    "QKV_TARGET_REGEX",
    "CameraHead",
    "CameraHeadInputs",
    "SGTiny",
    "SGTinyConfig",
    "SGTinyPrediction",
    "apply_camera_correction",
    "cell_grid",
    "intrinsics_from_focal",
    "refine_matches",
    "soft_correspondences",
]

QKV_TARGET_REGEX = r"^(frame_blocks|global_blocks|camera_head\.blocks)\.\d+\.attn\.qkv$"
"""Anchored regex of the fused attention QKV linears over ``SGTiny.named_modules()`` (the
backbone's and, where the architecture has one, the camera head's)."""

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_DEFAULT_FOCAL_OVER_WIDTH = 1.0 / (2.0 * math.tan(math.radians(60.0) / 2.0))
"""Initial ``fx / W`` of the camera head: a 60 degree horizontal field of view."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SGTinyConfig(StageConfig):
    """Architecture of sg-tiny (the shipped weights use the defaults)."""

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "default": {},
        # a few-thousand-parameter network for fast unit tests
        "micro": {
            "dim": 32,
            "depth": 1,
            "heads": 2,
            "n_registers": 1,
            "stem_channels": (8, 16, 16),
            "decoder_out": 8,
            "match_dim": 16,
            "fine_dim": 8,
        },
    }

    image_width: int = 128
    """Training / default input width in pixels (the adapter resizes the long side to it)."""
    image_height: int = 96
    """Training / default input height in pixels."""
    patch_size: int = 16
    """Stem stride; a power of two >= 8."""
    stem_channels: tuple[int, ...] = (32, 64, 128)
    """Channels of the stem's stride-2 convolutions before the last one (``log2(patch) - 1`` entries)."""
    dim: int = 128
    """Token width of the transformer."""
    depth: int = 3
    """Number of (frame, global) attention block pairs."""
    heads: int = 4
    """Attention heads per block (``dim`` must be divisible by it)."""
    mlp_ratio: float = 4.0
    """Hidden width of each block's MLP, as a multiple of ``dim``."""
    n_registers: int = 2
    """Register tokens per view (besides the camera token), as in VGGT."""
    decoder_out: int = 16
    """Channels of the depth head's last full-resolution layer."""
    match_dim: int = 64
    """Width of the cell descriptors correlated between every pair of views."""
    fine_dim: int = 32
    """Width of the stride ``patch_size / 4`` descriptors of the local match refinement (0: no refinement)."""
    fine_sigma_cells: float = 0.5
    """Width (standard deviation, in ``patch_size / 2`` cells) of the refinement's prior around each coarse match."""
    camera_head_depth: int = 0
    """Attention blocks of the camera head (:class:`CameraHead`), which regresses a per-view SE(3)
    and log-focal correction of the solved cameras from the camera tokens (0: no head; cameras as
    solved, the focal from ``focal_head`` alone)."""

    def validate(self) -> None:
        p = self.patch_size
        if p < 8 or p & (p - 1):
            raise ConfigError(f"SGTinyConfig.patch_size must be a power of two >= 8, got {p}")
        if len(self.stem_channels) != int(math.log2(p)) - 1:
            raise ConfigError(
                f"SGTinyConfig.stem_channels needs log2(patch_size) - 1 = {int(math.log2(p)) - 1} entries"
            )
        if self.image_width % p or self.image_height % p:
            raise ConfigError(
                f"SGTinyConfig image size {self.image_width}x{self.image_height} must be divisible by {p}"
            )
        if self.dim % self.heads or (self.dim // self.heads) % 2:
            raise ConfigError(f"SGTinyConfig.dim {self.dim} must split into {self.heads} heads of even width")
        if self.dim % 4:
            raise ConfigError("SGTinyConfig.dim must be divisible by 4 (2D sine-cosine position codes)")
        if self.depth < 1 or self.n_registers < 0 or self.mlp_ratio <= 0 or self.decoder_out < 1 or self.match_dim < 1:
            raise ConfigError(
                "SGTinyConfig: depth >= 1, n_registers >= 0, mlp_ratio > 0 and decoder_out >= 1 are required"
            )
        if self.fine_dim < 0 or self.fine_sigma_cells <= 0:
            raise ConfigError("SGTinyConfig: fine_dim >= 0 (0 disables the refinement) and fine_sigma_cells > 0")
        if self.camera_head_depth < 0:
            raise ConfigError(f"SGTinyConfig.camera_head_depth must be >= 0, got {self.camera_head_depth}")


@dataclasses.dataclass(frozen=True)
class SGTinyPrediction:
    """Outputs for ``B`` clips of ``N`` views (see the module docstring for conventions)."""

    cam_from_world: torch.Tensor
    """``(B, N, 4, 4)``, view 0 exactly the identity."""
    focal_over_width: torch.Tensor
    """``(B, N)`` ``fx / W`` (> 0)."""
    depth: torch.Tensor
    """``(B, N, H, W)`` z-depth (> 0), normalised scene unit."""
    depth_conf: torch.Tensor
    """``(B, N, H, W)`` confidence (> 1)."""
    match_logits: torch.Tensor
    """``(B, N, N, P, P)``: ``[b, i, j, p, q]`` logits of cell ``p`` of view ``i`` (a row-major
    grid of ``patch_size / 2`` pixel cells) seeing the same surface point as cell ``q`` of view ``j``."""
    match_uv: torch.Tensor
    """``(B, N, N, P, 2)`` sub-cell matched pixel of each cell of view ``i`` in view ``j``."""
    match_weight: torch.Tensor
    """``(B, N, N, P)`` weight of each match in the camera solver (0 on the diagonal ``i = j``)."""


@dataclasses.dataclass(frozen=True)
class CameraHeadInputs:
    """What :class:`CameraHead` reads: ``camera_tokens (B, N, D)`` (the final, normalised camera
    tokens), ``cam_from_world (B, N, 4, 4)`` float64 as solved, ``log_focal (B, N)`` of the focal head."""

    camera_tokens: torch.Tensor
    cam_from_world: torch.Tensor
    log_focal: torch.Tensor


def intrinsics_from_focal(
    focal_over_width: torch.Tensor, height: int, width: int, *, fy_over_fx: float | torch.Tensor = 1.0
) -> torch.Tensor:
    """``(*B, 3, 3)`` ``K`` with ``fx = focal_over_width * W``, ``fy = fy_over_fx * fx`` (a float or a
    tensor broadcasting with ``(*B,)``) and the principal point at the centre ``((W - 1) / 2, (H - 1) / 2)``."""
    fx = focal_over_width * width
    cx = torch.full_like(fx, (width - 1) / 2.0)
    cy = torch.full_like(fx, (height - 1) / 2.0)
    return intrinsics_from_params(fx, fx * fy_over_fx, cx, cy)


class Attention(nn.Module):
    """Multi-head self-attention with one fused ``qkv`` linear."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, T, D) -> (B, T, D)``."""
        b, t, d = x.shape
        q, k, v = self.qkv(x).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    """Pre-norm transformer block."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        hidden = round(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class CameraHead(nn.Module):
    """Per-view camera corrections regressed from the camera tokens, as VGGT regresses cameras.

    Each view's final camera token plus an embedding of its solved pose relative to view 0
    (rotation in the 6D form, translation; detached) pass ``depth`` pre-norm attention blocks
    across the views (fused ``qkv``: LoRA targets), then an MLP gives ``(omega, tau, dlogf)``:
    an axis-angle rotation and a translation applied in the camera frame, ``cam_from_world <-
    [exp(omega) | tau] @ cam_from_world``, and a log-focal offset. The last layer starts at zero,
    so a new head leaves the model's cameras as solved.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, depth: int) -> None:
        super().__init__()
        self.pose_embed = nn.Linear(9, dim)
        self.blocks = nn.ModuleList([Block(dim, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 7))
        last = self.out[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, camera_tokens: torch.Tensor, cam_from_world: torch.Tensor) -> torch.Tensor:
        """``(B, N, D)`` tokens and ``(B, N, 4, 4)`` solved poses (view 0 the identity) -> ``(B, N, 7)``."""
        pose = cam_from_world.detach().to(camera_tokens.dtype)
        code = torch.cat([pose[..., :3, 0], pose[..., :3, 1], pose[..., :3, 3]], dim=-1)
        x = camera_tokens + self.pose_embed(code)
        for block in self.blocks:
            x = block(x)
        return self.out(self.norm(x))


def apply_camera_correction(cam_from_world: torch.Tensor, correction: torch.Tensor) -> torch.Tensor:
    """``[exp(omega) | tau] @ cam_from_world`` for views ``1..N-1`` (view 0 stays the world frame).

    Args:
        cam_from_world: ``(B, N, 4, 4)``; correction: ``(B, N, >= 6)`` with ``omega, tau`` first.
    """
    b, n = cam_from_world.shape[:2]
    corr = correction[..., :6].to(cam_from_world.dtype)
    delta = torch.eye(4, dtype=cam_from_world.dtype, device=cam_from_world.device).repeat(b, n, 1, 1)
    moved = torch.cat([axis_angle_to_rotmat(corr[..., :3]), corr[..., 3:6, None]], dim=-1)
    keep = torch.zeros(n, dtype=torch.bool, device=cam_from_world.device)
    keep[0] = True
    delta = torch.cat([torch.where(keep[None, :, None, None], delta[..., :3, :], moved), delta[..., 3:, :]], dim=-2)
    return delta @ cam_from_world


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.GELU())


def sincos_position_codes(
    grid_h: int, grid_w: int, dim: int, *, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """``(grid_h * grid_w, dim)`` fixed 2D sine-cosine codes (half the channels per axis), row-major."""
    quarter = dim // 4
    freq = 1.0 / (100.0 ** (torch.arange(quarter, dtype=torch.float64) / quarter))
    ys, xs = torch.meshgrid(
        torch.arange(grid_h, dtype=torch.float64), torch.arange(grid_w, dtype=torch.float64), indexing="ij"
    )
    ay = ys.reshape(-1, 1) * freq
    ax = xs.reshape(-1, 1) * freq
    codes = torch.cat([ay.sin(), ay.cos(), ax.sin(), ax.cos()], dim=1)
    return codes.to(dtype=dtype, device=device)


def cell_grid(
    gh: int, gw: int, cell: int, *, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(P, 2)`` integer ``(row, col)`` and ``(P, 2)`` representative pixels ``(u, v)`` of a
    ``gh x gw`` grid of ``cell``-pixel cells, row-major.

    A cell stands for its pixel ``(cell * col + cell // 2, cell * row + cell // 2)``: an integer
    pixel, so the GT depth and correspondences of training (:func:`~.data.pair_cell_labels`)
    refer to exactly the point the solver lifts and matches.
    """
    rows, cols = torch.meshgrid(torch.arange(gh, device=device), torch.arange(gw, device=device), indexing="ij")
    rc = torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=-1)
    uv = (rc.flip(-1) * cell + cell // 2).to(dtype)
    return rc, uv


def soft_correspondences(
    logits: torch.Tensor, cell_rc: torch.Tensor, cell_uv: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sub-cell matches and their weights from all-pairs match logits.

    Each cell's match is the probability-weighted mean position over the 3 x 3 cells around its
    most likely cell (a local soft-argmax: precise, and not pulled toward the image centre by a
    second mode). Its weight is the probability mass in that window, zeroed unless the match is
    mutual (matching back from the matched cell lands within one cell of the start).

    Args:
        logits: ``(B, N, N, P, P)``: ``[b, i, j, p, q]`` scores cell ``p`` of view ``i`` against
            cell ``q`` of view ``j``. cell_rc: ``(P, 2)`` int grid positions; cell_uv: ``(P, 2)`` pixels.

    Returns:
        ``uv (B, N, N, P, 2)`` matched pixels in view ``j``; ``weight (B, N, N, P)`` in [0, 1].
    """
    prob = logits.softmax(dim=-1)
    best = prob.argmax(dim=-1)  # (B, N, N, P)
    near = (cell_rc[best][..., None, :] - cell_rc).abs().amax(dim=-1) <= 1  # (B, N, N, P, P)
    local = prob * near
    mass = local.sum(dim=-1)
    uv = (local @ cell_uv) / mass.clamp_min(1e-12)[..., None]
    back = torch.gather(best.transpose(1, 2), -1, best)  # the match of the match
    mutual = (cell_rc[back] - cell_rc).abs().amax(dim=-1) <= 1
    return uv, mass * mutual


def refine_matches(
    fine: torch.Tensor,
    cell_uv: torch.Tensor,
    match_uv: torch.Tensor,
    log_scale: torch.Tensor,
    *,
    sigma_px: float,
    height: int,
    width: int,
) -> torch.Tensor:
    """Move each coarse match to the soft-argmax of a finer correlation around it.

    Cell ``p`` of view ``i`` is described by ``fine[i]`` sampled (bilinearly) at its pixel and
    correlated with every position of ``fine[j]``; a Gaussian prior of ``sigma_px`` around the
    coarse match ``match_uv[i, j, p]`` is added to the logits, and the match becomes the
    probability-weighted mean position. With uninformative (near-constant) descriptors the mean is
    the coarse match itself, so a freshly initialised head starts as (nearly) the identity, and the
    prior keeps the result differentiable in the coarse match.

    Args:
        fine: ``(B, N, C, h, w)`` descriptor maps covering the ``height x width`` image on a
            regular grid (stride ``height / h``). cell_uv: ``(P, 2)`` the cells' pixels;
            match_uv: ``(B, N, N, P, 2)`` coarse matches; log_scale: scalar log temperature.

    Returns:
        ``(B, N, N, P, 2)`` refined matched pixels (centre-origin).
    """
    b, n, c, h, w = fine.shape
    p = cell_uv.shape[0]
    maps = F.normalize(fine, dim=2)
    grid = (cell_uv + 0.5) * torch.tensor([2.0 / width, 2.0 / height], dtype=cell_uv.dtype, device=cell_uv.device) - 1
    query = F.grid_sample(
        maps.reshape(b * n, c, h, w), grid.to(maps.dtype).expand(b * n, p, 2)[:, :, None], align_corners=False
    )  # (B*N, C, P, 1)
    query = F.normalize(query[..., 0], dim=1).reshape(b, n, c, p)
    stride_v, stride_u = height / h, width / w
    vs = (torch.arange(h, dtype=match_uv.dtype, device=match_uv.device) + 0.5) * stride_v - 0.5
    us = (torch.arange(w, dtype=match_uv.dtype, device=match_uv.device) + 0.5) * stride_u - 0.5
    pos = torch.stack(torch.meshgrid(us, vs, indexing="xy"), dim=-1).reshape(-1, 2)  # (Q, 2) row-major (u, v)
    # logits - |pos - match|^2 / (2 sigma^2) up to a per-row constant, as one product of augmented
    # vectors: [scale q, match / sigma^2, 1] . [f, pos, -|pos|^2 / (2 sigma^2)]
    inv_var = 1.0 / sigma_px**2
    q_aug = torch.cat(
        [
            (log_scale.exp() * query).transpose(-1, -2)[:, :, None].expand(b, n, n, p, c),
            match_uv.to(query.dtype) * inv_var,
            torch.ones_like(match_uv[..., :1], dtype=query.dtype),
        ],
        dim=-1,
    )  # (B, N, N, P, C + 3)
    pos = pos.to(query.dtype)
    k_aug = torch.cat(
        [maps.flatten(3), pos.T.expand(b, n, 2, h * w), (-0.5 * inv_var * (pos**2).sum(-1)).expand(b, n, 1, h * w)],
        dim=2,
    )  # (B, N, C + 3, Q)
    logits = q_aug @ k_aug[:, None]  # (B, N, N, P, Q)
    return logits.softmax(dim=-1) @ pos


class SGTiny(nn.Module):
    """The sg-tiny network; :meth:`forward` maps ``(B, N, 3, H, W)`` RGB in [0, 1] to a prediction."""

    def __init__(self, config: SGTinyConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        chans = (3, *c.stem_channels)
        self.stem = nn.ModuleList([_conv(chans[i], chans[i + 1], stride=2) for i in range(len(c.stem_channels))])
        self.patch_proj = nn.Conv2d(chans[-1], c.dim, 3, stride=2, padding=1)
        self.patch_norm = nn.LayerNorm(c.dim)
        # row 0: the reference view; row 1: every other view
        self.camera_tokens = nn.Parameter(0.02 * torch.randn(2, 1, c.dim))
        self.register_tokens = nn.Parameter(0.02 * torch.randn(2, c.n_registers, c.dim))
        self.frame_blocks = nn.ModuleList([Block(c.dim, c.heads, c.mlp_ratio) for _ in range(c.depth)])
        self.global_blocks = nn.ModuleList([Block(c.dim, c.heads, c.mlp_ratio) for _ in range(c.depth)])
        self.norm = nn.LayerNorm(c.dim)
        # correspondences: descriptors on the stem's stride p/2 grid (local detail) fused with the
        # upsampled patch tokens (multi-view context), correlated between every pair of views
        self.match_head = nn.Sequential(
            nn.Conv2d(c.stem_channels[-1] + c.dim, c.dim, 1), nn.GELU(), nn.Conv2d(c.dim, c.match_dim, 1)
        )
        self.match_log_scale = nn.Parameter(torch.tensor(math.log(20.0)))
        if c.fine_dim:
            fine_in = (3, *c.stem_channels)[-2] + c.match_dim
            self.fine_head = nn.Sequential(
                nn.Conv2d(fine_in, 2 * c.fine_dim, 3, padding=1), nn.GELU(), nn.Conv2d(2 * c.fine_dim, c.fine_dim, 1)
            )
            self.fine_log_scale = nn.Parameter(torch.tensor(math.log(10.0)))
        self.focal_head = nn.Sequential(nn.Linear(c.dim, c.dim), nn.GELU(), nn.Linear(c.dim, 1))
        if c.camera_head_depth:
            self.camera_head = CameraHead(c.dim, c.heads, c.mlp_ratio, c.camera_head_depth)
        # depth decoder: from the token grid up through the stem levels down to 1/4 resolution,
        # then a learned 4x4 sub-pixel layer (pixel shuffle) to full resolution
        skips = tuple(reversed(c.stem_channels[1:]))
        self.decoder_in = _conv(c.dim, skips[0])
        ups, fuse = [], []
        ch = skips[0]
        for s in skips:
            ups.append(nn.ConvTranspose2d(ch, s, 2, stride=2))
            fuse.append(_conv(2 * s, s))
            ch = s
        self.decoder_up = nn.ModuleList(ups)
        self.decoder_fuse = nn.ModuleList(fuse)
        self.depth_out = nn.Sequential(
            _conv(ch, c.decoder_out), nn.Conv2d(c.decoder_out, 2 * 16, 1), nn.PixelShuffle(4)
        )
        self.register_buffer("image_mean", torch.tensor(_IMAGENET_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(_IMAGENET_STD).reshape(1, 3, 1, 1), persistent=False)
        self._init_heads()

    def _init_heads(self) -> None:
        last = self.focal_head[-1]
        assert isinstance(last, nn.Linear)
        nn.init.normal_(last.weight, std=1e-3)
        with torch.no_grad():
            last.bias.fill_(math.log(_DEFAULT_FOCAL_OVER_WIDTH))
        out = self.depth_out[-2]
        assert isinstance(out, nn.Conv2d)
        nn.init.normal_(out.weight, std=1e-3)
        nn.init.zeros_(out.bias)
        if self.config.fine_dim:
            # nearly constant descriptors: near-uniform correlations, so a fresh refinement (e.g.
            # in a warm start) barely moves the matches, yet the gradient is not zero
            fine_out = self.fine_head[-1]
            assert isinstance(fine_out, nn.Conv2d)
            nn.init.normal_(fine_out.weight, std=1e-3)
            nn.init.normal_(fine_out.bias, std=1.0)

    def forward(self, images: torch.Tensor) -> SGTinyPrediction:
        """Predict poses, focal lengths, depth and confidence.

        Args:
            images: ``(B, N, 3, H, W)`` RGB in [0, 1], ``N >= 1``, ``H, W`` divisible by the patch size.
        """
        pred, head_inputs = self.forward_solved(images)
        return self.apply_camera_head(pred, head_inputs)

    def apply_camera_head(self, pred: SGTinyPrediction, inputs: CameraHeadInputs) -> SGTinyPrediction:
        """``pred`` with the camera head's corrections (unchanged without a head)."""
        if not self.config.camera_head_depth:
            return pred
        correction = self.camera_head(inputs.camera_tokens, inputs.cam_from_world)
        cam_from_world = apply_camera_correction(inputs.cam_from_world, correction)
        return dataclasses.replace(
            pred,
            cam_from_world=cam_from_world.to(pred.depth.dtype),
            focal_over_width=(inputs.log_focal + correction[..., 6]).exp(),
        )

    def forward_solved(self, images: torch.Tensor) -> tuple[SGTinyPrediction, CameraHeadInputs]:
        """The prediction with the cameras as solved (no camera head) and the camera head's inputs."""
        c = self.config
        if images.ndim != 5 or images.shape[2] != 3:
            raise ShapeError(f"images must be (B, N, 3, H, W), got {tuple(images.shape)}")
        b, n, _, h, w = images.shape
        if h % c.patch_size or w % c.patch_size or n < 1:
            raise ShapeError(f"image size {h}x{w} must be divisible by the patch size {c.patch_size} (N >= 1)")
        x = (images.reshape(b * n, 3, h, w) - self.image_mean) / self.image_std
        skips = []
        for layer in self.stem:
            x = layer(x)
            skips.append(x)
        grid = self.patch_proj(x)
        gh, gw = grid.shape[-2:]
        patches = self.patch_norm(grid.flatten(2).transpose(1, 2))
        patches = patches + sincos_position_codes(gh, gw, c.dim, dtype=patches.dtype, device=patches.device)

        is_other = torch.ones(n, dtype=torch.long, device=images.device)
        is_other[0] = 0
        special = torch.cat([self.camera_tokens[is_other], self.register_tokens[is_other]], dim=1)  # (N, 1+R, D)
        special = special[None].expand(b, -1, -1, -1).reshape(b * n, 1 + c.n_registers, c.dim)
        tokens = torch.cat([special, patches], dim=1)
        t = tokens.shape[1]
        for frame_block, global_block in zip(self.frame_blocks, self.global_blocks, strict=True):
            tokens = frame_block(tokens)
            tokens = global_block(tokens.reshape(b, n * t, c.dim)).reshape(b * n, t, c.dim)
        tokens = self.norm(tokens)

        patch_tokens = tokens[:, 1 + c.n_registers :]
        y = self.decoder_in(patch_tokens.transpose(1, 2).reshape(b * n, c.dim, gh, gw))
        for up, fuse, skip in zip(self.decoder_up, self.decoder_fuse, reversed(skips[1:]), strict=True):
            y = fuse(torch.cat([up(y), skip], dim=1))
        raw = self.depth_out(y).reshape(b, n, 2, h, w)
        log_focal = self.focal_head(tokens[:, 0]).reshape(b, n)

        fine = skips[-1]  # (B*N, C, 2 gh, 2 gw): stride p / 2
        fused = torch.cat(
            [fine, F.interpolate(patch_tokens.transpose(1, 2).reshape(b * n, c.dim, gh, gw), scale_factor=2.0)], 1
        )
        coarse = self.match_head(fused)  # (B*N, M, 2 gh, 2 gw)
        desc = F.normalize(coarse.flatten(2), dim=1)  # (B*N, M, P)
        desc = desc.reshape(b, n, c.match_dim, -1).transpose(-1, -2)  # (B, N, P, M)
        match_logits = self.match_log_scale.exp() * torch.einsum("bipm,bjqm->bijpq", desc, desc)
        cell = c.patch_size // 2
        cell_rc, cell_uv = cell_grid(2 * gh, 2 * gw, cell, dtype=desc.dtype, device=desc.device)
        match_uv, match_weight = soft_correspondences(match_logits, cell_rc, cell_uv)
        if c.fine_dim:
            fine_skip = skips[-2]  # stride p / 4 (the stem has >= 2 levels)
            fine_desc = self.fine_head(torch.cat([fine_skip, F.interpolate(coarse, size=fine_skip.shape[-2:])], 1))
            match_uv = refine_matches(
                fine_desc.reshape(b, n, *fine_desc.shape[1:]),
                cell_uv,
                match_uv,
                self.fine_log_scale,
                sigma_px=c.fine_sigma_cells * cell,
                height=h,
                width=w,
            )
        eye_n = torch.eye(n, dtype=torch.bool, device=desc.device)
        match_weight = match_weight.masked_fill(eye_n[None, :, :, None], 0.0)

        cam_from_world, view_scale = self._solve_cameras(
            raw[:, :, 0], log_focal.exp(), cell_uv, match_uv, match_weight
        )
        pred = SGTinyPrediction(
            cam_from_world=cam_from_world.to(raw.dtype),
            focal_over_width=log_focal.exp(),
            depth=torch.exp(raw[:, :, 0]) / view_scale.to(raw.dtype)[..., None, None],
            depth_conf=1.0 + torch.exp(raw[:, :, 1]),
            match_logits=match_logits,
            match_uv=match_uv,
            match_weight=match_weight,
        )
        return pred, CameraHeadInputs(
            camera_tokens=tokens[:, 0].reshape(b, n, c.dim), cam_from_world=cam_from_world, log_focal=log_focal
        )

    def _solve_cameras(
        self,
        log_depth: torch.Tensor,
        focal_over_width: torch.Tensor,
        cell_uv: torch.Tensor,
        match_uv: torch.Tensor,
        match_weight: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Poses and per-view depth scales from depth + correspondences (:mod:`.solver`), in float64.

        Args:
            log_depth: ``(B, N, H, W)``; focal_over_width: ``(B, N)``; cell_uv: ``(P, 2)``;
            match_uv: ``(B, N, N, P, 2)``; match_weight: ``(B, N, N, P)``.
        """
        b, n, h, w = log_depth.shape
        p = cell_uv.shape[0]
        f64 = torch.float64
        K = intrinsics_from_focal(focal_over_width.to(f64), h, w)  # (B, N, 3, 3)

        def lift(uv: torch.Tensor, src_view_log_depth: torch.Tensor, K_view: torch.Tensor) -> torch.Tensor:
            # uv (B, V, Q, 2) pixels of view v, depth map (B, V, H, W) -> (B, V, Q, 3) camera points
            scale = torch.tensor([2.0 / (w - 1), 2.0 / (h - 1)], dtype=uv.dtype, device=uv.device)
            grid = (uv * scale - 1.0).reshape(b * n, -1, 1, 2)
            z = (
                F.grid_sample(
                    src_view_log_depth.reshape(b * n, 1, h, w), grid.to(src_view_log_depth.dtype), align_corners=True
                )
                .reshape(b, n, -1)
                .exp()
                .to(f64)
            )
            return unproject_pixels(uv.to(f64), z, K_view)

        own = lift(cell_uv.expand(b, n, p, 2), log_depth, K)  # (B, N, P, 3)
        # the matches of view i's cells in view j, grouped by j to sample j's depth
        by_j = match_uv.transpose(1, 2).reshape(b, n, n * p, 2)
        matched = lift(by_j, log_depth, K).reshape(b, n, n, p, 3).transpose(1, 2)  # [b, i, j]: view j's frame
        dst = own[:, :, None].expand(b, n, n, p, 3)
        weight = match_weight.to(f64)
        s, R, t, w_3d = robust_pair_sim3(matched, dst, weight)
        R, t, w_final = refine_pair_reprojection(
            matched,
            cell_uv.to(f64).expand(b, n, n, p, 2),
            K[:, :, None].expand(b, n, n, 3, 3),
            R,
            t / s[..., None],
            w_3d,
        )
        support = w_final.sum(dim=-1)
        T, view_scale, _ = chain_poses(*symmetrize_pair_fits(s, R, t, support), support)
        return T, view_scale

    def intrinsics(self, pred: SGTinyPrediction, height: int, width: int) -> torch.Tensor:
        """``(B, N, 3, 3)`` ``K`` of a prediction for square pixels at ``height x width``."""
        return intrinsics_from_focal(pred.focal_over_width, height, width)
