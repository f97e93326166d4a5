"""OpenCV SIFT with RootSIFT descriptors, nearest-neighbour matching with Lowe's ratio test.

Pixel convention: keypoints are centre-origin pixels of the original image (see
:mod:`selfgeom.matching.base`); OpenCV keypoints already are, and keypoints found on an image
resized by ``s`` map back as ``x = (x' + 0.5) / s - 0.5``. SIFT is created with
``enable_precise_upscale=True``: OpenCV's default upsampling of octave -1 shifts every keypoint by
about +0.25 px in x and y (measured on a Gaussian blob: 0.23 px), the precise one by < 0.01 px.

RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise the SIFT vector, then take the element-wise
square root, which makes it unit L2 and turns the Euclidean distance into the Hellinger kernel.

Matching rule for keypoint ``a`` of view ``i``: its nearest neighbour ``b`` in view ``j`` is kept
when ``d1 <= ratio * d2`` (``d1``, ``d2``: distances to the first and second neighbour) and, with
``mutual``, when ``a`` is also the nearest neighbour of ``b`` in view ``i``. Score ``1 - d1 / d2``.
The keypoint budget keeps the ``max_keypoints`` strongest responses (stable order on ties), so the
result is deterministic.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from selfgeom.errors import ConfigError
from selfgeom.matching.base import (
    Matcher,
    MatcherConfig,
    ViewFeatures,
    resize_for_extraction,
    to_original_px,
)

logger = logging.getLogger(__name__)

__all__ = ["SiftMatcher", "detect_sift", "match_descriptors", "rootsift"]

_ROW_CHUNK = 2048


def rootsift(descriptors: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """RootSIFT of ``(K, 128)`` SIFT descriptors: ``sqrt(d / |d|_1)`` (unit L2 norm), float32."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), eps)
    return np.sqrt(d)


