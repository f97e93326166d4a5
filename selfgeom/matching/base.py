"""Matcher interface, its config, and the per-scene result with per-view and per-pair status.

Pixel convention (the whole subpackage): ``*_px`` coordinates are in pixels of the ORIGINAL image,
centre-origin: the centre of the top-left pixel is ``(0, 0)`` (OpenCV). OpenCV keypoints already
use it; a keypoint found on an image resized by ``s = new / old`` per axis maps back as
``x = (x' + 0.5) / s - 0.5`` (pixel edges map to pixel edges).

Bad input never stops a scene here: a view without keypoints, a textureless image or a pair
without matches is recorded as a status with a reason, and only a scene with fewer than
``min_pairs`` usable pairs raises :class:`TooFewMatchesError`.

Matching is an I/O boundary (images in, tables out), so results are numpy arrays; descriptors stay
torch tensors on the matcher's device.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
import torch

from selfgeom.errors import BadInputError, ConfigError
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest

logger = logging.getLogger(__name__)

__all__ = [
    "Backend",
    "FeatureType",
    "Matcher",
    "MatcherConfig",
    "PairMatches",
    "PairStatus",
    "SceneMatches",
    "TooFewMatchesError",
    "ViewFeatures",
    "ViewStatus",
    "load_image_rgb",
    "resize_for_extraction",
    "resolve_device",
    "to_original_px",
]

Backend = Literal["sift", "lightglue"]
FeatureType = Literal["superpoint", "disk", "aliked", "sift"]
ViewStatus = Literal["ok", "no_keypoints", "few_keypoints"]
"""``few_keypoints``: fewer than ``min_matches`` keypoints (a textureless or blank image)."""
PairStatus = Literal["ok", "too_few_matches", "no_matches", "no_keypoints"]
"""``ok``: at least ``min_matches`` matches; ``too_few_matches``: some, kept but not usable;
``no_matches``: zero; ``no_keypoints``: a view of the pair has none, so it was not matched."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class MatcherConfig(StageConfig):
    """Feature matching of a scene's view pairs.

    ``sift`` (default, CPU anywhere): OpenCV SIFT with RootSIFT descriptors, nearest neighbour with
    Lowe's ratio test and optional mutual check. ``lightglue``: kornia's LightGlue on SuperPoint,
    DISK, ALIKED or SIFT features, weights loaded offline only (see ``selfgeom.matching.lightglue``).
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "sift": {},
        "lightglue": {"backend": "lightglue", "features": "superpoint"},
        "lightglue_superpoint": {"backend": "lightglue", "features": "superpoint"},
        "lightglue_disk": {"backend": "lightglue", "features": "disk"},
        "lightglue_aliked": {"backend": "lightglue", "features": "aliked"},
        "lightglue_sift": {"backend": "lightglue", "features": "sift"},
    }

    backend: Backend = "sift"
    features: FeatureType = "sift"
    """Local features; the ``sift`` backend takes ``"sift"`` only."""
    max_keypoints: int = 4096
    """Keypoint budget per view (the strongest responses are kept)."""
    image_scale: float = 1.0
    """Resize factor of the images before extraction; keypoints are returned in original pixels."""
    contrast_threshold: float = 0.02
    """OpenCV SIFT ``contrastThreshold`` (SIFT features). OpenCV divides it by the 3 layers per
    octave, so 0.02 is COLMAP's default peak threshold 0.0067; OpenCV's own default 0.04 found
    30 % fewer keypoints and 0.804 instead of 0.840 precision at 2 px on synthetic indoor views."""
    ratio: float = 0.8
    """Lowe ratio test threshold on ``d1 / d2`` (``sift`` backend)."""
    mutual: bool = True
    """Keep mutual nearest neighbours only (``sift`` backend; LightGlue is mutual by design)."""
    filter_threshold: float = 0.1
    """LightGlue match-probability threshold."""
    batch_size: int = 8
    """Images / pairs per network call (``lightglue`` backend)."""
    min_matches: int = 15
    """A pair with fewer matches is recorded as ``too_few_matches`` (and a view with fewer
    keypoints as ``few_keypoints``)."""
    min_pairs: int = 1
    """A scene with fewer usable pairs fails with :class:`TooFewMatchesError`."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """``auto``: CUDA when available."""
    weights_dir: str | None = None
    """Directory searched first for matcher weights (then the torch-hub cache)."""

    def validate(self) -> None:
        if self.backend == "sift" and self.features != "sift":
            raise ConfigError(
                f"MatcherConfig: backend 'sift' extracts SIFT features, got features={self.features!r}; "
                "use backend='lightglue' for learned features"
            )
        if self.max_keypoints < 1:
            raise ConfigError(f"MatcherConfig.max_keypoints must be >= 1, got {self.max_keypoints}")
        if not 0.0 < self.image_scale <= 4.0:
            raise ConfigError(f"MatcherConfig.image_scale must be in (0, 4], got {self.image_scale}")
        if not self.contrast_threshold > 0.0:
            raise ConfigError(f"MatcherConfig.contrast_threshold must be > 0, got {self.contrast_threshold}")
        if not 0.0 < self.ratio <= 1.0:
            raise ConfigError(f"MatcherConfig.ratio must be in (0, 1], got {self.ratio}")
        if not 0.0 <= self.filter_threshold < 1.0:
            raise ConfigError(f"MatcherConfig.filter_threshold must be in [0, 1), got {self.filter_threshold}")
        if self.batch_size < 1 or self.min_matches < 1 or self.min_pairs < 0:
            raise ConfigError("MatcherConfig: batch_size and min_matches must be >= 1, min_pairs >= 0")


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


@dataclasses.dataclass(frozen=True, eq=False)
class PairMatches:
    """Matches of views ``i < j``: keypoint indices ``idx_i``, ``idx_j`` ``(M,)`` int32 and
    ``scores`` ``(M,)`` float32 in ``[0, 1]``, higher is better (SIFT: ``1 - d1/d2``; LightGlue:
    match probability)."""

    i: int
    j: int
    idx_i: np.ndarray
    idx_j: np.ndarray
    scores: np.ndarray
    status: PairStatus
    reason: str = ""

    @property
    def num_matches(self) -> int:
        return int(self.idx_i.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class SceneMatches:
    """All features and pair matches of one scene, with a status for every view and pair.

    Per view ``k``: ``keypoints_px[k]`` ``(K, 2)``, ``keypoint_scores[k]``, ``keypoint_scales_px[k]``
    and ``keypoint_oris_rad[k]`` ``(K,)`` float32 (scale and orientation NaN for detectors without).
    """

    scene: str
    view_names: tuple[str, ...]
    image_hw: tuple[tuple[int, int], ...]
    keypoints_px: tuple[np.ndarray, ...]
    keypoint_scores: tuple[np.ndarray, ...]
    keypoint_scales_px: tuple[np.ndarray, ...]
    keypoint_oris_rad: tuple[np.ndarray, ...]
    view_status: tuple[ViewStatus, ...]
    pairs: tuple[PairMatches, ...]
    config: MatcherConfig

    def pair(self, i: int, j: int) -> PairMatches:
        """The matches of views ``i`` and ``j`` (either order; returned with ``i < j``)."""
        a, b = min(i, j), max(i, j)
        for p in self.pairs:
            if p.i == a and p.j == b:
                return p
        raise KeyError(f"pair ({a}, {b}) was not matched in scene {self.scene!r}")

    def uv(self, pair: PairMatches) -> tuple[np.ndarray, np.ndarray]:
        """Matched pixels ``(uv_i, uv_j)``, each ``(M, 2)`` float32 in original-image pixels."""
        return self.keypoints_px[pair.i][pair.idx_i], self.keypoints_px[pair.j][pair.idx_j]

    def usable_pairs(self) -> list[PairMatches]:
        return [p for p in self.pairs if p.status == "ok"]

    def summary(self) -> dict[str, Any]:
        """Counts per status and the reasons of every non-ok view and pair (for the stage report)."""
        return {
            "scene": self.scene,
            "num_views": len(self.view_names),
            "num_pairs": len(self.pairs),
            "num_usable_pairs": len(self.usable_pairs()),
            "num_matches": int(sum(p.num_matches for p in self.pairs)),
            "view_status": dict(Counter(self.view_status)),
            "pair_status": dict(Counter(p.status for p in self.pairs)),
            "views_not_ok": {self.view_names[k]: s for k, s in enumerate(self.view_status) if s != "ok"},
            "pairs_not_ok": [
                {"i": p.i, "j": p.j, "status": p.status, "reason": p.reason} for p in self.pairs if p.status != "ok"
            ],
        }


class TooFewMatchesError(BadInputError):
    """A scene has fewer usable pairs than ``MatcherConfig.min_pairs``; ``summary`` says why."""

    def __init__(self, message: str, *, scene: str, summary: dict[str, Any]) -> None:
        self.summary = summary
        super().__init__(
            message,
            scene=scene,
            fix="check the images for texture and overlap, lower min_matches / min_pairs, "
            "or use another matcher backend",
        )


def resolve_device(device: str) -> torch.device:
    """``auto`` -> ``cuda`` when available, else ``cpu``; ``cuda`` without a GPU is a ConfigError."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("MatcherConfig.device='cuda' but torch sees no CUDA device; use 'auto' or 'cpu'")
    return torch.device(device)


