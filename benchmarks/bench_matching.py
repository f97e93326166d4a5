"""Matching benchmark: selfgeom's SIFT matcher against pycolmap's SIFT extraction + exhaustive matching.

Scenes: synthetic indoor scenes from :mod:`selfgeom.datasets.synthetic` (preset ``eval-indoor`` at
640x480, 20 and 40 views, an ``orbit`` (most pairs overlap) and a ``walk`` trajectory, cached under
``.cache/bench_matching``), with exact GT cameras and depth.

Timed, in one process and one run (wall clock, images read from disk in every variant):

- ``ours_all``: :class:`~selfgeom.matching.sift.SiftMatcher` on every pair (the paper's default);
- ``ours_pruned``: covisibility pruning (:func:`~selfgeom.matching.pairs.covisible_pairs`) + matching
  of the kept pairs (overlap >= 0.05 with an occlusion test at 10 %). The GT cameras stand in for
  the *predicted* cameras and the GT depth at 1/4 resolution for the predicted depth (baseline
  predictions do not exist yet);
- ``colmap_all``: ``pycolmap.extract_features`` + ``pycolmap.match_exhaustive`` (CPU), with
  geometric verification skipped (like for like: ratio test + cross check, no RANSAC);
- ``colmap_pruned``: the same extraction + ``pycolmap.match_image_pairs`` on the pruned pairs;
- ``colmap_all_verified``: extraction + ``match_exhaustive`` with COLMAP's default verification.

Both extractors keep at most ``--max-keypoints`` features. Ratios are ``colmap time / our time``
(> 1: we are faster). Quality: precision at 2 px of the raw matches against GT (depth reprojection
with occlusion test; a match to a point the other view cannot see counts as wrong), pooled over
pairs; pair-selection recall of the truly overlapping pairs (GT depth, occlusion test, overlap >= 0.1).

Usage: ``python benchmarks/bench_matching.py [--views 20 40] [--max-keypoints 4096]``. Prints a
table and writes ``benchmarks/results/bench_matching.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def _scene(n_views: int, trajectory: str, cache: Path):
    from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate

    cfg = SyntheticSceneConfig.preset(
        "eval-indoor", width=640, height=480, n_views=n_views, gt_points=2000, seed=11, trajectory=trajectory
    )
    return load_or_generate(cfg, cache)


def _gt(manifest):
    K = torch.tensor([v.gt.K for v in manifest.views], dtype=torch.float64)
    T = torch.tensor([v.gt.cam_from_world for v in manifest.views], dtype=torch.float64)
    D = torch.from_numpy(np.stack([np.load(manifest.resolve(v.gt.depth_path)) for v in manifest.views])).double()
    D = torch.where(D > 0, D, torch.full_like(D, float("nan")))
    return K, T, D


def _precision(keypoints, pairs, K, T, D, hw, thr=2.0):
    """Pooled precision of raw matches: ``pairs`` is a list of ``(i, j, idx_i, idx_j)``."""
    from selfgeom.matching.quality import gt_reprojection, pair_match_quality

    total = None
    for i, j, a, b in pairs:
        kp_i = torch.from_numpy(keypoints[i]).double()
        kp_j = torch.from_numpy(keypoints[j]).double()
        uv, visible, known = gt_reprojection(kp_i, D[i], K[i], T[i], K[j], T[j], hw, depth_j=D[j])
        q, _, _ = pair_match_quality(
            kp_i, kp_j, torch.from_numpy(a), torch.from_numpy(b), uv, visible, thr, gt_known=known
        )
        total = q if total is None else total + q
    return {
        "precision_2px": total.precision if total else float("nan"),
        "n_matches": total.n_matches if total else 0,
    }


def _colmap_extract(db: Path, image_dir: Path, names: list[str], budget: int) -> float:
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = budget
    t = time.perf_counter()
    pycolmap.extract_features(
        db,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=pycolmap.ImageReaderOptions(camera_model="PINHOLE"),
        extraction_options=opts,
        device=pycolmap.Device.cpu,
    )
    return time.perf_counter() - t


def _colmap_match(db: Path, *, verify: bool, pairs_txt: Path | None = None) -> float:
    import pycolmap

    mopts = pycolmap.FeatureMatchingOptions()
    mopts.skip_geometric_verification = not verify
    t = time.perf_counter()
    if pairs_txt is None:
        pycolmap.match_exhaustive(db, matching_options=mopts, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_image_pairs(
            db,
            matching_options=mopts,
            pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pairs_txt)),
            device=pycolmap.Device.cpu,
        )
    return time.perf_counter() - t


def _colmap_matches(db: Path, names: list[str]):
    """Keypoints (centre-origin: COLMAP's corner-origin minus 0.5) and raw matches per pair."""
    import pycolmap

    with pycolmap.Database.open(db) as d:
        by_name = {im.name: im.image_id for im in d.read_all_images()}
        ids = [by_name[n] for n in names]
        kps = [np.asarray(d.read_keypoints(i))[:, :2].astype(np.float32) - 0.5 for i in ids]
        pairs = []
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                if d.exists_matches(ids[a], ids[b]):
                    m = np.asarray(d.read_matches(ids[a], ids[b]))
                    if m.size:
                        pairs.append((a, b, m[:, 0].astype(np.int64), m[:, 1].astype(np.int64)))
    return kps, pairs


def _prune(T: torch.Tensor, K: torch.Tensor, hw: tuple[int, int], D: torch.Tensor):
    """The pruning under test: 1/4-resolution depth maps, occlusion test, overlap >= 0.05."""
    from selfgeom.matching.pairs import covisible_pairs

    return covisible_pairs(T, K, hw, depth_maps=D[:, ::4, ::4], min_overlap=0.05, occlusion_rel_tol=0.1)


def run(n_views: int, trajectory: str, budget: int, cache: Path) -> dict:
    from selfgeom.matching import MatcherConfig
    from selfgeom.matching.pairs import covisible_pairs, pair_selection_recall
    from selfgeom.matching.sift import SiftMatcher

    manifest = _scene(n_views, trajectory, cache)
    names = [Path(v.image_path).name for v in manifest.views]
    image_dir = manifest.resolve(manifest.views[0].image_path).parent
    hw = (manifest.views[0].height, manifest.views[0].width)
    K, T, D = _gt(manifest)
    matcher = SiftMatcher(MatcherConfig(max_keypoints=budget, device="cpu"))
    n_all = n_views * (n_views - 1) // 2
    out: dict = {
        "n_views": n_views,
        "trajectory": trajectory,
        "image_hw": list(hw),
        "n_pairs_all": n_all,
        "scene": manifest.scene_id,
    }

    t = time.perf_counter()
    sm_all = matcher.match_manifest(manifest)
    out["ours_all_s"] = time.perf_counter() - t

    t = time.perf_counter()
    cov = _prune(T, K, hw, D)
    t_cov = time.perf_counter() - t
    sm_cov = matcher.match_manifest(manifest, pairs=cov.as_list())
    out["ours_pruned_s"] = time.perf_counter() - t
    out["covisibility_s"] = t_cov

    truth = covisible_pairs(T, K, hw, depth_maps=D, min_overlap=0.1, grid=(32, 24), occlusion_rel_tol=0.03)
    near, far = np.nanpercentile(D.numpy(), [1, 99])
    cov_range = covisible_pairs(T, K, hw, depth_range=(float(near), float(far)), min_overlap=0.02)
    out["pairs_true"] = int(truth.pairs.shape[0])
    out["pruning_depth_maps"] = pair_selection_recall(cov.pairs, truth.pairs, n_views)
    out["pruning_depth_range"] = pair_selection_recall(cov_range.pairs, truth.pairs, n_views)
    out["pruning_depth_range"]["depth_range"] = [float(near), float(far)]

    ours_pairs = [(p.i, p.j, p.idx_i.astype(np.int64), p.idx_j.astype(np.int64)) for p in sm_all.pairs]
    out["ours_quality"] = _precision(sm_all.keypoints_px, ours_pairs, K, T, D, hw)
    out["ours_quality"]["usable_pairs"] = len(sm_all.usable_pairs())
    out["ours_quality"]["usable_pairs_pruned"] = len(sm_cov.usable_pairs())
    out["ours_keypoints_mean"] = float(np.mean([k.shape[0] for k in sm_all.keypoints_px]))

    with tempfile.TemporaryDirectory(prefix="bench_colmap_") as tmp:
        tmp = Path(tmp)
        db = tmp / "all.db"
        t_ext = _colmap_extract(db, image_dir, names, budget)
        shutil.copy(db, tmp / "pruned.db")
        shutil.copy(db, tmp / "verified.db")
        t_match = _colmap_match(db, verify=False)
        pairs_txt = tmp / "pairs.txt"
        pairs_txt.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in cov.as_list()))
        t = time.perf_counter()
        _prune(T, K, hw, D)
        t_cov2 = time.perf_counter() - t
        t_match_pruned = _colmap_match(tmp / "pruned.db", verify=False, pairs_txt=pairs_txt)
        t_match_verified = _colmap_match(tmp / "verified.db", verify=True)
        kps, col_pairs = _colmap_matches(db, names)
    out["colmap_extract_s"] = t_ext
    out["colmap_all_s"] = t_ext + t_match
    out["colmap_pruned_s"] = t_ext + t_cov2 + t_match_pruned
    out["colmap_all_verified_s"] = t_ext + t_match_verified
    out["colmap_quality"] = _precision(kps, col_pairs, K, T, D, hw)
    out["colmap_keypoints_mean"] = float(np.mean([k.shape[0] for k in kps]))
    out["ratio_all"] = out["colmap_all_s"] / out["ours_all_s"]
    out["ratio_pruned"] = out["colmap_pruned_s"] / out["ours_pruned_s"]
    out["ratio_verified_vs_ours_all"] = out["colmap_all_verified_s"] / out["ours_all_s"]
    out["speedup_pruning_ours"] = out["ours_all_s"] / out["ours_pruned_s"]
    return out


