"""The qualitative claims of the filtering ablation (benchmarks/bench_filtering.py), on one small
synthetic scene: SIFT matches on every pair, labelled against GT at 2 px, filtered with one
scene-wide threshold per filter (the benchmark's protocol, at a size that runs in seconds)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene
from selfgeom.geometry.camera import camera_centers
from selfgeom.geometry.epipolar import epipolar_lines, fundamental_from_poses
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.matching import MatcherConfig, create_matcher
from selfgeom.matching.filtering import FilterConfig, filter_matches, sample_depth
from selfgeom.matching.quality import filter_quality, label_scene_matches

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "bench_filtering.json"
THRESHOLD_PX = 2.0


@dataclasses.dataclass
class Matches:
    """A scene-wide match list ``(M,)`` with GT labels and the scene's GT."""

    hw: tuple[int, int]
    K: torch.Tensor  # (3, 3)
    T: torch.Tensor  # (V, 4, 4)
    D: torch.Tensor  # (V, H, W), nan where invalid
    vi: torch.Tensor
    vj: torch.Tensor
    uv_i: torch.Tensor  # (M, 2)
    uv_j: torch.Tensor
    correct: torch.Tensor
    known: torch.Tensor


@pytest.fixture(scope="module")
def matches() -> Matches:
    cfg = SyntheticSceneConfig.preset("demo", n_views=6, width=160, height=120, trajectory="walk", seed=3, gt_points=0)
    scene = generate_scene(cfg)
    hw = (cfg.height, cfg.width)
    sm = create_matcher(MatcherConfig(backend="sift", device="cpu")).match_images(
        [v.rgb.numpy() for v in scene.views], [f"view_{k}" for k in range(cfg.n_views)]
    )
    K, T = scene.K, scene.cam_from_world
    D = torch.stack([v.depth_m.double() for v in scene.views])
    D = torch.where(D > 0, D, torch.full_like(D, float("nan")))
    labels = label_scene_matches(sm, K.expand(len(T), 3, 3), T, D, hw, threshold_px=THRESHOLD_PX)
    fields = ("vi", "vj", "uv_i", "uv_j", "correct", "known")
    m = Matches(hw, K, T, D, **{k: getattr(labels, k) for k in fields})
    assert m.correct.sum() >= 200 and (m.known & ~m.correct).sum() >= 30  # enough of both to measure
    return m