def load_image_rgb(path: str | Path) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` uint8 RGB (16-bit images are scaled to 8 bit)."""
    data = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if data is None:
        raise BadInputError("cannot read image", path=path, fix="check that the file exists and is an image")
    if data.dtype == np.uint16:
        data = (data // 257).astype(np.uint8)
    return cv2.cvtColor(data, cv2.COLOR_BGR2RGB)


def _check_image(image: np.ndarray, k: int) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise BadInputError(f"image {k} must be a uint8 numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise BadInputError(f"image {k} must be (H, W) or (H, W, 3), got shape {image.shape}")
    return image


def resize_for_extraction(image: np.ndarray, scale: float) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize by ``scale`` (area filter when shrinking); returns the image and ``(s_x, s_y)``,
    the exact per-axis factors ``new / old`` after rounding the size."""
    h, w = image.shape[:2]
    if scale == 1.0:
        return image, (1.0, 1.0)
    new_w, new_h = max(1, round(w * scale)), max(1, round(h * scale))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    return cv2.resize(image, (new_w, new_h), interpolation=interp), (new_w / w, new_h / h)


def to_original_px(xy: np.ndarray, s_xy: tuple[float, float]) -> np.ndarray:
    """Centre-origin pixels of a resized image back to the original: ``x = (x' + 0.5) / s - 0.5``."""
    s = np.asarray(s_xy, dtype=np.float64)
    return ((np.asarray(xy, dtype=np.float64) + 0.5) / s - 0.5).astype(np.float32)


class Matcher(abc.ABC):
    """A feature matcher: per-view extraction, then matching of the requested view pairs."""

    def __init__(self, config: MatcherConfig) -> None:
        self.config = config
        self.device = resolve_device(config.device)

    def extract(self, images: Sequence[np.ndarray]) -> list[ViewFeatures]:
        """Features of each image (``(H, W, 3)`` RGB or ``(H, W)`` gray, uint8)."""
        return self._extract([_check_image(im, k) for k, im in enumerate(images)])

    @abc.abstractmethod
    def _extract(self, images_rgb: Sequence[np.ndarray]) -> list[ViewFeatures]:
        """Features of checked ``(H, W, 3)`` uint8 RGB images."""

    @abc.abstractmethod
    def match_features(
        self, features: Sequence[ViewFeatures], pairs: Sequence[tuple[int, int]]
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """``(idx_i, idx_j, scores)`` of each pair; every listed view has at least one keypoint."""

    def match_images(
        self,
        images: Sequence[np.ndarray],
        names: Sequence[str],
        pairs: Sequence[tuple[int, int]] | None = None,
        *,
        scene: str = "scene",
    ) -> SceneMatches:
        """Extract and match; ``pairs`` (``i < j``) default to every pair, as the paper.

        Raises:
            BadInputError: fewer than two images, or names and images disagree.
            TooFewMatchesError: fewer than ``config.min_pairs`` pairs reach ``min_matches``.
        """
        from selfgeom.matching.pairs import all_pairs

        if len(images) != len(names):
            raise BadInputError(f"{len(images)} images but {len(names)} names", scene=scene)
        if len(images) < 2:
            raise BadInputError(f"matching needs at least 2 views, got {len(images)}", scene=scene)
        pair_list = all_pairs(len(images)) if pairs is None else _check_pairs(pairs, len(images), scene)
        feats = self.extract(images)
        cfg = self.config
        view_status: list[ViewStatus] = []
        for k, f in enumerate(feats):
            n = f.num_keypoints
            status: ViewStatus = "no_keypoints" if n == 0 else "few_keypoints" if n < cfg.min_matches else "ok"
            if status != "ok":
                logger.warning("scene %s view %s: %d keypoints (%s)", scene, names[k], n, status)
            view_status.append(status)
        runnable = [(i, j) for i, j in pair_list if feats[i].num_keypoints and feats[j].num_keypoints]
        results = dict(zip(runnable, self.match_features(feats, runnable), strict=True))
        out: list[PairMatches] = []
        empty_i = np.zeros(0, np.int32)
        for i, j in pair_list:
            if (i, j) not in results:
                missing = [names[v] for v in (i, j) if feats[v].num_keypoints == 0]
                out.append(
                    PairMatches(
                        i,
                        j,
                        empty_i,
                        empty_i,
                        np.zeros(0, np.float32),
                        "no_keypoints",
                        f"no keypoints in {', '.join(missing)}",
                    )
                )
                continue
            idx_i, idx_j, sc = results[(i, j)]
            m = int(idx_i.shape[0])
            if m == 0:
                status_p: PairStatus = "no_matches"
                reason = "the matcher found no match"
            elif m < cfg.min_matches:
                status_p, reason = "too_few_matches", f"{m} matches < min_matches={cfg.min_matches}"
            else:
                status_p, reason = "ok", ""
            out.append(PairMatches(i, j, idx_i, idx_j, sc, status_p, reason))
        result = SceneMatches(
            scene=scene,
            view_names=tuple(names),
            image_hw=tuple(f.image_hw for f in feats),
            keypoints_px=tuple(f.keypoints_px for f in feats),
            keypoint_scores=tuple(f.scores for f in feats),
            keypoint_scales_px=tuple(_or_nan(f.scales_px, f.num_keypoints) for f in feats),
            keypoint_oris_rad=tuple(_or_nan(f.oris_rad, f.num_keypoints) for f in feats),
            view_status=tuple(view_status),
            pairs=tuple(out),
            config=cfg,
        )
        usable = len(result.usable_pairs())
        if usable < cfg.min_pairs:
            summary = result.summary()
            raise TooFewMatchesError(
                f"{usable} of {len(out)} pairs have >= {cfg.min_matches} matches, need {cfg.min_pairs} "
                f"(pair status {summary['pair_status']}, view status {summary['view_status']})",
                scene=scene,
                summary=summary,
            )
        return result

    def match_manifest(self, manifest: SceneManifest, pairs: Sequence[tuple[int, int]] | None = None) -> SceneMatches:
        """Match the views of a scene manifest (images read from ``manifest.resolve``)."""
        images = []
        for view in manifest.views:
            image = load_image_rgb(manifest.resolve(view.image_path))
            if image.shape[:2] != (view.height, view.width):
                raise BadInputError(
                    f"view {view.name!r} is {image.shape[1]}x{image.shape[0]}, manifest says "
                    f"{view.width}x{view.height}",
                    scene=manifest.scene_id,
                    path=manifest.resolve(view.image_path),
                )
            images.append(image)
        return self.match_images(images, [v.name for v in manifest.views], pairs, scene=manifest.scene_id)


def _or_nan(values: np.ndarray | None, n: int) -> np.ndarray:
    return np.full(n, np.nan, np.float32) if values is None else np.asarray(values, np.float32)


def _check_pairs(pairs: Sequence[tuple[int, int]], n: int, scene: str) -> list[tuple[int, int]]:
    out = []
    for i, j in pairs:
        i, j = int(i), int(j)
        if not 0 <= i < j < n:
            raise BadInputError(f"pair ({i}, {j}) must satisfy 0 <= i < j < {n}", scene=scene)
        out.append((i, j))
    if len(set(out)) != len(out):
        raise BadInputError("duplicate pairs", scene=scene)
    return out
