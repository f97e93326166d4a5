"""Matching benchmark: selfgeom's matchers against pycolmap's SIFT extraction + exhaustive matching.

Two suites (``--suite``), each written to its own JSON:

``real`` (``benchmarks/results/bench_matching_real.json``): the scenes of ``../shared/data/real``
(fountain-P11, 11 views 3072x2048; templeSparseRing, 16 views 640x480, a ring) with GT cameras
only, all pairs, every matcher in one run on one torch thread (pycolmap on one thread too): SIFT
(selfgeom), ALIKED + LightGlue (the default; again on two threads, both cores of the target
machine, for the wall clock a user's run sees), ALIKED + LightGlue with the ``fast`` preset, DISK +
LightGlue, and pycolmap's SIFT (``match_exhaustive`` without geometric verification). Budget
``--real-keypoints`` (2048) per view, the long side shrunk to ``--real-max-side`` (1024) px
(templeSparseRing stays 640 px). Per matcher and scene: extraction time per image, matching time
per pair, time per pair (extraction amortised over the pairs), each in wall-clock and in CPU
seconds of the process (on one thread the time a free core takes; the wall clock also counts the
machine's other users); matches per pair; correct matches per pair (GT Sampson error below
``--real-threshold`` (2) px *at the extraction resolution*, i.e. 6 px of fountain's full-resolution
images); precision (correct / matches); recall (correct / keypoints of the view with fewer: the GT
has no depth, so the matchable keypoints are unknown and this is the matching score); pairs with
>= 100 correct; and the same for the wide pairs (view gap >= 4, on templeSparseRing's ring counted
both ways).

``synthetic`` (``benchmarks/results/bench_matching.json``): the SIFT matcher against pycolmap on
synthetic indoor scenes from :mod:`selfgeom.datasets.synthetic` (preset ``eval-indoor`` at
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

Usage: ``python benchmarks/bench_matching.py [--suite real synthetic] [--views 20 40] [--max-keypoints 4096]``.
Prints the tables and writes the JSON files.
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
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # after torch: its OMP_NUM_THREADS default does not change this script's threads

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


def _colmap_extract(
    db: Path, image_dir: Path, names: list[str], budget: int, max_image_size: int | None = None, threads: int = -1
) -> float:
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = budget
    opts.num_threads = threads
    if max_image_size is not None:
        opts.max_image_size = max_image_size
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


def _colmap_match(db: Path, *, verify: bool, pairs_txt: Path | None = None, threads: int = -1) -> float:
    import pycolmap

    mopts = pycolmap.FeatureMatchingOptions()
    mopts.skip_geometric_verification = not verify
    mopts.num_threads = threads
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
    matcher = SiftMatcher(MatcherConfig(backend="sift", max_keypoints=budget, device="cpu"))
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


# ---------------------------------------------------------------------------------------- real suite
REAL_SCENES = ("fountain-P11", "templeSparseRing")
WIDE_GAP = 4


def _real_manifest(root: Path):
    from selfgeom.datasets.middlebury import load_middlebury
    from selfgeom.datasets.strecha import load_strecha

    if (root / "gt_dense_cameras").is_dir():
        return load_strecha(root, max_frames=None), False
    return load_middlebury(root, max_frames=None), True


def _gap(i: int, j: int, n: int, ring: bool) -> int:
    d = abs(i - j)
    return min(d, n - d) if ring else d


def _pair_rows(keypoints, pairs, K, T, thr_px: list[float], ring: bool) -> list[dict]:
    """Per pair: matches, correct (GT Sampson error <= the pair's threshold), keypoints, view gap."""
    from selfgeom.matching.quality import epipolar_errors

    n = len(keypoints)
    rows = []
    for i, j, a, b in pairs:
        uv_i = torch.from_numpy(keypoints[i][a]).double()
        uv_j = torch.from_numpy(keypoints[j][b]).double()
        err = epipolar_errors(uv_i, uv_j, K[i], T[i], K[j], T[j]) if len(a) else torch.zeros(0)
        rows.append(
            {
                "i": i,
                "j": j,
                "gap": _gap(i, j, n, ring),
                "matches": int(len(a)),
                "correct": int((err <= thr_px[i]).sum()),
                "min_keypoints": int(min(keypoints[i].shape[0], keypoints[j].shape[0])),
            }
        )
    return rows


def _summary(rows: list[dict]) -> dict:
    m = sum(r["matches"] for r in rows)
    c = sum(r["correct"] for r in rows)
    k = sum(r["min_keypoints"] for r in rows)
    n = max(len(rows), 1)
    return {
        "pairs": len(rows),
        "matches_per_pair": m / n,
        "correct_per_pair": c / n,
        "precision": c / m if m else float("nan"),
        "recall": c / k if k else float("nan"),
        "pairs_100_correct": sum(r["correct"] >= 100 for r in rows),
    }


def _matcher_record(
    config: Mapping[str, Any],
    long_side_px: int,
    kps: Sequence[np.ndarray],
    rows: list[dict[str, Any]],
    timing: tuple[float, float, float, float],
    n_images: int,
    n_pairs: int,
) -> dict[str, Any]:
    """One matcher's entry: ``timing`` is (extract wall s, match wall s, extract CPU s, match CPU s)."""
    t_ext, t_match, c_ext, c_match = timing
    return {
        "config": dict(config),
        "extraction_long_side_px": long_side_px,
        "keypoints_mean": float(np.mean([k.shape[0] for k in kps])),
        "extract_s_per_image": t_ext / n_images,
        "match_s_per_pair": t_match / n_pairs,
        "s_per_pair": (t_ext + t_match) / n_pairs,
        "total_s": t_ext + t_match,
        "cpu": _cpu(c_ext, c_match, n_images, n_pairs),
        "all": _summary(rows),
        "wide": _summary([r for r in rows if r["gap"] >= WIDE_GAP]),
        "pairs_detail": rows,
    }


def _cpu(c_ext: float, c_match: float, n_views: int, n_pairs: int) -> dict:
    """The same per-image / per-pair figures in CPU seconds of this process (one thread: the time one
    free core would take; the wall clock also counts the other users of a shared machine)."""
    return {
        "extract_s_per_image": c_ext / n_views,
        "match_s_per_pair": c_match / n_pairs,
        "s_per_pair": (c_ext + c_match) / n_pairs,
    }


def _real_matchers(budget: int, max_side: int) -> dict:
    """name -> (config, torch threads): every matcher on one thread, the default also on both cores."""
    from selfgeom.matching import MatcherConfig

    base = {"max_keypoints": budget, "max_image_side_px": max_side, "device": "cpu", "min_pairs": 0}
    default = MatcherConfig(backend="lightglue", features="aliked", **base)
    return {
        "sift": (MatcherConfig(backend="sift", **base), 1),
        "aliked_lightglue": (default, 1),
        "aliked_lightglue_2_threads": (default, 2),
        "aliked_lightglue_fast": (
            MatcherConfig.preset("fast", backend="lightglue", features="aliked", device="cpu", min_pairs=0),
            1,
        ),
        "disk_lightglue": (MatcherConfig(backend="lightglue", features="disk", **base), 1),
    }


def run_real(root: Path, budget: int, max_side: int, thr: float, only: Sequence[str] = ()) -> dict:
    """Every matcher of the real suite (``only``: those named) on the scene at ``root`` (module docstring)."""
    from selfgeom.matching import create_matcher
    from selfgeom.matching.base import load_image_rgb
    from selfgeom.matching.pairs import all_pairs

    manifest, ring = _real_manifest(root)
    n = len(manifest.views)
    K = torch.tensor([v.gt.K for v in manifest.views], dtype=torch.float64)
    T = torch.tensor([v.gt.cam_from_world for v in manifest.views], dtype=torch.float64)
    paths = [manifest.resolve(v.image_path) for v in manifest.views]
    hw = [(v.height, v.width) for v in manifest.views]
    pairs = all_pairs(n)
    out: dict = {"scene": root.name, "n_views": n, "image_hw": list(hw[0]), "n_pairs": len(pairs), "ring": ring}
    matchers: dict = {}
    for name, (cfg, threads) in _real_matchers(budget, max_side).items():
        if only and name not in only:
            continue
        torch.set_num_threads(threads)
        matcher = create_matcher(cfg)
        images = [load_image_rgb(p) for p in paths]
        scale = [cfg.extraction_scale(h) for h in hw]
        t, c = time.perf_counter(), time.process_time()
        feats = matcher.extract(images)
        t_ext, c_ext = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        res = matcher.match_features(feats, pairs)
        t_match, c_match = time.perf_counter() - t, time.process_time() - c
        kps = [f.keypoints_px for f in feats]
        raw = [(i, j, a.astype(np.int64), b.astype(np.int64)) for (i, j), (a, b, _s) in zip(pairs, res, strict=True)]
        rows = _pair_rows(kps, raw, K, T, [thr / s for s in scale], ring)
        config = {k: v for k, v in cfg.to_dict().items() if k not in ("pairs",)}
        timing = (t_ext, t_match, c_ext, c_match)
        matchers[name] = _matcher_record(config, round(max(hw[0]) * scale[0]), kps, rows, timing, n, len(pairs))
        matchers[name]["torch_threads"] = threads
        del matcher, feats
    torch.set_num_threads(1)
    if not only or "pycolmap_sift" in only:
        # pycolmap SIFT: extraction at the same long side and budget, exhaustive matching, no verification
        with tempfile.TemporaryDirectory(prefix="bench_colmap_real_") as tmp:
            db = Path(tmp) / "db.db"
            names = [p.name for p in paths]
            c = time.process_time()
            t_ext = _colmap_extract(db, paths[0].parent, names, budget, max_image_size=max_side, threads=1)
            c_ext = time.process_time() - c
            c = time.process_time()
            t_match = _colmap_match(db, verify=False, threads=1)
            c_match = time.process_time() - c
            kps, col_pairs = _colmap_matches(db, names)
        by_pair = {(i, j): (a, b) for i, j, a, b in col_pairs}
        empty = np.zeros(0, np.int64)
        raw = [(i, j, *by_pair.get((i, j), (empty, empty))) for i, j in pairs]
        scale = [min(1.0, max_side / max(h)) for h in hw]
        rows = _pair_rows(kps, raw, K, T, [thr / s for s in scale], ring)
        config = {"max_num_features": budget, "max_image_size": max_side, "num_threads": 1, "verification": False}
        timing = (t_ext, t_match, c_ext, c_match)
        matchers["pycolmap_sift"] = _matcher_record(
            config, round(max(hw[0]) * scale[0]), kps, rows, timing, n, len(pairs)
        )
    out["matchers"] = matchers
    return out


REAL_COLUMNS: tuple[tuple[str, str, int | None], ...] = (
    ("scene", "scene", None), ("matcher", "matcher", None), ("kp", "keypoints_mean", 0),
    ("ext s/im", "extract_s_per_image", 2), ("match s/pr", "match_s_per_pair", 2), ("s/pair", "s_per_pair", 2),
    ("cpu s/pr", "cpu.s_per_pair", 2), ("m/pair", "all.matches_per_pair", 0), ("ok/pair", "all.correct_per_pair", 0),
    ("prec", "all.precision", 2), ("recall", "all.recall", 2), (">=100", "pairs_100", None),
    ("wide ok", "wide.correct_per_pair", 0), ("wide prec", "wide.precision", 2),
)  # fmt: skip
"""(header, dotted key in a matcher's record, digits; None: the value as it is) of the real-capture table."""

COLUMNS: tuple[tuple[str, str, int | None], ...] = (
    ("traj", "trajectory", None), ("views", "n_views", 0), ("pairs", "n_pairs_all", 0),
    ("kept", "pruning_depth_maps.n_selected", 0), ("recall", "pruning_depth_maps.recall", 3),
    ("ours all s", "ours_all_s", 1), ("colmap all s", "colmap_all_s", 1), ("ratio", "ratio_all", 2),
    ("ours pr. s", "ours_pruned_s", 1), ("colmap pr. s", "colmap_pruned_s", 1), ("ratio", "ratio_pruned", 2),
    ("colmap+GV s", "colmap_all_verified_s", 1), ("P@2 ours", "ours_quality.precision_2px", 3),
    ("P@2 colmap", "colmap_quality.precision_2px", 3),
)  # fmt: skip
"""The synthetic table's columns, as :data:`REAL_COLUMNS`."""


def table(records: Sequence[Mapping[str, Any]], columns: Sequence[tuple[str, str, int | None]]) -> list[list[str]]:
    """One row of ``columns`` cells per record."""

    def cell(record: Mapping[str, Any], key: str, digits: int | None) -> str:
        value: Any = record
        for part in key.split("."):
            value = value[part]
        return str(value) if digits is None else C.fmt(value, digits)

    return [[cell(r, key, digits) for _, key, digits in columns] for r in records]


def real_records(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One record per scene and matcher for :data:`REAL_COLUMNS`."""
    return [
        {"scene": r["scene"], "matcher": name, "pairs_100": f"{m['all']['pairs_100_correct']}/{m['all']['pairs']}", **m}
        for r in rows
        for name, m in r["matchers"].items()
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", nargs="+", default=["real", "synthetic"], choices=["real", "synthetic"])
    parser.add_argument("--views", type=int, nargs="+", default=[20, 40])
    parser.add_argument(
        "--trajectories", nargs="+", default=["orbit", "walk"], choices=["orbit", "walk", "look_around"]
    )
    parser.add_argument("--max-keypoints", type=int, default=4096)
    parser.add_argument("--cache", type=Path, default=REPO / ".cache" / "bench_matching")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_matching.json")
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "data" / "real")
    parser.add_argument("--real-scenes", nargs="+", default=list(REAL_SCENES))
    parser.add_argument("--real-keypoints", type=int, default=2048)
    parser.add_argument("--real-max-side", type=int, default=1024)
    parser.add_argument("--real-threshold", type=float, default=2.0)
    parser.add_argument(
        "--real-matchers", nargs="+", default=[], help="only these matchers of the real suite (default: all)"
    )
    parser.add_argument("--real-out", type=Path, default=REPO / "benchmarks" / "results" / "bench_matching_real.json")
    args = parser.parse_args(argv)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    if "real" in args.suite:
        C.pin_threads(1)
        scenes = [args.real / s for s in args.real_scenes if (args.real / s).is_dir()]
        if not scenes:
            sys.stdout.write(f"real suite skipped: none of {args.real_scenes} under {args.real}\n")
        else:
            machine_start = C.machine_record()
            rows = [
                run_real(p, args.real_keypoints, args.real_max_side, args.real_threshold, args.real_matchers)
                for p in scenes
            ]
            result = {
                "benchmark": "bench_matching_real",
                "config": {
                    "keypoints": args.real_keypoints,
                    "max_side_px": args.real_max_side,
                    "threshold_px_at_extraction_resolution": args.real_threshold,
                    "wide_gap": WIDE_GAP,
                    "torch_threads": "1, and 2 for aliked_lightglue_2_threads (each matcher's torch_threads)",
                    "scenes": [C.record_path(p) for p in scenes],
                    "goal_s_per_pair": 1.0,
                },
                "definitions": {
                    "correct": "GT Sampson error <= threshold px at the extraction resolution",
                    "precision": "correct / matches",
                    "recall": "correct / keypoints of the pair's view with fewer (matching score; no GT depth)",
                    "s_per_pair": "(extraction of every view + matching of every pair) / pairs, all pairs",
                    "match_s_per_pair": "matching only (LightGlue or nearest neighbours), per pair",
                    "cpu": "the same figures in CPU seconds of the process (one thread)",
                },
                "machine_start": machine_start,
                "machine": C.machine_record(),
                "rows": rows,
            }
            C.write_json("bench_matching_real", result, args.real_out)
            headers = [c[0] for c in REAL_COLUMNS]
            C.print_table("bench_matching on real captures", headers, table(real_records(rows), REAL_COLUMNS))
            print(f"written {args.real_out}")
    if "synthetic" in args.suite:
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
        headers = [c[0] for c in COLUMNS]
        C.print_table(
            "bench_matching on synthetic trajectories: pair pruning vs all pairs", headers, table(rows, COLUMNS)
        )
        print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
