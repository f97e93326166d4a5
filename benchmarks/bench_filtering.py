"""Filtering ablation (the paper's filtering table): raw / EC / MVC / EC+MVC on SIFT matches of
held-out synthetic scenes, precision, recall and F1 of the kept matches against GT, and the sweep
of the MAD multiple ``k`` that sets :class:`~selfgeom.matching.filtering.FilterConfig`'s default.

Scenes: six synthetic scenes (4 indoor, 2 outdoor; walk and orbit; 12 views at 320x240, the 4:3
aspect that sg-tiny sees as 128x96) with generator seeds 200000.. , disjoint from sg-tiny's
training (0..9999) and held-out (100000..109999) seeds; cached under ``.cache/bench_filtering``.

Matches: :class:`~selfgeom.matching.sift.SiftMatcher` (SIFT backend, 4096 keypoints) on every
pair, filtered as one scene-wide list (one threshold per filter and scene, the module's recommended
use). Two match sets: ``all`` (every pair with a match, the paper's all-pairs input; it decides
``k``) and ``usable`` (only pairs with >= ``min_matches`` matches, ``SceneMatches.usable_pairs``).
The scenes' trajectories span relative rotations up to 180 deg, so many pairs do not overlap and
their few matches are nearly all wrong.

Labels: a match ``(x_i, x_j)`` of pair ``i < j`` is *correct* when the GT correspondence of
``x_i`` (GT depth + cameras, occlusion test at 3 %, :func:`~selfgeom.matching.quality.gt_reprojection`)
is visible in ``j`` and within 2 px of ``x_j``; matches whose ``x_i`` has no valid GT depth
(outdoor sky) are *unknown*: they stay in the filters' input (they are in the real input too) but
are left out of precision and counted. Precision = correct kept / known kept, recall = correct
kept / correct raw (the raw set has recall 1), F1 their harmonic mean; pooled over the scenes.

Camera sources (what the filters get as "current predictions"):

- ``sg-tiny``: the shipped baseline's cameras, intrinsics and depth for all 12 views in one
  forward (what the paper's first filtering pass uses). ``K`` is rescaled from the 128x96 model
  input to the image pixels with :func:`~selfgeom.geometry.camera.scale_intrinsics`; depth is read
  at the matches' model-input coordinates ``(x + 0.5) s - 0.5``. Its pose quality on these very
  scenes (DA3 pose AUC, relative pose errors, median-scaled depth AbsRel) is reported alongside;
- ``gt-noise-low`` / ``gt-noise-high``: GT cameras with RMS rotation noise 0.5 / 1 deg (random
  axis), camera-centre noise of RMS 1 % / 3 % of the scene's median GT depth, and depth times
  ``1 + e(x)`` with ``e`` a smooth random field (bilinear upsampling of a 4x3 grid of Gaussians,
  normalised to std 2 % / 5 %); GT ``K``;
- ``gt``: exact GT cameras and depth.

Depth is read at a match like the GT labelling reads it (bilinear, or the nearest pixel where the
two differ by > 1 %, i.e. at depth edges), for every source.

Thresholds: MAD rule ``t = median(r) + k * 1.4826 * MAD(r)`` on ``sqrt(Sampson)`` (EC) and on the
reprojection error (MVC), floors ``min_px`` 1 / 2 px. The ablation rows use
``FilterConfig.preset(...)``, i.e. the current defaults; the sweep runs EC+MVC with one ``k`` for
both filters (and the full ``k_ec x k_mvc`` grid, in the JSON). The chosen ``k`` maximises, on the
``all`` set, the mean pooled F1 of the two noisy-GT sources: sg-tiny's cameras are too far off
(when the choice was made: the first release, held-out AUC@30 0.08 on its own protocol, 0.015 on
these wider-baseline scenes; the JSON's ``sg_tiny_quality_mean`` has the run's figure) to rank
thresholds, and exact GT is not what the filter ever gets (its F1 hardly depends on ``k``: the px
floors decide).

Runtime: ~15 s with the scene cache, ~1 min cold (rendering), on 2 CPU cores.

Usage: ``python benchmarks/bench_filtering.py [--k 1 2 3 4 5 6 8]``. Prints tables and writes
``benchmarks/results/bench_filtering.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

REPO = Path(__file__).resolve().parents[1]
THRESHOLD_PX = 2.0
OCCLUSION_REL_TOL = 0.03
SCENES = (
    ("eval-indoor", "walk", 200000),
    ("eval-indoor", "orbit", 200001),
    ("eval-indoor", "walk", 200002),
    ("eval-indoor", "orbit", 200003),
    ("eval-outdoor", "walk", 200004),
    ("eval-outdoor", "orbit", 200005),
)
NOISE = {"gt-noise-low": (0.5, 0.01, 0.02), "gt-noise-high": (1.0, 0.03, 0.05)}
"""Source -> (RMS rotation deg, RMS centre noise / median depth, depth-field std)."""
SOURCES = ("sg-tiny", "gt-noise-low", "gt-noise-high", "gt")
ROWS = ("raw", "ec", "mvc", "paper")
ROW_NAMES = {"raw": "raw", "ec": "EC", "mvc": "MVC", "paper": "EC+MVC"}
MATCHER = (
    "SiftMatcher(MatcherConfig(backend='sift', max_keypoints=4096, device='cpu')): RootSIFT, mutual NN + ratio 0.8, "
    "4096 keypoints"
)


@dataclasses.dataclass
class Scene:
    name: str
    hw: tuple[int, int]
    images: list[np.ndarray]
    K: torch.Tensor  # (V, 3, 3) float64
    T: torch.Tensor  # (V, 4, 4)
    D: torch.Tensor  # (V, H, W), nan where invalid
    vi: torch.Tensor  # (M,) view i of each match
    vj: torch.Tensor  # (M,)
    uv_i: torch.Tensor  # (M, 2) float64
    uv_j: torch.Tensor
    correct: torch.Tensor  # (M,) bool
    known: torch.Tensor  # (M,) bool
    usable: torch.Tensor  # (M,) bool: the pair has >= min_matches matches (the stage's "usable")
    matching: dict

    def subset(self, mask: torch.Tensor) -> Scene:
        cols = {k: getattr(self, k)[mask] for k in ("vi", "vj", "uv_i", "uv_j", "correct", "known", "usable")}
        return dataclasses.replace(self, **cols)


@dataclasses.dataclass
class Cameras:
    K: torch.Tensor  # (V, 3, 3) image pixels
    T: torch.Tensor  # (V, 4, 4)
    depth: torch.Tensor  # (V, h, w) at any resolution, nan where invalid


def _load_scene(preset: str, trajectory: str, seed: int, views: int, hw: tuple[int, int], cache: Path) -> Scene:
    from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate
    from selfgeom.matching import MatcherConfig, create_matcher
    from selfgeom.matching.base import load_image_rgb
    from selfgeom.matching.quality import label_scene_matches

    cfg = SyntheticSceneConfig.preset(
        preset, width=hw[1], height=hw[0], n_views=views, gt_points=0, seed=seed, trajectory=trajectory
    )
    manifest = load_or_generate(cfg, cache)
    K = torch.tensor([v.gt.K for v in manifest.views], dtype=torch.float64)
    T = torch.tensor([v.gt.cam_from_world for v in manifest.views], dtype=torch.float64)
    D = torch.from_numpy(np.stack([np.load(manifest.resolve(v.gt.depth_path)) for v in manifest.views])).double()
    D = torch.where(D > 0, D, torch.full_like(D, float("nan")))
    images = [load_image_rgb(manifest.resolve(v.image_path)) for v in manifest.views]
    t = time.perf_counter()
    sm = create_matcher(MatcherConfig(backend="sift", max_keypoints=4096, device="cpu")).match_manifest(manifest)
    match_s = time.perf_counter() - t
    labels = label_scene_matches(
        sm, K, T, D, hw, threshold_px=THRESHOLD_PX, occlusion_rel_tol=OCCLUSION_REL_TOL
    )
    cat = dataclasses.asdict(labels)
    summary = sm.summary()
    matching = {
        "match_s": match_s,
        "pairs_all": summary["num_pairs"],
        "pairs_usable": summary["num_usable_pairs"],
        "matches_all_pairs": summary["num_matches"],
        "matches_usable_pairs": int(cat["usable"].sum()),
        "keypoints_mean": float(np.mean([k.shape[0] for k in sm.keypoints_px])),
    }
    return Scene(manifest.scene_id, hw, images, K, T, D, matching=matching, **cat)


def _depth_at(depth: torch.Tensor, uv_px: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Depth map ``(h, w)`` (any resolution) at image pixels ``uv_px`` ``(N, 2)``: edge-aware read."""
    from selfgeom.matching.filtering import sample_depth

    h, w = depth.shape
    s = torch.tensor([w / image_hw[1], h / image_hw[0]], dtype=uv_px.dtype)
    uv = (uv_px + 0.5) * s - 0.5
    near = sample_depth(depth, uv, mode="nearest")
    lin = sample_depth(depth, uv, mode="bilinear")
    return torch.where(torch.isfinite(lin) & ((lin - near).abs() <= 0.01 * near), lin, near)


