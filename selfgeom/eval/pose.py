"""Pose AUC exactly as the DA3 benchmark (``depth_anything_3/bench/utils.py``, protocol §2).

Every step runs in float32 torch with the same operations, operand shapes and evaluation order
as DA3 0.1.1, so per-pair errors and AUCs are bitwise equal to ``compute_pose`` (checked by
``tests/eval/test_da3_crosscheck.py``). That is why this module carries its own closed-form SE(3)
inverse and matrix-to-quaternion routine instead of ``selfgeom.geometry``'s: near zero error a
float32 rounding difference moves an angle by a whole quantum (~0.03°).

1. Both trajectories are re-expressed relative to camera 0: ``E'_i = E_i E_0^-1``.
2. Pairs ``i < j`` in ``torch.combinations`` order, ``M_ij = E'_i^-1 E'_j`` (DA3's product, not
   the textbook ``E'_j E'_i^-1``).
3. Rotation error ``arccos(1 - 2 max(1 - (q_p . q_g)^2, 1e-15))`` from xyzw quaternions with
   ``w >= 0``; translation error ``arccos(sqrt(1 - max(1 - (t̂_p . t̂_g)^2, 1e-15)))`` (sign
   agnostic, at most 90°; NaN/inf become 1e6 rad, i.e. about 5.7e7°); both in degrees, pair error
   = max of the two.
4. ``AUC@T = mean(cumsum(histogram(e, bins=0..T) / M))``: a right-endpoint sum over 1° bins.

Poses are ``cam_from_world`` (w2c, OpenCV axes), ``(N, 4, 4)`` or ``(N, 3, 4)``.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch

from selfgeom.errors import BadInputError, ShapeError

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_AUC_THRESHOLDS_DEG",
    "EXTENSION_AUC_THRESHOLDS_DEG",
    "PROTOCOL_AUC_THRESHOLDS_DEG",
    "PoseMetrics",
    "PosePairErrors",
    "auc_key",
    "evaluate_poses",
    "mean_over_scenes",
    "pose_auc_da3",
    "relative_pose_errors_da3",
]

PROTOCOL_AUC_THRESHOLDS_DEG: tuple[int, ...] = (30, 15, 5, 3)
"""Thresholds the DA3 benchmark reports (``auc30 auc15 auc05 auc03``)."""
EXTENSION_AUC_THRESHOLDS_DEG: tuple[int, ...] = (1,)
"""Not in DA3's code; the paper's ablations report AUC@1 with the same formula (= P(e <= 1°))."""
DEFAULT_AUC_THRESHOLDS_DEG: tuple[int, ...] = (1, 3, 5, 15, 30)

_EPS = 1e-15
_INVALID_TRANSLATION_RAD = 1e6


def auc_key(threshold_deg: int) -> str:
    """Metric name of AUC@T as DA3 writes it: ``auc03``, ``auc30``; ``auc01`` is our extension."""
    return f"auc{threshold_deg:02d}"


@dataclasses.dataclass(frozen=True)
class PosePairErrors:
    """Per-pair errors in degrees, float32 numpy, ``(M,)`` with ``M = N (N - 1) / 2``.

    ``pair_i[k] < pair_j[k]`` index the frames of pair ``k`` in ``torch.combinations`` order.
    """

    pair_i: np.ndarray
    pair_j: np.ndarray
    rotation_deg: np.ndarray
    translation_deg: np.ndarray
    max_deg: np.ndarray


@dataclasses.dataclass(frozen=True)
class PoseMetrics:
    """``auc`` maps :func:`auc_key` names to AUC values in [0, 1]."""

    auc: dict[str, float]
    errors: PosePairErrors


def _as_pose_tensor(name: str, poses: torch.Tensor | np.ndarray) -> torch.Tensor:
    """``(N, 3|4, 4)`` -> float32 ``(N, 4, 4)`` CPU tensor; a 3x4 gets the row ``[0, 0, 0, 1]``."""
    t = torch.as_tensor(np.asarray(poses) if not isinstance(poses, torch.Tensor) else poses)
    if t.ndim != 3 or tuple(t.shape[-2:]) not in ((3, 4), (4, 4)):
        raise ShapeError(f"{name} must have shape (N, 4, 4) or (N, 3, 4), got {tuple(t.shape)}")
    t = t.detach().to(device="cpu", dtype=torch.float32)
    if t.shape[-2] == 3:
        bottom = torch.zeros_like(t[:, :1, :])
        bottom[:, 0, 3] = 1.0
        t = torch.cat([t, bottom], dim=-2)
    return t


def _inverse_se3(se3: torch.Tensor) -> torch.Tensor:
    """Closed-form rigid inverse of ``(N, 4, 4)``, computed with DA3's ops (``bmm``, eye fill)."""
    R_t = se3[:, :3, :3].transpose(1, 2)
    top_right = -torch.bmm(R_t, se3[:, :3, 3:])
    out = torch.eye(4, 4)[None].repeat(len(se3), 1, 1).to(se3.dtype)
    out[:, :3, :3] = R_t
    out[:, :3, 3:] = top_right
    return out


