"""Features of one view (:class:`ViewFeatures`): what a matcher extracts and the feature cache stores.

Pixel convention: :mod:`selfgeom.matching.base` (original-image pixels, centre-origin).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

__all__ = ["ViewFeatures"]


@dataclasses.dataclass(frozen=True, eq=False)
class ViewFeatures:
    """Features of one view.

    ``keypoints_px`` ``(K, 2)`` float32 (x, y) in original-image pixels, ``scores`` ``(K,)`` float32
    detector responses, ``descriptors`` ``(K, D)`` float32 on the matcher's device; SIFT also gives
    ``scales_px`` (detection sigma, original pixels) and ``oris_rad`` (image frame). ``net`` holds
    backend inputs at the extraction resolution (LightGlue: keypoints, image size, SIFT scale and
    orientation); it is empty for the SIFT backend.
    """

    keypoints_px: np.ndarray
    scores: np.ndarray
    descriptors: torch.Tensor
    image_hw: tuple[int, int]
    net: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)
    scales_px: np.ndarray | None = None
    oris_rad: np.ndarray | None = None

    @property
    def num_keypoints(self) -> int:
        return int(self.keypoints_px.shape[0])
