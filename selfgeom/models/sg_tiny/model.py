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
- Correspondence to the reference: each patch of view ``n`` is softly matched to view 0's
  patches twice, with learned descriptors from the final patch tokens (``match_logits``,
  supervised with GT correspondences in training) and with a fixed normalised cross-correlation
  of blurred RGB windows (useful from the first step); a set encoder pools (position, own
  predicted log-depth, and per matcher: matched position, flow, matched reference log-depth,
  match confidence) over the patches. The depth cues are detached: pose gradients do not reach
  the depth head through them.
- Camera head: an MLP on each view's final camera token and that pooled flow code gives a 6D
  rotation (residual on the identity), a translation and ``log(fx / W)``. Depth head: a U-Net style decoder from the patch
  tokens back to ``H x W``, with ``depth = exp(.)`` and ``conf = 1 + exp(.)``.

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
from selfgeom.geometry.camera import intrinsics_from_params
from selfgeom.geometry.so3 import rotation_6d_to_rotmat
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = ["QKV_TARGET_REGEX", "SGTiny", "SGTinyConfig", "SGTinyPrediction", "intrinsics_from_focal"]

QKV_TARGET_REGEX = r"^(frame_blocks|global_blocks)\.\d+\.attn\.qkv$"
"""Anchored regex of the fused attention QKV linears over ``SGTiny.named_modules()``."""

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
        },
    }

    image_width: int = 128
    """Training / default input width in pixels (the adapter resizes the long side to it)."""
    image_height: int = 96
    patch_size: int = 16
    """Stem stride; a power of two >= 8."""
    stem_channels: tuple[int, ...] = (32, 64, 128)
    """Channels of the stem's stride-2 convolutions before the last one (``log2(patch) - 1`` entries)."""
    dim: int = 128
    depth: int = 3
    """Number of (frame, global) attention block pairs."""
    heads: int = 4
    mlp_ratio: float = 4.0
    n_registers: int = 2
    decoder_out: int = 16
    """Channels of the depth head's last full-resolution layer."""
    match_dim: int = 64
    """Width of the patch descriptors correlated with the reference view (camera head input)."""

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
    """``(B, N, P, P)``: for each of view ``n``'s ``P`` patches (row-major grid), logits over the
    reference view's patches being the same surface point (trained with GT correspondences)."""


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


_APPEARANCE_TEMPERATURE = 20.0
"""Scale of the fixed appearance correlation (normalised cross-correlation in [-1, 1]) logits."""