def _smooth_field(hw: tuple[int, int], std: float, gen: torch.Generator) -> torch.Tensor:
    coarse = torch.randn(1, 1, 3, 4, generator=gen, dtype=torch.float64)
    field = F.interpolate(coarse, size=hw, mode="bilinear", align_corners=True)[0, 0]
    return std * (field - field.mean()) / field.std()


def _noisy_gt(scene: Scene, rot_deg: float, trans_rel: float, depth_std: float, seed: int) -> Cameras:
    from selfgeom.geometry.camera import camera_centers
    from selfgeom.geometry.so3 import axis_angle_to_rotmat

    gen = torch.Generator().manual_seed(seed)
    V = scene.T.shape[0]
    scale = float(torch.nanmedian(scene.D))
    rot_std_rad = math.radians(rot_deg) / math.sqrt(3)  # per axis, so the RMS angle is rot_deg
    dR = axis_angle_to_rotmat(torch.randn(V, 3, generator=gen, dtype=torch.float64) * rot_std_rad)
    centre_std = trans_rel * scale / math.sqrt(3)
    centres = camera_centers(scene.T) + torch.randn(V, 3, generator=gen, dtype=torch.float64) * centre_std
    T = torch.eye(4, dtype=torch.float64).repeat(V, 1, 1)
    T[:, :3, :3] = dR @ scene.T[:, :3, :3]
    T[:, :3, 3] = -(T[:, :3, :3] @ centres[..., None])[..., 0]
    D = torch.stack([d * (1.0 + _smooth_field(scene.hw, depth_std, gen)) for d in scene.D])
    return Cameras(scene.K.clone(), T, D)


