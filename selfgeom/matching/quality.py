"""Match quality against ground truth: correspondence precision/recall and epipolar error.

Pixel convention: centre-origin pixels (the centre of the top-left pixel is ``(0, 0)``).

GT correspondence of a pixel ``x_i`` of view ``i``: lift it with the GT depth of view ``i`` (bilinear,
or the nearest pixel's depth where the bilinear value differs from it by more than 1 %, i.e. at a
depth edge or next to invalid depth), move it to view ``j`` with the GT cameras and project. It is *known* when the GT depth at ``x_i`` is valid (finite, ``> 0``), and *visible* when
it is known, in front of camera ``j``, inside image ``j`` and, when view ``j``'s GT depth is given,
the surface ``j`` sees there: ``|z_j - D_j(x_j)| <= occlusion_rel_tol * D_j(x_j)`` (occlusion test).

Definitions (``thr`` px):

- a match ``(a, b)`` is *evaluable* when ``a``'s GT is known, and *correct* when ``a`` is visible
  in ``j`` at ``p_a`` and ``|x_b - p_a| <= thr`` (a match to a point that ``j`` cannot see is
  wrong); matches without known GT are left out of precision;
- precision = correct / evaluable matches;
- recall = correct / matchable keypoints, a keypoint ``a`` of ``i`` being *matchable* when it is
  visible in ``j`` and some keypoint of ``j`` lies within ``thr`` of ``p_a``;
- for a filter, precision = correct kept / evaluable kept, recall = correct kept / correct before
  filtering (the paper's filtering ablation: the raw set has recall 1).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING, Literal

import torch

from selfgeom.errors import ShapeError
from selfgeom.geometry.checks import check_tensor
from selfgeom.geometry.epipolar import (
    fundamental_from_poses,
    reproject_pixels,
    sampson_distance,
    symmetric_epipolar_distance,
)
from selfgeom.matching.filtering import sample_depth

if TYPE_CHECKING:
    from selfgeom.matching.base import SceneMatches

logger = logging.getLogger(__name__)

__all__ = [
    "LabelledMatches",
    "MatchQuality",
    "epipolar_errors",
    "error_summary",
    "filter_quality",
    "gt_reprojection",
    "label_scene_matches",
    "pair_match_quality",
]


def gt_reprojection(
    uv_i: torch.Tensor,
    depth_i: torch.Tensor,
    K_i: torch.Tensor,
    cam_from_world_i: torch.Tensor,
    K_j: torch.Tensor,
    cam_from_world_j: torch.Tensor,
    image_hw_j: tuple[int, int],
    *,
    depth_j: torch.Tensor | None = None,
    occlusion_rel_tol: float = 0.03,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT correspondences in view ``j`` of pixels ``uv_i`` ``(N, 2)`` of view ``i``.

    Args:
        uv_i: ``(N, 2)``.
        depth_i: ``(H_i, W_i)`` GT z-depth of view ``i`` at its image resolution.
        K_i, K_j: ``(3, 3)``; cam_from_world_i, cam_from_world_j: ``(4, 4)`` or ``(3, 4)``.
        image_hw_j: ``(H_j, W_j)``.
        depth_j: ``(H_j, W_j)`` GT depth of view ``j`` for the occlusion test (optional).
        occlusion_rel_tol: relative depth tolerance of the occlusion test.

    Returns:
        ``uv_j_gt`` ``(N, 2)``, ``visible`` ``(N,)`` and ``known`` ``(N,)`` bool (rules in the
        module docstring).
    """
    check_tensor("uv_i", uv_i, (None, 2))
    check_tensor("depth_i", depth_i, (None, None))
    if uv_i.ndim != 2 or depth_i.ndim != 2:
        raise ShapeError(f"uv_i must be (N, 2) and depth_i (H, W), got {tuple(uv_i.shape)}, {tuple(depth_i.shape)}")
    d_near = sample_depth(depth_i, uv_i, mode="nearest")
    d_lin = sample_depth(depth_i, uv_i, mode="bilinear")
    smooth = torch.isfinite(d_lin) & ((d_lin - d_near).abs() <= 0.01 * d_near)
    d = torch.where(smooth, d_lin, d_near)
    ok = torch.isfinite(d) & (d > 0)
    uv_j, z_j = reproject_pixels(
        uv_i, torch.where(ok, d, torch.ones_like(d)), K_i, cam_from_world_i, K_j, cam_from_world_j
    )
    h, w = image_hw_j
    inside = (uv_j[:, 0] >= -0.5) & (uv_j[:, 0] <= w - 0.5) & (uv_j[:, 1] >= -0.5) & (uv_j[:, 1] <= h - 0.5)
    visible = ok & (z_j > 1e-8) & inside
    if depth_j is not None:
        dj = sample_depth(depth_j, uv_j, mode="nearest")
        visible &= torch.isfinite(dj) & (dj > 0) & ((z_j - dj).abs() <= occlusion_rel_tol * dj)
    return uv_j, visible, ok