def _depth_at(depth: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear depth, or the nearest pixel's at depth edges (as the GT labelling reads it)."""
    near = sample_depth(depth, uv, mode="nearest")
    lin = sample_depth(depth, uv, mode="bilinear")
    return torch.where(torch.isfinite(lin) & ((lin - near).abs() <= 0.01 * near), lin, near)


def _filter(
    m: Matches,
    config: FilterConfig,
    *,
    T: torch.Tensor | None = None,
    D: torch.Tensor | None = None,
    uv_i: torch.Tensor | None = None,
) -> torch.Tensor:
    """Keep mask of ``config`` on the scene-wide list, under cameras ``T`` / depth ``D`` (default GT)."""
    T = m.T if T is None else T
    D = m.D if D is None else D
    uv_i = m.uv_i if uv_i is None else uv_i
    depth_j = torch.empty(m.vj.shape, dtype=torch.float64)
    for v in range(T.shape[0]):
        sel = m.vj == v
        if sel.any():  # view 0 is never the source j of a pair i < j
            depth_j[sel] = _depth_at(D[v], m.uv_j[sel])
    K = m.K.expand(m.vi.numel(), 3, 3)
    return filter_matches(
        uv_i,
        m.uv_j,
        F_ij=fundamental_from_poses(K, T[m.vi], K, T[m.vj]),
        depth_j_at_uv=depth_j,
        K_i=K,
        cam_from_world_i=T[m.vi],
        K_j=K,
        cam_from_world_j=T[m.vj],
        config=config,
    ).keep


def _noisy(
    m: Matches, rot_deg: float, centre_rel: float, depth_std: float, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """GT cameras with RMS rotation ``rot_deg``, centre noise ``centre_rel`` x median depth, and
    depth times ``1 + smooth field`` of std ``depth_std`` (the benchmark's high-noise source)."""
    gen = torch.Generator().manual_seed(seed)
    V = m.T.shape[0]
    dR = axis_angle_to_rotmat(torch.randn(V, 3, generator=gen, dtype=torch.float64) * math.radians(rot_deg) / 3**0.5)
    c = camera_centers(m.T) + torch.randn(V, 3, generator=gen, dtype=torch.float64) * (
        centre_rel * float(torch.nanmedian(m.D)) / 3**0.5
    )
    T = torch.eye(4, dtype=torch.float64).repeat(V, 1, 1)
    T[:, :3, :3] = dR @ m.T[:, :3, :3]
    T[:, :3, 3] = -(T[:, :3, :3] @ c[..., None])[..., 0]
    field = F.interpolate(
        torch.randn(V, 1, 3, 4, generator=gen, dtype=torch.float64), size=m.hw, mode="bilinear", align_corners=True
    )[:, 0]
    field = (field - field.mean(dim=(1, 2), keepdim=True)) / field.std(dim=(1, 2), keepdim=True)
    return T, m.D * (1.0 + depth_std * field)


def test_exact_gt_ec_mvc_raises_precision_and_keeps_recall(matches: Matches) -> None:
    m = matches
    raw = filter_quality(m.correct, _filter(m, FilterConfig.preset("raw")), m.known)
    both = filter_quality(m.correct, _filter(m, FilterConfig()), m.known)
    assert raw["recall"] == 1.0 and raw["precision"] < 0.9
    assert both["precision"] >= raw["precision"] + 0.1
    assert both["precision"] >= 0.98
    assert both["recall"] > 0.9
    for name in ("ec", "mvc"):  # each filter alone helps too, and keeps what EC+MVC keeps
        one = filter_quality(m.correct, _filter(m, FilterConfig.preset(name)), m.known)
        assert raw["precision"] < one["precision"] <= both["precision"] + 1e-9
        assert one["recall"] >= both["recall"]


def test_ec_keeps_outliers_on_the_epipolar_line_and_mvc_removes_them(matches: Matches) -> None:
    """Slide a quarter of the correct matches 10-30 px along their epipolar line in view i: their
    epipolar residual stays ~0, so EC cannot see them, but their reprojection misses by the shift."""
    m = matches
    rng = np.random.default_rng(0)
    K = m.K.expand(m.vi.numel(), 3, 3)
    F_ij = fundamental_from_poses(K, m.T[m.vi], K, m.T[m.vj])
    line = epipolar_lines(F_ij, m.uv_j[:, None, :])[:, 0]  # (a, b, c) in view i, one F per match
    direction = torch.stack([line[:, 1], -line[:, 0]], dim=1)
    direction = direction / direction.norm(dim=1, keepdim=True)
    shift = torch.from_numpy(rng.uniform(10.0, 30.0, m.vi.numel()))
    moved = m.uv_i.clone()
    h, w = m.hw
    for sign in (1.0, -1.0):  # prefer +shift, fall back to -shift when it leaves the image
        cand = m.uv_i + sign * shift[:, None] * direction
        inside = (cand[:, 0] >= 0) & (cand[:, 0] <= w - 1) & (cand[:, 1] >= 0) & (cand[:, 1] <= h - 1)
        todo = (moved == m.uv_i).all(dim=1) & inside
        moved[todo] = cand[todo]
    slid = m.correct & (moved != m.uv_i).any(dim=1) & torch.from_numpy(rng.uniform(size=m.vi.numel()) < 0.25)
    assert slid.sum() >= 40
    uv_i = torch.where(slid[:, None], moved, m.uv_i)
    correct = m.correct & ~slid
    ec = _filter(m, FilterConfig.preset("ec"), uv_i=uv_i)
    both = _filter(m, FilterConfig(), uv_i=uv_i)
    assert ec[slid].double().mean() >= 0.9  # EC alone keeps (almost) all of them
    assert both[slid].double().mean() <= 0.05  # MVC removes them
    q = filter_quality(correct, both, m.known)
    assert q["recall"] > 0.9 and q["precision"] >= 0.97


def test_default_k_keeps_recall_under_noisy_cameras_where_a_tight_k_does_not(matches: Matches) -> None:
    """With 1 deg / 3 % / 5 % noise (the ablation's high-noise source), the default still gains
    precision at recall > 0.9; k = 1 (thresholds near the median residual) loses > 10 % of the
    correct matches (0.69-0.86 recall over noise seeds 7-12, against 1.0 for the default)."""
    m = matches
    T, D = _noisy(m, 1.0, 0.03, 0.05, seed=7)
    raw = filter_quality(m.correct, _filter(m, FilterConfig.preset("raw"), T=T, D=D), m.known)
    default = filter_quality(m.correct, _filter(m, FilterConfig(), T=T, D=D), m.known)
    base = FilterConfig()
    tight = base.replace(ec=base.ec.replace(k=1.0), mvc=base.mvc.replace(k=1.0))
    tight_q = filter_quality(m.correct, _filter(m, tight, T=T, D=D), m.known)
    assert default["precision"] >= raw["precision"] + 0.05
    assert default["recall"] > 0.9
    assert tight_q["recall"] < 0.9 and tight_q["f1"] <= default["f1"] - 0.03


def test_default_config_is_the_ablations_choice() -> None:
    """``FilterConfig()`` is EC then MVC with the MAD multiple the benchmark chose; the presets
    switch filters off without changing thresholds."""
    if not RESULTS.is_file():
        pytest.skip(f"{RESULTS} not written (run benchmarks/bench_filtering.py)")
    result = json.loads(RESULTS.read_text())
    cfg = FilterConfig()
    assert cfg.use_ec and cfg.use_mvc
    assert cfg.ec.rule == "mad" and cfg.mvc.rule == "mad"
    assert cfg.ec.k == result["chosen_k"] and cfg.mvc.k == result["chosen_k"]
    chosen = result["pair_sets"]["all"]["noisy_mean_f1_per_k"]
    assert max(chosen) == chosen[result["config"]["k"].index(result["chosen_k"])]
    assert FilterConfig.preset("paper") == cfg
    for name, (ec, mvc) in {"raw": (False, False), "ec": (True, False), "mvc": (False, True)}.items():
        p = FilterConfig.preset(name)
        assert (p.use_ec, p.use_mvc) == (ec, mvc) and p.ec == cfg.ec and p.mvc == cfg.mvc
