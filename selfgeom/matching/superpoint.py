"""SuperPoint (DeTone et al. 2018) for the ``lightglue`` backend, with the released weights' module names.

:func:`selfgeom.matching.weights.load_extractor` builds it and loads ``superpoint_v1.pth`` strictly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SuperPoint"]


class SuperPoint(nn.Module):
    """SuperPoint detector/descriptor (DeTone et al. 2018), module names as the released
    ``superpoint_v1.pth``. Input ``(B, 1, H, W)`` gray in ``[0, 1]``, ``H`` and ``W`` multiples of 8.

    Detection: per-pixel keypoint probability from the 65-way cell softmax (dustbin dropped),
    strict local maxima in a ``2 * nms_radius + 1`` window, ``remove_borders`` px from the valid
    image edge dropped, probability above ``detection_threshold``, strongest ``max_keypoints``.
    Descriptors are bilinear samples of the 1/8 map at ``(x - 3.5) / 8`` (a cell's centre), L2-normalised.
    """

    def __init__(self, *, nms_radius: int = 4, detection_threshold: float = 5e-4, remove_borders: int = 4) -> None:
        super().__init__()
        self.nms_radius = nms_radius
        self.detection_threshold = detection_threshold
        self.remove_borders = remove_borders
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256
        chans = [(1, c1), (c1, c1), (c1, c2), (c2, c2), (c2, c3), (c3, c3), (c3, c4), (c4, c4)]
        for name, (cin, cout) in zip(
            ("conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b"), chans, strict=True
        ):
            setattr(self, name, nn.Conv2d(cin, cout, 3, padding=1))
        self.convPa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convPb = nn.Conv2d(c5, 65, 1)
        self.convDa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convDb = nn.Conv2d(c5, 256, 1)

    def dense(self, gray: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoint probability ``(B, H, W)`` and unit descriptor map ``(B, 256, H/8, W/8)``."""
        x = gray
        for stage in range(1, 5):
            x = F.relu(getattr(self, f"conv{stage}a")(x))
            x = F.relu(getattr(self, f"conv{stage}b")(x))
            if stage < 4:
                x = F.max_pool2d(x, 2)
        prob = F.softmax(self.convPb(F.relu(self.convPa(x))), dim=1)[:, :64]
        prob = F.pixel_shuffle(prob, 8)[:, 0]
        desc = F.normalize(self.convDb(F.relu(self.convDa(x))), dim=1)
        return prob, desc

    def forward(
        self, gray: torch.Tensor, valid_hw: tuple[int, int], max_keypoints: int
    ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per image: keypoints ``(K, 2)`` (x, y) pixels, scores ``(K,)``, descriptors ``(K, 256)``;
        only the top-left ``valid_hw`` of the (padded) input is searched."""
        from kornia.geometry import subpix

        prob, desc = self.dense(gray)
        k = 2 * self.nms_radius + 1
        is_max = subpix.nms2d(prob[:, None], (k, k), mask_only=True)[:, 0]
        h, w = valid_hw
        b = self.remove_borders
        inside = torch.zeros_like(is_max)
        inside[:, b : h - b, b : w - b] = True
        keep = is_max & inside & (prob > self.detection_threshold)
        out = []
        for n in range(gray.shape[0]):
            flat = torch.nonzero(keep[n].flatten()).squeeze(1)
            scores = prob[n].flatten()[flat]
            order = torch.sort(scores, descending=True, stable=True).indices[:max_keypoints]
            flat, scores = flat[order], scores[order]
            width = prob.shape[-1]
            xy = torch.stack([flat % width, flat // width], dim=-1).to(prob.dtype)
            hc, wc = desc.shape[-2:]
            coarse = (xy - 3.5) / 8.0
            grid = torch.stack(
                [2.0 * coarse[:, 0] / max(wc - 1, 1) - 1.0, 2.0 * coarse[:, 1] / max(hc - 1, 1) - 1.0], dim=-1
            )
            d = F.grid_sample(desc[n : n + 1], grid[None, None], mode="bilinear", align_corners=True)
            out.append((xy, scores, F.normalize(d[0, :, 0].T, dim=1)))
        return out