def _rotmat_to_quat_xyzw(matrix: torch.Tensor) -> torch.Tensor:
    """``(M, 3, 3) -> (M, 4)`` xyzw, ``w >= 0``: the best-conditioned of the four candidate
    formulas (largest ``|q_k|``), with DA3's floor 0.1 on the denominator. A NaN matrix gives NaN."""
    m = matrix.reshape(matrix.shape[:-2] + (9,)).unbind(-1)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    squares = torch.stack(
        [1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22],
        dim=-1,
    )
    q_abs = torch.where(squares > 0, torch.sqrt(squares), torch.zeros_like(squares))
    # Row k is 4 q_k (r, i, j, k), q_k the k-th component of (r, i, j, k); dividing by
    # 2 q_abs_k = 4 |q_k| recovers the quaternion up to sign.
    by_rijk = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    floor = torch.tensor(0.1, dtype=q_abs.dtype)
    candidates = by_rijk / (2.0 * q_abs[..., None].max(floor))
    best = q_abs.argmax(dim=-1)
    rijk = torch.take_along_dim(candidates, best[..., None, None].expand(*best.shape, 1, 4), dim=-2)[..., 0, :]
    xyzw = rijk[..., [1, 2, 3, 0]]
    return torch.where(xyzw[..., 3:4] < 0, -xyzw, xyzw)


def _rotation_error_deg(R_gt: torch.Tensor, R_pred: torch.Tensor) -> torch.Tensor:
    q_pred = _rotmat_to_quat_xyzw(R_pred)
    q_gt = _rotmat_to_quat_xyzw(R_gt)
    loss_q = (1 - (q_pred * q_gt).sum(dim=1) ** 2).clamp(min=_EPS)
    return torch.arccos(1 - 2 * loss_q) * 180 / np.pi


def _translation_error_deg(t_gt: torch.Tensor, t_pred: torch.Tensor) -> torch.Tensor:
    t = t_pred / (torch.norm(t_pred, dim=1, keepdim=True) + _EPS)
    t_ref = t_gt / (torch.norm(t_gt, dim=1, keepdim=True) + _EPS)
    loss_t = torch.clamp_min(1.0 - torch.sum(t * t_ref, dim=1) ** 2, _EPS)
    err = torch.acos(torch.sqrt(1 - loss_t))
    err[torch.isnan(err) | torch.isinf(err)] = _INVALID_TRANSLATION_RAD
    err = err * 180.0 / np.pi
    return torch.min(err, (180 - err).abs())