def _appearance_correlation(images: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Fixed (not learned) normalised cross-correlation of every patch with the reference view's.

    The descriptor of a patch is the RGB of a ``2p x 2p`` window centred on it, block-averaged to
    ``8 x 8`` (tolerant to shifts of a few pixels), zero-mean per channel and unit-norm.

    Args:
        images: ``(B, N, 3, H, W)`` RGB in [0, 1].

    Returns:
        ``(B, N, P, P)`` NCC in [-1, 1].
    """
    b, n, _, h, w = images.shape
    small = F.avg_pool2d(images.reshape(b * n, 3, h, w), patch_size // 4)  # (B*N, 3, 4 gh, 4 gw)
    windows = F.unfold(small, kernel_size=8, stride=4, padding=2).reshape(b * n, 3, 64, -1)
    windows = (windows - windows.mean(dim=2, keepdim=True)).reshape(b * n, 3 * 64, -1)
    desc = F.normalize(windows, dim=1, eps=1e-4).transpose(1, 2).reshape(b, n, -1, 3 * 64)
    return desc @ desc[:, :1].transpose(-1, -2)


def _soft_match(logits: torch.Tensor, pos: torch.Tensor, log_depth: torch.Tensor) -> torch.Tensor:
    """Per-patch match features ``(B, N, P, 6)``: expected matched reference position, flow
    (matched - own position), expected reference log-depth there and the peak probability.

    Args:
        logits: ``(B, N, P, P)`` match logits to the reference view; pos: ``(B, N, P, 2)``;
        log_depth: ``(B, N, P, 1)`` patch-mean predicted log-depth.
    """
    prob = logits.softmax(dim=-1)
    matched = prob @ torch.cat([pos[:, :1], log_depth[:, :1]], dim=-1)
    peak = prob.amax(dim=-1, keepdim=True)
    return torch.cat([matched[..., :2], matched[..., :2] - pos, matched[..., 2:], peak], dim=-1)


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
        # correspondence to the reference view: patch descriptors, a soft match per patch, and a
        # set encoder of (position, matched position, flow, match confidence) per patch
        self.match_proj = nn.Linear(c.dim, c.match_dim)
        self.match_log_scale = nn.Parameter(torch.tensor(math.log(10.0)))
        self.flow_encoder = nn.Sequential(nn.Linear(15, c.dim), nn.GELU(), nn.Linear(c.dim, c.dim))
        self.camera_head = nn.Sequential(nn.Linear(3 * c.dim, c.dim), nn.GELU(), nn.Linear(c.dim, 10))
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
        last = self.camera_head[-1]
        assert isinstance(last, nn.Linear)
        nn.init.normal_(last.weight, std=1e-3)
        with torch.no_grad():
            last.bias.zero_()
            last.bias[9] = math.log(_DEFAULT_FOCAL_OVER_WIDTH)
        out = self.depth_out[-2]
        assert isinstance(out, nn.Conv2d)
        nn.init.normal_(out.weight, std=1e-3)
        nn.init.zeros_(out.bias)

    def forward(self, images: torch.Tensor) -> SGTinyPrediction:
        """Predict poses, focal lengths, depth and confidence.

        Args:
            images: ``(B, N, 3, H, W)`` RGB in [0, 1], ``N >= 1``, ``H, W`` divisible by the patch size.
        """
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
        depth = torch.exp(raw[:, :, 0])
        patch_log_depth = F.avg_pool2d(raw[:, :, 0].detach().reshape(b * n, 1, h, w), c.patch_size)
        patch_log_depth = patch_log_depth.reshape(b, n, gh * gw, 1)
        desc = F.normalize(self.match_proj(patch_tokens), dim=-1).reshape(b, n, gh * gw, c.match_dim)
        match_logits = self.match_log_scale.exp() * desc @ desc[:, :1].transpose(-1, -2)  # (B, N, P, P)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, gh, dtype=desc.dtype, device=desc.device),
            torch.linspace(-1, 1, gw, dtype=desc.dtype, device=desc.device),
            indexing="ij",
        )
        pos = torch.stack([xs, ys], -1).reshape(gh * gw, 2).expand(b, n, -1, -1)
        fixed_logits = _APPEARANCE_TEMPERATURE * _appearance_correlation(images, c.patch_size)
        flow_in = [
            pos,
            patch_log_depth,
            _soft_match(match_logits, pos, patch_log_depth),
            _soft_match(fixed_logits, pos, patch_log_depth),
        ]
        flow_feat = self.flow_encoder(torch.cat(flow_in, dim=-1))
        flow_summary = torch.cat([flow_feat.mean(dim=2), flow_feat.amax(dim=2)], dim=-1)  # (B, N, 2D)
        cam = self.camera_head(torch.cat([tokens[:, 0].reshape(b, n, c.dim), flow_summary], dim=-1))
        identity_6d = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=cam.dtype, device=cam.device)
        R = rotation_6d_to_rotmat(cam[:, 1:, 0:6] + identity_6d)
        eye = torch.eye(3, dtype=cam.dtype, device=cam.device).expand(b, 1, 3, 3)
        R = torch.cat([eye, R], dim=1)
        trans = torch.cat([torch.zeros_like(cam[:, :1, 6:9]), cam[:, 1:, 6:9]], dim=1)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=cam.dtype, device=cam.device).expand(b, n, 1, 4)
        cam_from_world = torch.cat([torch.cat([R, trans[..., None]], dim=-1), bottom], dim=-2)

        return SGTinyPrediction(
            cam_from_world=cam_from_world,
            focal_over_width=torch.exp(cam[..., 9]),
            depth=depth,
            depth_conf=1.0 + torch.exp(raw[:, :, 1]),
            match_logits=match_logits,
        )

    def intrinsics(self, pred: SGTinyPrediction, height: int, width: int) -> torch.Tensor:
        """``(B, N, 3, 3)`` ``K`` of a prediction for square pixels at ``height x width``."""
        return intrinsics_from_focal(pred.focal_over_width, height, width)
