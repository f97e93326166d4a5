"""ALIKED inference without the dense descriptor map: kornia's network and weights, the same outputs.

kornia's ``ALIKED.forward`` builds the L2-normalised 128-channel feature map of the whole image
(the concatenation ``[x1, up2(x2), up8(x3), up32(x4)]`` of the four backbone levels, each
upsampled bilinearly with ``align_corners=True``) and then reads it only where the descriptor
head (SDDH) looks: a 3 x 3 integer-pixel patch around each keypoint and the four integer
neighbours of each of its 16 deformable samples. On a CPU building, upsampling and normalising
that map is most of the time. :func:`aliked_features` computes the same quantities with two
exact rewrites (equal up to float rounding):

1. The score head starts with a bias-free 1 x 1 convolution of the concatenation. Convolution
   and bilinear upsampling are both linear, so it equals the sum of each level's own slice of
   the convolution, upsampled: 8 channels are upsampled instead of 128.
2. The normalised map is evaluated only at the integer pixels the descriptor head reads. An
   upsampled level at pixel ``p`` of the padded image (``align_corners=True``) is the bilinear
   sample of the low-resolution level at the same normalised coordinate
   ``2 p / (size - 1) - 1``, which ``grid_sample(..., align_corners=True)`` reads directly.
   SDDH's bilinear samples (zero outside the image) are then combined from those pixels.

Detection (kornia's ``DKD``) runs unchanged on the full-resolution score map. Supported:
the pretrained configurations of kornia's :class:`~kornia.feature.ALIKED` (``conv2d=False``,
``mask=False`` descriptor heads).

Pixel convention: keypoints are kornia's (``(x, y)``, the centre of the top-left pixel at 0).
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["aliked_features"]

logger = logging.getLogger(__name__)

_PAD_TO = 32
"""kornia pads the image to multiples of 32 (replicate, centred) before the backbone."""


def _pads(h: int, w: int) -> tuple[int, int, int, int]:
    """``(left, right, top, bottom)`` replicate padding of an ``h x w`` image to multiples of 32."""
    ph = -h % _PAD_TO
    pw = -w % _PAD_TO
    return pw // 2, pw - pw // 2, ph // 2, ph - ph // 2


def _levels(model: nn.Module, image: torch.Tensor) -> list[torch.Tensor]:
    """The four gated backbone levels ``(B, dim/4, Hp/s, Wp/s)`` for ``s`` = 1, 2, 8, 32 of the padded image."""
    x1 = model.block1(image)
    x2 = model.block2(model.pool2(x1))
    x3 = model.block3(model.pool4(x2))
    x4 = model.block4(model.pool4(x3))
    convs = (model.conv1, model.conv2, model.conv3, model.conv4)
    return [model.gate(conv(x)) for conv, x in zip(convs, (x1, x2, x3, x4), strict=True)]


def _score_map(model: nn.Module, levels: list[torch.Tensor], hw_padded: tuple[int, int]) -> torch.Tensor:
    """``sigmoid(score_head(cat(upsampled levels)))`` ``(B, 1, Hp, Wp)``, upsampling the first layer's output."""
    head = model.score_head
    first = head[0]
    if not isinstance(first, nn.Conv2d) or first.kernel_size != (1, 1) or first.bias is not None:
        raise TypeError("aliked_features expects kornia's ALIKED score head (a bias-free 1x1 convolution first)")
    split = [lv.shape[1] for lv in levels]
    weights = torch.split(first.weight, split, dim=1)
    out = F.conv2d(levels[0], weights[0])
    for lv, wt in zip(levels[1:], weights[1:], strict=True):
        out = out + F.interpolate(F.conv2d(lv, wt), size=hw_padded, mode="bilinear", align_corners=True)
    for layer in head[1:]:
        out = layer(out)
    return torch.sigmoid(out)


def _features_at(
    levels: list[torch.Tensor], level0: torch.Tensor, b: int, yx_padded: torch.Tensor, hw_padded: tuple[int, int]
) -> torch.Tensor:
    """Normalised feature map ``(P, dim)`` of image ``b`` at integer pixels ``yx_padded`` ``(P, 2)`` of the
    padded image. ``level0``: image ``b``'s full-resolution level as a contiguous ``(C, Hp * Wp)``, read
    without interpolation."""
    hp, wp = hw_padded
    y, x = yx_padded[:, 0], yx_padded[:, 1]
    parts = [torch.index_select(level0, 1, y * wp + x).T]
    grid = torch.stack([2.0 * x.to(levels[0].dtype) / (wp - 1) - 1.0, 2.0 * y.to(levels[0].dtype) / (hp - 1) - 1.0], -1)
    for lv in levels[1:]:
        s = F.grid_sample(lv[b : b + 1], grid[None, None], mode="bilinear", align_corners=True)
        parts.append(s[0, :, 0].T)
    return F.normalize(torch.cat(parts, dim=1), p=2, dim=1)