@dataclasses.dataclass(frozen=True)
class MatchQuality:
    """Quality of one pair's (or a pooled set of) matches at ``threshold_px``."""

    threshold_px: float
    n_matches: int
    n_evaluable: int
    n_correct: int
    n_matchable: int

    @property
    def precision(self) -> float:
        return self.n_correct / self.n_evaluable if self.n_evaluable else float("nan")

    @property
    def recall(self) -> float:
        return self.n_correct / self.n_matchable if self.n_matchable else float("nan")

    def __add__(self, other: MatchQuality) -> MatchQuality:
        if other.threshold_px != self.threshold_px:
            raise ValueError("cannot pool MatchQuality at different thresholds")
        return MatchQuality(
            self.threshold_px,
            self.n_matches + other.n_matches,
            self.n_evaluable + other.n_evaluable,
            self.n_correct + other.n_correct,
            self.n_matchable + other.n_matchable,
        )


def pair_match_quality(
    keypoints_i: torch.Tensor,
    keypoints_j: torch.Tensor,
    idx_i: torch.Tensor,
    idx_j: torch.Tensor,
    gt_uv_j: torch.Tensor,
    gt_visible: torch.Tensor,
    threshold_px: float,
    gt_known: torch.Tensor | None = None,
) -> tuple[MatchQuality, torch.Tensor, torch.Tensor]:
    """Precision/recall of matches ``(idx_i, idx_j)`` ``(M,)`` between keypoints ``(Ki, 2)``,
    ``(Kj, 2)``, given the GT correspondence ``gt_uv_j`` ``(Ki, 2)`` of every keypoint of ``i``,
    where it is visible in ``j`` (``gt_visible`` ``(Ki,)``) and where its GT is known at all
    (``gt_known`` ``(Ki,)``, default ``gt_visible``), e.g. from :func:`gt_reprojection` or a homography.

    Returns:
        The :class:`MatchQuality`, ``correct`` ``(M,)`` and ``evaluable`` ``(M,)`` masks.
    """
    gt_known = gt_visible if gt_known is None else gt_known
    n = keypoints_i.shape[:1]
    if gt_uv_j.shape != keypoints_i.shape or gt_visible.shape != n or gt_known.shape != n:
        raise ShapeError("gt_uv_j must be (Ki, 2), gt_visible and gt_known (Ki,): one per keypoint of view i")
    idx_i, idx_j = idx_i.long(), idx_j.long()
    err = (keypoints_j[idx_j] - gt_uv_j[idx_i]).norm(dim=-1)
    evaluable = gt_known[idx_i] | gt_visible[idx_i]
    correct = gt_visible[idx_i] & (err <= threshold_px)
    if keypoints_j.shape[0] and keypoints_i.shape[0]:
        nearest = torch.cdist(gt_uv_j.double(), keypoints_j.double()).min(dim=1).values
        matchable = gt_visible & (nearest <= threshold_px)
    else:
        matchable = torch.zeros_like(gt_visible)
    q = MatchQuality(
        threshold_px=float(threshold_px),
        n_matches=int(idx_i.shape[0]),
        n_evaluable=int(evaluable.sum()),
        n_correct=int(correct.sum()),
        n_matchable=int(matchable.sum()),
    )
    return q, correct, evaluable


def filter_quality(
    correct: torch.Tensor, keep: torch.Tensor, evaluable: torch.Tensor | None = None
) -> dict[str, float]:
    """Precision, recall and F1 of the kept matches (definitions in the module docstring).

    Args:
        correct, keep, evaluable: ``(N,)`` bool over the raw matches (``evaluable`` default all).
    """
    evaluable = torch.ones_like(correct) if evaluable is None else evaluable
    kept_eval = int((keep & evaluable).sum())
    kept_correct = int((keep & correct).sum())
    n_correct = int(correct.sum())
    p = kept_correct / kept_eval if kept_eval else float("nan")
    r = kept_correct / n_correct if n_correct else float("nan")
    f1 = 2 * p * r / (p + r) if kept_correct else 0.0
    return {"precision": p, "recall": r, "f1": f1, "n_kept": float(int(keep.sum())), "n_correct_raw": float(n_correct)}