def _sg_tiny(scene: Scene, adapter) -> tuple[Cameras, dict]:
    from selfgeom.eval.depth import median_scaled_depth_metrics
    from selfgeom.eval.pose import evaluate_poses
    from selfgeom.geometry.camera import scale_intrinsics

    t = time.perf_counter()
    inputs = adapter.preprocess(scene.images)
    with torch.no_grad():
        out = adapter(inputs)
    forward_s = time.perf_counter() - t
    K = scale_intrinsics(out.K.double(), inputs.input_hw, scene.hw)
    depth = out.depth.double()
    pose = evaluate_poses(out.cam_from_world.double(), scene.T)
    up = F.interpolate(depth[:, None], size=scene.hw, mode="bilinear", align_corners=False)[:, 0]
    gt = torch.nan_to_num(scene.D, nan=0.0).numpy()
    depth_q = median_scaled_depth_metrics(up.numpy(), gt, gt > 0)
    quality = {
        "forward_s": forward_s,
        "input_hw": list(inputs.input_hw),
        **{k: float(v) for k, v in pose.auc.items()},
        "rel_rotation_err_deg_median": float(np.median(pose.errors.rotation_deg)),
        "rel_translation_err_deg_median": float(np.median(pose.errors.translation_deg)),
        "focal_rel_err_mean": float(((K[:, 0, 0] - scene.K[:, 0, 0]).abs() / scene.K[:, 0, 0]).mean()),
        "abs_rel_median_scaled": float(depth_q["abs_rel_median_scaled"]),
    }
    return Cameras(K, out.cam_from_world.double(), depth), quality


def _inputs(scene: Scene, cams: Cameras) -> dict[str, torch.Tensor]:
    """Per-match cameras of one scene-wide list (``F_{i<-j}``, view ``j`` is the MVC source)."""
    from selfgeom.geometry.epipolar import fundamental_from_poses

    depth_j = torch.empty(scene.vj.shape, dtype=torch.float64)
    for v in range(cams.T.shape[0]):
        sel = scene.vj == v
        if sel.any():
            depth_j[sel] = _depth_at(cams.depth[v], scene.uv_j[sel], scene.hw)
    Ki, Ti, Kj, Tj = cams.K[scene.vi], cams.T[scene.vi], cams.K[scene.vj], cams.T[scene.vj]
    return {
        "F_ij": fundamental_from_poses(Ki, Ti, Kj, Tj),
        "depth_j_at_uv": depth_j,
        "K_i": Ki,
        "cam_from_world_i": Ti,
        "K_j": Kj,
        "cam_from_world_j": Tj,
    }