def _descriptors(
    model: nn.Module,
    levels: list[torch.Tensor],
    b: int,
    keypoints: torch.Tensor,
    hw: tuple[int, int],
    pads: tuple[int, int, int, int],
    hw_padded: tuple[int, int],
) -> torch.Tensor:
    """kornia's SDDH for image ``b``: keypoints ``(N, 2)`` normalised to ``[-1, 1]`` over ``hw`` -> ``(N, dim)``."""
    sddh = model.desc_head
    if sddh.conv2d or sddh.mask:
        raise TypeError("aliked_features supports SDDH heads with conv2d=False and mask=False (the pretrained ones)")
    h, w = hw
    left, _, top, _ = pads
    ks, n_pos = sddh.kernel_size, sddh.n_pos
    wh = torch.tensor(
        [[w - 1, h - 1]], dtype=torch.promote_types(keypoints.dtype, torch.float32), device=keypoints.device
    )
    kp_wh = (keypoints / 2 + 0.5) * wh
    n = kp_wh.shape[0]
    # the ks x ks integer patch of kornia's get_patches: corner (p - ks/2 + 1) truncated, clamped to the image
    corner = (kp_wh.long() - ks / 2 + 1).long()
    corner[:, 0] = corner[:, 0].clamp(min=0, max=w - 1 - ks)
    corner[:, 1] = corner[:, 1].clamp(min=0, max=h - 1 - ks)
    r = torch.arange(ks, device=keypoints.device)
    patch_y = (corner[:, 1, None, None] + r[None, :, None]).expand(n, ks, ks)
    patch_x = (corner[:, 0, None, None] + r[None, None, :]).expand(n, ks, ks)
    patch_yx = torch.stack([patch_y.reshape(-1), patch_x.reshape(-1)], dim=-1)  # (N*ks*ks, 2), row-major (a, b)

    conv_offset, gate, conv_offset_1x1 = sddh.offset_conv
    level0 = levels[0][b].reshape(levels[0].shape[1], -1).contiguous()
    # patches first: the deformable offsets come from them; the samples' pixels are gathered after
    patch_feat = _features_at(
        levels, level0, b, patch_yx + torch.tensor([top, left], device=patch_yx.device), hw_padded
    )
    dim = patch_feat.shape[1]
    patch = patch_feat.reshape(n, ks, ks, dim).permute(0, 3, 1, 2).flatten(1)  # (N, dim*ks*ks), conv weight order
    offset = gate(F.linear(patch, conv_offset.weight.flatten(1), conv_offset.bias)[:, :, None, None]).flatten(1)
    max_offset = max(h, w) / 4.0
    offset = F.linear(offset, conv_offset_1x1.weight.flatten(1), conv_offset_1x1.bias).clamp(-max_offset, max_offset)
    offset = offset.view(n, 2, n_pos).permute(0, 2, 1)
    # SDDH maps pos to [-1, 1] and grid_sample maps it back with align_corners=True: the round trip is in the sample
    pos = kp_wh.unsqueeze(1) + offset  # (N, n_pos, 2) pixels
    pos = (((2.0 * pos / wh[None] - 1).to(patch_feat.dtype) + 1) / 2) * wh[None].to(patch_feat.dtype)
    pos = pos.reshape(-1, 2)
    x0 = torch.floor(pos[:, 0])
    y0 = torch.floor(pos[:, 1])
    fx, fy = pos[:, 0] - x0, pos[:, 1] - y0
    corners_x = torch.stack([x0, x0 + 1, x0, x0 + 1], dim=1).long()
    corners_y = torch.stack([y0, y0, y0 + 1, y0 + 1], dim=1).long()
    weights = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], dim=1)
    inside = (corners_x >= 0) & (corners_x <= w - 1) & (corners_y >= 0) & (corners_y <= h - 1)
    flat = (corners_y.clamp(0, h - 1) * w + corners_x.clamp(0, w - 1)).reshape(-1)
    uniq, inverse = torch.unique(flat, return_inverse=True)
    uniq_yx = torch.stack([uniq // w + top, uniq % w + left], dim=-1)
    pix = _features_at(levels, level0, b, uniq_yx, hw_padded)[inverse].reshape(-1, 4, dim)
    weights = torch.where(inside, weights, torch.zeros_like(weights))
    features = (pix * weights[..., None]).sum(dim=1).reshape(n, n_pos, dim)
    features = torch.selu_(F.linear(features, sddh.sf_conv.weight.flatten(1), sddh.sf_conv.bias))
    descs = features.flatten(1) @ sddh.agg_weights.flatten(0, 1)
    return F.normalize(descs, p=2.0, dim=1)


def aliked_features(model: nn.Module, images: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Keypoints, scores and descriptors of kornia's ``ALIKED.forward``, without its dense map.

    Args:
        model: a :class:`kornia.feature.ALIKED` in eval mode (its weights, NMS and budget apply).
        images: ``(B, 3, H, W)`` RGB in ``[0, 1]``, the model's dtype.

    Returns:
        Per image: keypoints ``(N, 2)`` ``(x, y)`` pixels, scores ``(N,)``, unit descriptors ``(N, dim)``.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
    _, _, h, w = images.shape
    pads = _pads(h, w)
    padded = F.pad(images, pads, mode="replicate")
    hw_padded = (int(padded.shape[-2]), int(padded.shape[-1]))
    levels = _levels(model, padded)
    left, _, top, _ = pads
    score = _score_map(model, levels, hw_padded)[..., top : top + h, left : left + w]
    keypoints, scores, _ = model.dkd(score)
    wh = torch.tensor([w - 1, h - 1], dtype=torch.promote_types(images.dtype, torch.float32), device=images.device)
    out = []
    for b, (kp, sc) in enumerate(zip(keypoints, scores, strict=True)):
        desc = _descriptors(model, levels, b, kp, (h, w), pads, hw_padded)
        out.append((wh * (kp + 1) / 2.0, sc, desc))
    return out