def relative_pose_errors_da3(
    pred_cam_from_world: torch.Tensor | np.ndarray, gt_cam_from_world: torch.Tensor | np.ndarray
) -> PosePairErrors:
    """Per-pair rotation / translation-direction errors (protocol §2 steps 1-3), float32.

    Args:
        pred_cam_from_world: ``(N, 4, 4)`` or ``(N, 3, 4)``, any frame and scale.
        gt_cam_from_world: same shape.

    Raises:
        ShapeError: bad shapes or N differs.
        BadInputError: fewer than 2 views (no pair).
    """
    pred = _as_pose_tensor("pred_cam_from_world", pred_cam_from_world)
    gt = _as_pose_tensor("gt_cam_from_world", gt_cam_from_world)
    if len(pred) != len(gt):
        raise ShapeError(f"pred has {len(pred)} poses but gt has {len(gt)}")
    n = len(pred)
    if n < 2:
        raise BadInputError(f"pose evaluation needs at least 2 views, got {n}")
    pred = torch.matmul(pred, _inverse_se3(pred[0][None]))
    gt = torch.matmul(gt, _inverse_se3(gt[0][None]))
    i1, i2 = torch.combinations(torch.arange(n), 2, with_replacement=False).unbind(-1)
    rel_gt = _inverse_se3(gt[i1]).bmm(gt[i2])
    rel_pred = _inverse_se3(pred[i1]).bmm(pred[i2])
    rot = _rotation_error_deg(rel_gt[:, :3, :3], rel_pred[:, :3, :3]).numpy()
    trans = _translation_error_deg(rel_gt[:, :3, 3], rel_pred[:, :3, 3]).numpy()
    max_err = np.max(np.concatenate((rot[:, None], trans[:, None]), axis=1), axis=1)
    return PosePairErrors(
        pair_i=i1.numpy(), pair_j=i2.numpy(), rotation_deg=rot, translation_deg=trans, max_deg=max_err
    )


def pose_auc_da3(max_errors_deg: np.ndarray, max_threshold_deg: int) -> float:
    """``mean(cumsum(np.histogram(e, bins=[0, 1, ..., T])[0] / M))``; NaN and ``e > T`` count as misses.

    Args:
        max_errors_deg: ``(M,)`` per-pair max errors in degrees.
        max_threshold_deg: integer ``T >= 1``.
    """
    if int(max_threshold_deg) != max_threshold_deg or max_threshold_deg < 1:
        raise ValueError(f"AUC threshold must be a positive integer of degrees, got {max_threshold_deg!r}")
    errors = np.asarray(max_errors_deg)
    if errors.ndim != 1 or len(errors) == 0:
        raise ShapeError(f"max_errors_deg must be a non-empty (M,) array, got shape {errors.shape}")
    histogram, _ = np.histogram(errors, bins=np.arange(int(max_threshold_deg) + 1))
    return float(np.mean(np.cumsum(histogram.astype(float) / float(len(errors)))))


def evaluate_poses(
    pred_cam_from_world: torch.Tensor | np.ndarray,
    gt_cam_from_world: torch.Tensor | np.ndarray,
    thresholds_deg: Iterable[int] = DEFAULT_AUC_THRESHOLDS_DEG,
) -> PoseMetrics:
    """AUC@T for each threshold (keys from :func:`auc_key`) plus the per-pair errors."""
    errors = relative_pose_errors_da3(pred_cam_from_world, gt_cam_from_world)
    auc = {auc_key(int(T)): pose_auc_da3(errors.max_deg, int(T)) for T in thresholds_deg}
    return PoseMetrics(auc=auc, errors=errors)


def mean_over_scenes(per_scene: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Unweighted ``np.mean`` over scenes of every metric present in all of them (DA3's ``"mean"``).

    Non-finite values propagate. DA3 silently drops scenes whose evaluation raised; callers
    decide which scenes enter (a failed scene should be reported, not averaged away unseen).
    """
    if not per_scene:
        return {}
    common = set(per_scene[0]).intersection(*per_scene[1:])
    dropped = set().union(*per_scene) - common
    if dropped:
        logger.warning("metrics missing in some scenes are left out of the mean: %s", sorted(dropped))
    return {k: float(np.mean([float(m[k]) for m in per_scene])) for k in sorted(common)}
