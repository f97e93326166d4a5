"""Per-view feature cache: one safetensors file per (image content, extractor identity).

A view's features are a function of its pixels and of the extractor (backend, features, keypoint
budget, resolution, weights' sha256, code version: ``Matcher.extractor_identity``), so a file is
named by the sha256 of both and never goes stale; the match stage reuses it when only the pairs or
the matching settings change, or when another run or scene holds the same image. Files are
written atomically (a temporary name, then a rename), so concurrent runs may share a folder.
Delete the folder to reclaim the space.

File contents: ``keypoints_px`` ``(K, 2)``, ``scores``, ``descriptors`` ``(K, D)`` and, when the
backend has them, ``scales_px`` / ``oris_rad``, plus the backend inputs as ``net.<name>``;
the metadata holds the image size.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import uuid
from pathlib import Path

import numpy as np
import torch

from selfgeom.matching.features import ViewFeatures
from selfgeom.schemas.config import canonical_json

logger = logging.getLogger(__name__)

__all__ = ["FeatureCache", "image_digest"]

_FORMAT = "selfgeom-features-1"


def image_digest(image: np.ndarray) -> str:
    """sha256 of a uint8 image's shape and pixels."""
    h = hashlib.sha256(str(tuple(image.shape)).encode())
    h.update(np.ascontiguousarray(image).tobytes())
    return h.hexdigest()


class FeatureCache:
    """Features of ``extractor_identity`` stored under ``root`` (see the module docstring)."""

    def __init__(self, root: str | Path, extractor_identity: dict[str, object]) -> None:
        self.root = Path(root)
        self._identity = canonical_json(extractor_identity)
        self.hits = 0
        self.misses = 0

    def path(self, image: np.ndarray) -> Path:
        key = hashlib.sha256(f"{self._identity}\n{image_digest(image)}".encode()).hexdigest()
        return self.root / key[:2] / f"{key}.safetensors"

    def get(self, image: np.ndarray, device: torch.device) -> ViewFeatures | None:
        """The cached features of ``image``, or None (a missing or unreadable file is a miss)."""
        from safetensors import safe_open

        path = self.path(image)
        if not path.is_file():
            self.misses += 1
            return None
        try:
            with safe_open(str(path), framework="pt", device="cpu") as f:
                meta = f.metadata() or {}
                tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
            info = json.loads(meta["info"])
            if info.get("format") != _FORMAT or info.get("identity") != self._identity:
                raise ValueError("another format or extractor")
        except Exception as exc:  # a truncated or foreign file: recompute it
            logger.warning("feature cache: ignoring %s (%s)", path, exc)
            self.misses += 1
            return None
        self.hits += 1
        net = {k.removeprefix("net."): v.to(device) for k, v in tensors.items() if k.startswith("net.")}
        return ViewFeatures(
            keypoints_px=tensors["keypoints_px"].numpy(),
            scores=tensors["scores"].numpy(),
            descriptors=tensors["descriptors"].to(device),
            image_hw=(int(info["image_hw"][0]), int(info["image_hw"][1])),
            net=net,
            scales_px=tensors["scales_px"].numpy() if "scales_px" in tensors else None,
            oris_rad=tensors["oris_rad"].numpy() if "oris_rad" in tensors else None,
        )

    def put(self, image: np.ndarray, features: ViewFeatures) -> None:
        """Store ``features`` of ``image`` (atomically; a failed write is logged, not raised)."""
        from safetensors.torch import save_file

        path = self.path(image)
        tensors = {
            "keypoints_px": torch.from_numpy(np.ascontiguousarray(features.keypoints_px, np.float32)),
            "scores": torch.from_numpy(np.ascontiguousarray(features.scores, np.float32)),
            "descriptors": features.descriptors.detach().float().cpu().contiguous(),
            **{f"net.{k}": v.detach().cpu().contiguous() for k, v in features.net.items()},
        }
        for name in ("scales_px", "oris_rad"):
            value = getattr(features, name)
            if value is not None:
                tensors[name] = torch.from_numpy(np.ascontiguousarray(value, np.float32))
        info = {"format": _FORMAT, "identity": self._identity, "image_hw": list(features.image_hw)}
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            save_file(tensors, str(tmp), metadata={"info": json.dumps(info)})
            os.replace(tmp, path)
        except OSError as exc:
            logger.warning("feature cache: cannot write %s (%s)", path, exc)
            tmp.unlink(missing_ok=True)