def _table(rows: list[dict]) -> str:
    head = (
        f"{'traj':>6} {'views':>5} {'pairs':>5} {'kept':>5} {'recall':>6} | {'ours all':>8} {'colmap all':>10} {'ratio':>5} | "
        f"{'ours pr.':>8} {'colmap pr.':>10} {'ratio':>5} | {'colmap+GV':>9} | {'P@2 ours':>8} {'P@2 colmap':>10}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['trajectory']:>6} {r['n_views']:>5} {r['n_pairs_all']:>5} {int(r['pruning_depth_maps']['n_selected']):>5} "
            f"{r['pruning_depth_maps']['recall']:>6.3f} | {r['ours_all_s']:>7.1f}s {r['colmap_all_s']:>9.1f}s "
            f"{r['ratio_all']:>5.2f} | {r['ours_pruned_s']:>7.1f}s {r['colmap_pruned_s']:>9.1f}s {r['ratio_pruned']:>5.2f} | "
            f"{r['colmap_all_verified_s']:>8.1f}s | {r['ours_quality']['precision_2px']:>8.3f} "
            f"{r['colmap_quality']['precision_2px']:>10.3f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[20, 40])
    parser.add_argument(
        "--trajectories", nargs="+", default=["orbit", "walk"], choices=["orbit", "walk", "look_around"]
    )
    parser.add_argument("--max-keypoints", type=int, default=4096)
    parser.add_argument("--cache", type=Path, default=REPO / ".cache" / "bench_matching")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_matching.json")
    args = parser.parse_args(argv)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    rows = [run(n, traj, args.max_keypoints, args.cache) for traj in args.trajectories for n in args.views]
    env = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "pycolmap": pycolmap.__version__,
        "cpu_count": os.cpu_count(),
        "load_average_1m_at_end": os.getloadavg()[0],
        "machine": platform.machine(),
        "note": "GT cameras and 1/4-resolution GT depth stand in for predicted cameras/depth in the pruning",
    }
    result = {"benchmark": "bench_matching", "max_keypoints": args.max_keypoints, "env": env, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, sort_keys=True))
    sys.stdout.write(_table(rows) + f"\n\nwritten {args.out}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