def _run_filter(scene: Scene, inputs: dict[str, torch.Tensor], config) -> tuple[torch.Tensor, dict]:
    from selfgeom.matching.filtering import filter_matches

    out = filter_matches(scene.uv_i, scene.uv_j, **inputs, config=config)
    thr = {
        "ec_threshold_px": float(out.ec.threshold_px) if out.ec is not None else None,
        "mvc_threshold_px": float(out.mvc.threshold_px) if out.mvc is not None else None,
    }
    return out.keep, thr


def _quality(scenes: list[Scene], keeps: list[torch.Tensor]) -> dict:
    from selfgeom.matching.quality import filter_quality

    correct = torch.cat([s.correct for s in scenes])
    known = torch.cat([s.known for s in scenes])
    keep = torch.cat(keeps)
    q = filter_quality(correct, keep, known)
    q["n_kept"] = int(keep.sum())
    q["n_kept_unknown"] = int((keep & ~known).sum())
    q.pop("n_correct_raw")
    return q


def _residual_stats(scene: Scene, inputs: dict[str, torch.Tensor]) -> dict:
    from selfgeom.matching.filtering import ec_residuals, mvc_residuals

    ec = ec_residuals(scene.uv_i, scene.uv_j, inputs["F_ij"])
    mvc = mvc_residuals(
        scene.uv_j,
        scene.uv_i,
        inputs["depth_j_at_uv"],
        inputs["K_j"],
        inputs["cam_from_world_j"],
        inputs["K_i"],
        inputs["cam_from_world_i"],
    )
    wrong = scene.known & ~scene.correct

    def med(x: torch.Tensor) -> float:
        x = x[torch.isfinite(x)]
        return float(x.median()) if x.numel() else float("nan")

    return {
        "ec_median_correct_px": med(ec[scene.correct]),
        "ec_median_wrong_px": med(ec[wrong]),
        "mvc_median_correct_px": med(mvc[scene.correct]),
        "mvc_median_wrong_px": med(mvc[wrong]),
    }


def _sweep_config(k_ec: float, k_mvc: float):
    from selfgeom.matching.filtering import FilterConfig

    base = FilterConfig()
    return base.replace(ec=base.ec.replace(k=k_ec), mvc=base.mvc.replace(k=k_mvc))


def _env() -> dict:
    import cv2

    from selfgeom.models.sg_tiny.adapter import default_weights_path

    weights = default_weights_path()
    try:
        head = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        head = "unknown"
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "platform": platform.platform(),
        "load_average_1m_at_end": os.getloadavg()[0],
        "git_head": head,
        "sg_tiny_weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
    }


def _evaluate(scenes: list[Scene], inputs: dict[str, list[dict[str, torch.Tensor]]], ks: list[float]) -> dict:
    """Ablation rows, the ``k`` sweep and grid, and residual statistics of one set of matches."""
    from selfgeom.matching.filtering import FilterConfig

    ablation: dict[str, dict] = {}
    for src in SOURCES:
        ablation[src] = {}
        for row in ROWS:
            runs = [_run_filter(s, x, FilterConfig.preset(row)) for s, x in zip(scenes, inputs[src])]
            q = _quality(scenes, [keep for keep, _ in runs])
            for key in ("ec_threshold_px", "mvc_threshold_px"):
                vals = [thr[key] for _, thr in runs]
                q[f"{key}_mean"] = None if vals[0] is None else float(np.mean(vals))
                q[f"{key}_per_scene"] = vals
            ablation[src][row] = q
    k_sweep: dict[str, list] = {}
    k_grid: dict[str, list] = {}
    for src in SOURCES:
        grid = []
        for k_ec in ks:
            for k_mvc in ks:
                cfg = _sweep_config(k_ec, k_mvc)
                keeps = [_run_filter(s, x, cfg)[0] for s, x in zip(scenes, inputs[src])]
                grid.append({"k_ec": k_ec, "k_mvc": k_mvc, **_quality(scenes, keeps)})
        k_grid[src] = grid
        k_sweep[src] = [{"k": g["k_ec"], **g} for g in grid if g["k_ec"] == g["k_mvc"]]
    best_k = {src: max(k_sweep[src], key=lambda r: r["f1"])["k"] for src in SOURCES}
    noisy_f1 = [float(np.mean([k_sweep[src][n]["f1"] for src in NOISE])) for n in range(len(ks))]
    chosen = ks[int(np.argmax(noisy_f1))]
    k_grid_best = {}
    for src in SOURCES:
        g = max(k_grid[src], key=lambda r: r["f1"])
        k_grid_best[src] = {"k_ec": g["k_ec"], "k_mvc": g["k_mvc"], "f1": g["f1"]}
    residuals = {}
    for src in SOURCES:
        per = [_residual_stats(s, x) for s, x in zip(scenes, inputs[src])]
        residuals[src] = {k: float(np.nanmedian([p[k] for p in per])) for k in per[0]}
    correct = torch.cat([s.correct for s in scenes])
    known = torch.cat([s.known for s in scenes])
    return {
        "matches": {
            "n": int(correct.numel()),
            "n_known": int(known.sum()),
            "n_unknown": int((~known).sum()),
            "n_correct": int(correct.sum()),
            "raw_precision": float(correct.sum()) / float(known.sum()),
        },
        "ablation": ablation,
        "k_sweep": k_sweep,
        "noisy_mean_f1_per_k": noisy_f1,
        "k_grid": k_grid,
        "k_grid_best": k_grid_best,
        "best_k": best_k,
        "chosen_k": chosen,
        "residuals_median_of_scene_medians_px": residuals,
    }


