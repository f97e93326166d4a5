"""GT-free inlier matches of two real images, for the tests on the real scenes."""

from __future__ import annotations

import cv2
import numpy as np
import torch


def sift_inliers(img_a: np.ndarray, img_b: np.ndarray, *, nfeatures: int) -> tuple[torch.Tensor, torch.Tensor]:
    """SIFT + ratio test + OpenCV RANSAC F (1 px, seeded): ``(uv_a, uv_b)`` float64 pixels, selected without GT."""
    sift = cv2.SIFT_create(nfeatures=nfeatures)
    ka, da = sift.detectAndCompute(img_a, None)
    kb, db = sift.detectAndCompute(img_b, None)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in (p for p in knn if len(p) == 2) if m.distance < 0.75 * n.distance]
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    keep = mask.ravel().astype(bool)
    return torch.from_numpy(pa[keep]), torch.from_numpy(pb[keep])