def detect_sift(
    image_gray: np.ndarray, max_keypoints: int, image_scale: float = 1.0, contrast_threshold: float = 0.02
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Detect SIFT keypoints on a uint8 gray image resized by ``image_scale``
    (``contrast_threshold``: OpenCV's ``contrastThreshold``).

    Returns, for the ``max_keypoints`` strongest responses: ``keypoints_px`` ``(K, 2)`` float32 in
    original-image pixels, ``responses`` ``(K,)``, ``descriptors`` ``(K, 128)`` float32 RootSIFT,
    ``sigma_px`` ``(K,)`` the detection scale in original pixels (OpenCV's ``size`` is twice the
    scale-space sigma), and ``ori_rad`` ``(K,)`` the orientation in the image frame (x right,
    y down), wrapped to ``(-pi, pi]``.
    """
    small, s_xy = resize_for_extraction(image_gray, image_scale)
    keypoints, descriptors = cv2.SIFT_create(
        contrastThreshold=contrast_threshold, enable_precise_upscale=True
    ).detectAndCompute(small, None)
    if descriptors is None or len(keypoints) == 0:
        z = np.zeros(0, np.float32)
        return np.zeros((0, 2), np.float32), z, np.zeros((0, 128), np.float32), z, z
    resp = np.array([k.response for k in keypoints], dtype=np.float32)
    order = np.argsort(-resp, kind="stable")[:max_keypoints]
    xy = np.array([keypoints[k].pt for k in order], dtype=np.float32)
    size = np.array([keypoints[k].size for k in order], dtype=np.float64)
    angle = np.deg2rad(np.array([keypoints[k].angle for k in order], dtype=np.float64))
    angle = np.where(angle > np.pi, angle - 2.0 * np.pi, angle)
    sigma = 0.5 * size / np.sqrt(s_xy[0] * s_xy[1])
    return (
        to_original_px(xy, s_xy),
        resp[order],
        rootsift(descriptors[order]),
        sigma.astype(np.float32),
        angle.astype(np.float32),
    )


def match_descriptors(
    desc_i: torch.Tensor, desc_j: torch.Tensor, *, ratio: float, mutual: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ratio-test (and mutual) nearest neighbours of unit-norm descriptors.

    Args:
        desc_i: ``(Ki, D)``; desc_j: ``(Kj, D)``, both unit L2 norm.

    Returns:
        ``idx_i``, ``idx_j`` ``(M,)`` int64 and ``scores`` ``(M,)`` = ``1 - d1 / d2``. With a
        single candidate in ``j`` the ratio test cannot run and its score is 1.
    """
    ki, kj = desc_i.shape[0], desc_j.shape[0]
    dev = desc_i.device
    if ki == 0 or kj == 0:
        e = torch.zeros(0, dtype=torch.int64, device=dev)
        return e, e, torch.zeros(0, dtype=desc_i.dtype, device=dev)
    k = min(2, kj)
    best_sim = torch.empty(ki, k, dtype=desc_i.dtype, device=dev)
    best_idx = torch.empty(ki, k, dtype=torch.int64, device=dev)
    col_max = torch.full((kj,), -torch.inf, dtype=desc_i.dtype, device=dev)
    col_arg = torch.zeros(kj, dtype=torch.int64, device=dev)
    for start in range(0, ki, _ROW_CHUNK):
        sim = desc_i[start : start + _ROW_CHUNK] @ desc_j.T
        vals, idx = sim.topk(k, dim=1)
        best_sim[start : start + sim.shape[0]] = vals
        best_idx[start : start + sim.shape[0]] = idx
        cmax, carg = sim.max(dim=0)
        better = cmax > col_max  # strict: the first row wins ties, as a full argmax would
        col_max = torch.where(better, cmax, col_max)
        col_arg = torch.where(better, carg + start, col_arg)
    dist = torch.sqrt(torch.clamp(2.0 - 2.0 * best_sim, min=0.0))
    nn = best_idx[:, 0]
    rows = torch.arange(ki, device=dev)
    if k == 2:
        keep = dist[:, 0] <= ratio * dist[:, 1]
        score = 1.0 - dist[:, 0] / dist[:, 1].clamp_min(1e-12)
    else:
        keep = torch.ones(ki, dtype=torch.bool, device=dev)
        score = torch.ones(ki, dtype=desc_i.dtype, device=dev)
    if mutual:
        keep &= col_arg[nn] == rows
    return rows[keep], nn[keep], score[keep].clamp(0.0, 1.0)


class SiftMatcher(Matcher):
    """The ``sift`` backend (CPU): OpenCV SIFT + RootSIFT, ratio test and mutual check."""

    def __init__(self, config: MatcherConfig) -> None:
        if config.backend == "auto":
            config = config.concrete("sift")
        if config.backend != "sift":
            raise ConfigError(f"SiftMatcher needs backend='sift', got {config.backend!r}")
        super().__init__(config.concrete())

    def extractor_identity(self) -> dict[str, object]:
        cfg = self.config
        return {
            "extractor": "opencv-sift-rootsift",
            "opencv": cv2.__version__,
            **{k: getattr(cfg, k) for k in ("max_keypoints", "image_scale", "max_image_side_px", "contrast_threshold")},
        }

    def _extract(self, images: Sequence[np.ndarray]) -> list[ViewFeatures]:
        cfg = self.config
        out = []
        for image in images:
            gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
            scale = cfg.extraction_scale(gray.shape[:2])
            xy, resp, desc, sigma, ori = detect_sift(gray, cfg.max_keypoints, scale, cfg.contrast_threshold)
            out.append(
                ViewFeatures(
                    keypoints_px=xy,
                    scores=resp,
                    descriptors=torch.from_numpy(desc).to(self.device),
                    image_hw=(int(image.shape[0]), int(image.shape[1])),
                    scales_px=sigma,
                    oris_rad=ori,
                )
            )
        return out

    def match_features(
        self, features: Sequence[ViewFeatures], pairs: Sequence[tuple[int, int]]
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        cfg = self.config
        out = []
        for i, j in pairs:
            a, b, s = match_descriptors(
                features[i].descriptors, features[j].descriptors, ratio=cfg.ratio, mutual=cfg.mutual
            )
            out.append(
                (a.cpu().numpy().astype(np.int32), b.cpu().numpy().astype(np.int32), s.cpu().numpy().astype(np.float32))
            )
        return out