def _print_tables(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=170)
    ks = result["config"]["k"]
    for name, ev in result["pair_sets"].items():
        m = ev["matches"]
        console.print(
            f"\n[bold]pairs: {name} ({result['config']['pair_sets'][name]}): {m['n']} matches, {m['n_known']} with "
            f"known GT ({m['n_unknown']} unknown), {m['n_correct']} correct at {THRESHOLD_PX:g} px, raw precision "
            f"{m['raw_precision']:.3f}[/bold]"
        )
        table = Table(title=f"Filtering ablation, default FilterConfig presets, pooled over scenes [{name} pairs]")
        for col in ("source", "filter", "kept", "kept unknown", "precision", "recall", "F1", "EC thr px", "MVC thr px"):
            table.add_column(col, justify="right")
        for src in SOURCES:
            for row in ROWS:
                r = ev["ablation"][src][row]
                ec, mvc = r["ec_threshold_px_mean"], r["mvc_threshold_px_mean"]
                table.add_row(
                    src,
                    ROW_NAMES[row],
                    str(r["n_kept"]),
                    str(r["n_kept_unknown"]),
                    f"{r['precision']:.3f}",
                    f"{r['recall']:.3f}",
                    f"{r['f1']:.3f}",
                    "-" if ec is None else f"{ec:.2f}",
                    "-" if mvc is None else f"{mvc:.2f}",
                )
            table.add_section()
        console.print(table)
        table = Table(title=f"EC+MVC, MAD multiple k for both filters: precision / recall / F1 [{name} pairs]")
        table.add_column("source")
        for k in ks:
            table.add_column(f"k={k:g}", justify="right")
        table.add_column("best k", justify="right")
        for src in SOURCES:
            cells = [f"{r['precision']:.3f}/{r['recall']:.3f}/{r['f1']:.3f}" for r in ev["k_sweep"][src]]
            table.add_row(src, *cells, f"{ev['best_k'][src]:g}")
        table.add_row("mean of noisy", *(f"{f:.4f}" for f in ev["noisy_mean_f1_per_k"]), f"{ev['chosen_k']:g}")
        console.print(table)
        table = Table(title=f"Best (k_ec, k_mvc) of the grid [{name} pairs]; median residuals px (correct / wrong)")
        for col in ("source", "k_ec", "k_mvc", "F1", f"F1 at chosen k={result['chosen_k']:g}", "EC", "MVC"):
            table.add_column(col, justify="right")
        for src in SOURCES:
            g = ev["k_grid_best"][src]
            r = ev["residuals_median_of_scene_medians_px"][src]
            table.add_row(
                src,
                f"{g['k_ec']:g}",
                f"{g['k_mvc']:g}",
                f"{g['f1']:.3f}",
                f"{next(r for r in ev['k_sweep'][src] if r['k'] == result['chosen_k'])['f1']:.3f}",
                f"{r['ec_median_correct_px']:.2f} / {r['ec_median_wrong_px']:.2f}",
                f"{r['mvc_median_correct_px']:.2f} / {r['mvc_median_wrong_px']:.2f}",
            )
        console.print(table)
    q = result["sg_tiny_quality_mean"]
    console.print(
        f"sg-tiny on these scenes (mean of {len(result['scenes'])}): AUC@3 {q['auc03']:.3f}, AUC@30 {q['auc30']:.3f}, "
        f"median relative rotation error {q['rel_rotation_err_deg_median']:.1f} deg, translation direction "
        f"{q['rel_translation_err_deg_median']:.1f} deg, focal error {100 * q['focal_rel_err_mean']:.1f} %, "
        f"median-scaled depth AbsRel {q['abs_rel_median_scaled']:.3f}"
    )
    console.print(
        f"[bold]chosen k = {result['chosen_k']:g}[/bold] ({result['choice_rule']}); runtime {result['runtime_s']:.0f} s"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0])
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--hw", type=int, nargs=2, default=[240, 320], metavar=("H", "W"))
    parser.add_argument("--cache", type=Path, default=REPO / ".cache" / "bench_filtering")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_filtering.json")
    args = parser.parse_args(argv)
    from selfgeom.matching.filtering import FilterConfig
    from selfgeom.models.registry import get_adapter

    t0 = time.perf_counter()
    hw = (args.hw[0], args.hw[1])
    scenes = [_load_scene(p, tr, s, args.views, hw, args.cache) for p, tr, s in SCENES]
    adapter = get_adapter("sg-tiny")
    sg_quality = []
    inputs: dict[str, list[dict[str, torch.Tensor]]] = {src: [] for src in SOURCES}
    for n, scene in enumerate(scenes):
        cams, quality = _sg_tiny(scene, adapter)
        sg_quality.append(quality)
        inputs["sg-tiny"].append(_inputs(scene, cams))
        for level, (src, noise) in enumerate(NOISE.items()):
            inputs[src].append(_inputs(scene, _noisy_gt(scene, *noise, seed=1000 * SCENES[n][2] + level)))
        inputs["gt"].append(_inputs(scene, Cameras(scene.K, scene.T, scene.D)))
    usable_inputs = {
        src: [{k: v[s.usable] for k, v in x.items()} for s, x in zip(scenes, xs)] for src, xs in inputs.items()
    }
    pair_sets = {
        "all": _evaluate(scenes, inputs, args.k),
        "usable": _evaluate([s.subset(s.usable) for s in scenes], usable_inputs, args.k),
    }
    result = {
        "benchmark": "bench_filtering",
        "env": _env(),
        "config": {
            "scenes": [
                {"preset": p, "trajectory": tr, "seed": s, "scene_id": sc.name, **sc.matching}
                for (p, tr, s), sc in zip(SCENES, scenes)
            ],
            "views": args.views,
            "image_hw": list(hw),
            "matcher": MATCHER,
            "pair_sets": {
                "all": "every pair with at least one match (the paper matches all pairs)",
                "usable": "pairs with >= MatcherConfig.min_matches matches (SceneMatches.usable_pairs)",
            },
            "correct_threshold_px": THRESHOLD_PX,
            "occlusion_rel_tol": OCCLUSION_REL_TOL,
            "noise": {
                src: {"rot_rms_deg": n[0], "centre_rms_rel_median_depth": n[1], "depth_field_std": n[2]}
                for src, n in NOISE.items()
            },
            "noise_seeds": "1000 * scene seed + level (0 low, 1 high)",
            "k": args.k,
            "filter_config_default": FilterConfig().to_dict(),
            "thresholds": "one scene-wide threshold per filter and scene (flat list, per-match cameras)",
        },
        "scenes": [sc.name for sc in scenes],
        "pair_sets": pair_sets,
        "chosen_k": pair_sets["all"]["chosen_k"],
        "choice_rule": "on all pairs, the k (same for EC and MVC) maximising the mean pooled EC+MVC F1 of "
        "gt-noise-low and gt-noise-high",
        "sg_tiny_quality_per_scene": sg_quality,
        "sg_tiny_quality_mean": {
            k: float(np.mean([q[k] for q in sg_quality])) for k in sg_quality[0] if k != "input_hw"
        },
    }
    result["runtime_s"] = time.perf_counter() - t0
    result["env"]["load_average_1m_at_end"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, sort_keys=True))
    _print_tables(result)
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