def epipolar_errors(
    uv_i: torch.Tensor,
    uv_j: torch.Tensor,
    K_i: torch.Tensor,
    cam_from_world_i: torch.Tensor,
    K_j: torch.Tensor,
    cam_from_world_j: torch.Tensor,
    kind: Literal["sampson", "symmetric"] = "sampson",
) -> torch.Tensor:
    """Epipolar error of matches ``(*B, N, 2)`` under (GT) cameras, in px, ``(*B, N)``.

    ``sampson``: ``sqrt(Sampson distance)``; ``symmetric``: RMS of the two point-to-epipolar-line
    distances, ``sqrt((d_i^2 + d_j^2) / 2)``.
    """
    F = fundamental_from_poses(K_i, cam_from_world_i, K_j, cam_from_world_j)
    if kind == "sampson":
        return sampson_distance(F, uv_i, uv_j).clamp_min(0).sqrt()
    return (0.5 * symmetric_epipolar_distance(F, uv_i, uv_j)).clamp_min(0).sqrt()


def error_summary(error_px: torch.Tensor) -> dict[str, float]:
    """Median, mean, 90th percentile and the shares below 1, 2 and 4 px of finite errors."""
    e = error_px[torch.isfinite(error_px)].double()
    if e.numel() == 0:
        return {
            "n": 0.0,
            "median": float("nan"),
            "mean": float("nan"),
            "p90": float("nan"),
            "below_1px": float("nan"),
            "below_2px": float("nan"),
            "below_4px": float("nan"),
        }
    return {
        "n": float(e.numel()),
        "median": float(e.median()),
        "mean": float(e.mean()),
        "p90": float(torch.quantile(e, 0.9)),
        "below_1px": float((e <= 1).double().mean()),
        "below_2px": float((e <= 2).double().mean()),
        "below_4px": float((e <= 4).double().mean()),
    }


@dataclasses.dataclass(frozen=True)
class LabelledMatches:
    """All matches of a scene as one flat list ``(M,)``, labelled against GT (module definitions).

    ``vi``/``vj`` view indices, ``uv_i``/``uv_j`` ``(M, 2)`` pixels, ``correct``/``known`` bool,
    ``usable`` whether the match's pair has status ``ok`` (enough matches).
    """

    vi: torch.Tensor
    vj: torch.Tensor
    uv_i: torch.Tensor
    uv_j: torch.Tensor
    correct: torch.Tensor
    known: torch.Tensor
    usable: torch.Tensor


def label_scene_matches(
    matches: SceneMatches,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    depth: torch.Tensor,
    image_hw: tuple[int, int],
    *,
    threshold_px: float,
    occlusion_rel_tol: float = 0.03,
) -> LabelledMatches:
    """Label every match of ``matches`` with GT ``K (V,3,3)``, ``cam_from_world (V,4,4)`` and
    z-depth ``(V,H,W)`` (NaN or ``<= 0`` invalid) at the image resolution ``image_hw``."""
    cols: dict[str, list[torch.Tensor]] = {k: [] for k in ("vi", "vj", "uv_i", "uv_j", "correct", "known", "usable")}
    for p in matches.pairs:
        if p.num_matches == 0:
            continue
        kp_i = torch.from_numpy(matches.keypoints_px[p.i]).to(depth.dtype)
        kp_j = torch.from_numpy(matches.keypoints_px[p.j]).to(depth.dtype)
        a, b = torch.from_numpy(p.idx_i.astype("int64")), torch.from_numpy(p.idx_j.astype("int64"))
        uv, visible, known = gt_reprojection(
            kp_i, depth[p.i], K[p.i], cam_from_world[p.i], K[p.j], cam_from_world[p.j], image_hw,
            depth_j=depth[p.j], occlusion_rel_tol=occlusion_rel_tol,
        )  # fmt: skip
        _, correct, evaluable = pair_match_quality(kp_i, kp_j, a, b, uv, visible, threshold_px, gt_known=known)
        n = a.numel()
        cols["vi"].append(torch.full((n,), p.i))
        cols["vj"].append(torch.full((n,), p.j))
        cols["uv_i"].append(kp_i[a])
        cols["uv_j"].append(kp_j[b])
        cols["correct"].append(correct)
        cols["known"].append(evaluable)
        cols["usable"].append(torch.full((n,), p.status == "ok"))
    if not cols["vi"]:
        raise ShapeError(f"scene {matches.scene!r} has no matches to label")
    return LabelledMatches(**{k: torch.cat(v) for k, v in cols.items()})
