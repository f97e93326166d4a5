"""Pair selection for long captures: a synthetic 100-view indoor walk through the match stage, and the
poses its matches give on a 20-view subset against all-pairs matching of that subset.

Scene: :mod:`selfgeom.datasets.synthetic`, preset ``eval-indoor`` with a ``walk`` trajectory,
``--views`` (100) views at ``--width`` x ``--height`` (640x480), seed 200160, cached under
``.cache/benchmarks/scenes``; GT cameras and depth.

1. The match stage with the default matcher config (``--preset`` picks a ``MatcherConfig`` preset
   instead) on all views: the ``auto`` pair selection takes sequential + retrieval pairs above
   ``all_pairs_max_views`` views (``--window`` / ``--retrieval-k`` change that selection). Timed as
   a whole (wall clock and CPU seconds of the process, on one thread the time a free core takes;
   the feature cache starts empty); goal 5 min. The selected pairs' recall of the truly
   overlapping ones (GT depth, occlusion test, overlap >= 0.1) is reported with their count.
2. The subset: every ``views / 20``-th view. (a) ``selected``: SfM (pycolmap incremental mapping,
   GT intrinsics kept fixed, geometric verification of the matches) of the whole capture from the
   stage's matches; (b) ``all_pairs``: the same matcher on every pair of the subset alone, then
   SfM of the subset. Both are scored on the subset's cameras with the DA3 pose AUC (a view that
   is not registered makes each of its pairs a miss).

Usage: ``python benchmarks/bench_pairs.py [--views 100] [--preset fast] [--threads 2]``. Prints a table and
writes ``benchmarks/results/bench_pairs.json`` (``bench_pairs_<preset>.json`` with ``--preset``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

SEED = 200160
SUBSET_VIEWS = 20


def _scene(n_views: int, width: int, height: int):
    from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate

    cfg = SyntheticSceneConfig.preset(
        "eval-indoor", n_views=n_views, width=width, height=height, trajectory="walk", seed=SEED, gt_points=0
    )
    return load_or_generate(cfg, C.CACHE / "scenes")


def _gt(manifest) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    K = torch.tensor([v.gt.K for v in manifest.views], dtype=torch.float64)
    T = torch.tensor([v.gt.cam_from_world for v in manifest.views], dtype=torch.float64)
    D = torch.from_numpy(np.stack([np.load(manifest.resolve(v.gt.depth_path)) for v in manifest.views])).double()
    return K, T, torch.where(D > 0, D, torch.full_like(D, float("nan")))


def _sfm(
    work: Path,
    image_dir: Path,
    names: list[str],
    K: torch.Tensor,
    keypoints: list[np.ndarray],
    pairs: list[tuple[int, int, np.ndarray, np.ndarray]],
) -> dict[str, np.ndarray]:
    """pycolmap SfM from given matches; returns ``cam_from_world`` (4x4) of each registered view by name."""
    import pycolmap

    db = work / "db.db"
    with pycolmap.Database.open(db):
        pass
    fx, fy, cx, cy = float(K[0, 0, 0]), float(K[0, 1, 1]), float(K[0, 0, 2]), float(K[0, 1, 2])
    reader = pycolmap.ImageReaderOptions(camera_model="PINHOLE", camera_params=f"{fx},{fy},{cx + 0.5},{cy + 0.5}")
    pycolmap.import_images(db, image_dir, pycolmap.CameraMode.SINGLE, names, reader)
    with pycolmap.Database.open(db) as d:
        ids = {im.name: im.image_id for im in d.read_all_images()}
        for name, kp in zip(names, keypoints, strict=True):
            d.write_keypoints(ids[name], (kp + 0.5).astype(np.float32))  # COLMAP pixels: corner origin
        for i, j, a, b in pairs:
            if len(a):
                d.write_matches(ids[names[i]], ids[names[j]], np.stack([a, b], axis=1).astype(np.uint32))
    pairs_txt = work / "pairs.txt"
    pairs_txt.write_text("".join(f"{names[i]} {names[j]}\n" for i, j, a, _ in pairs if len(a)))
    pycolmap.verify_matches(db, pairs_txt)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.num_threads = 1
    opts.random_seed = 0
    out = work / "sparse"
    out.mkdir()
    recs = pycolmap.incremental_mapping(db, image_dir, out, opts)
    if not recs:
        return {}
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    poses = {}
    for image in best.images.values():
        if image.has_pose:
            poses[image.name] = image.cam_from_world().matrix()
    return {n: np.vstack([m, [0.0, 0.0, 0.0, 1.0]]) for n, m in poses.items()}


def _subset_auc(poses: dict[str, np.ndarray], names: list[str], T_gt: torch.Tensor) -> dict[str, Any]:
    """DA3 pose AUC on ``names`` (pairs with an unregistered view are misses)."""
    from selfgeom.eval.pose import pose_auc_da3, relative_pose_errors_da3

    reg = [k for k, n in enumerate(names) if n in poses]
    total = len(names) * (len(names) - 1) // 2
    errors = np.full(total, np.inf)
    if len(reg) >= 2:
        pred = np.stack([poses[names[k]] for k in reg]).astype(np.float32)
        err = relative_pose_errors_da3(torch.from_numpy(pred), T_gt[reg].float())
        errors[: len(err.max_deg)] = err.max_deg
    out = {f"auc{t:02d}": pose_auc_da3(errors, t) for t in (3, 5, 15, 30)}
    out["registered"] = len(reg)
    out["median_error_deg"] = float(np.median(errors))
    return out


def run(
    n_views: int, width: int, height: int, preset: str | None, pairs: dict[str, Any] | None = None
) -> dict[str, Any]:
    from selfgeom.artifacts.match import read_matches
    from selfgeom.matching import MatcherConfig, create_matcher
    from selfgeom.matching.base import load_image_rgb
    from selfgeom.matching.pairs import covisible_pairs, pair_selection_recall
    from selfgeom.pipeline.layout import RunLayout
    from selfgeom.stages.ingest import IngestConfig, ingest
    from selfgeom.stages.match import match

    manifest = _scene(n_views, width, height)
    K, T, D = _gt(manifest)
    hw = (height, width)
    names = [Path(v.image_path).name for v in manifest.views]
    image_dir = manifest.resolve(manifest.views[0].image_path).parent
    cfg = MatcherConfig() if preset is None else MatcherConfig.preset(preset)
    if pairs:
        cfg = cfg.replace(pairs=pairs)
    out: dict[str, Any] = {
        "scene": manifest.scene_id,
        "n_views": n_views,
        "image_hw": list(hw),
        "preset": preset,
        "pairs_config": cfg.pairs.to_dict(),
    }
    with tempfile.TemporaryDirectory(prefix="bench_pairs_") as tmp:
        tmp_path = Path(tmp)
        layout = RunLayout(tmp_path / "run")
        ingest(IngestConfig(), layout, manifest)
        t, c = time.perf_counter(), time.process_time()
        result = match(cfg, layout, manifest.scene_id)
        out["match_stage_s"] = time.perf_counter() - t
        out["match_stage_cpu_s"] = time.process_time() - c
        out["goal_s"] = 300.0
        sm = read_matches(layout, manifest.scene_id)
        out["selection"] = result.details["selection"]
        truth = covisible_pairs(T, K, hw, depth_maps=D[:, ::4, ::4], min_overlap=0.1, occlusion_rel_tol=0.03)
        selected = [(p.i, p.j) for p in sm.pairs]
        out["pairs_true"] = int(truth.pairs.shape[0])
        out["selection_recall"] = pair_selection_recall(selected, truth.pairs, n_views)
        out["matches_per_pair"] = float(np.mean([p.num_matches for p in sm.pairs]))
        out["usable_pairs"] = len(sm.usable_pairs())

        step = max(1, n_views // SUBSET_VIEWS)
        subset = list(range(0, n_views, step))[:SUBSET_VIEWS]
        out["subset"] = subset
        raw = [(p.i, p.j, p.idx_i.astype(np.int64), p.idx_j.astype(np.int64)) for p in sm.pairs]
        (tmp_path / "sel").mkdir()
        t = time.perf_counter()
        poses = _sfm(tmp_path / "sel", image_dir, names, K, list(sm.keypoints_px), raw)
        out["selected_sfm_s"] = time.perf_counter() - t
        out["selected"] = _subset_auc(poses, [names[k] for k in subset], T[subset])
        out["selected"]["registered_all_views"] = len(poses)

        sub_cfg = cfg.replace(pairs={"mode": "all"})
        matcher = create_matcher(sub_cfg)
        images = [load_image_rgb(image_dir / names[k]) for k in subset]
        t, c = time.perf_counter(), time.process_time()
        sub = matcher.match_images(images, [names[k] for k in subset], scene="subset")
        out["all_pairs_match_s"] = time.perf_counter() - t
        out["all_pairs_match_cpu_s"] = time.process_time() - c
        raw = [(p.i, p.j, p.idx_i.astype(np.int64), p.idx_j.astype(np.int64)) for p in sub.pairs]
        (tmp_path / "all").mkdir()
        t = time.perf_counter()
        sub_names = [names[k] for k in subset]
        poses = _sfm(tmp_path / "all", image_dir, sub_names, K[subset], list(sub.keypoints_px), raw)
        out["all_pairs_sfm_s"] = time.perf_counter() - t
        out["all_pairs"] = _subset_auc(poses, sub_names, T[subset])
        out["all_pairs"]["n_pairs"] = len(sub.pairs)
    out["selected_not_worse"] = all(out["selected"][k] >= out["all_pairs"][k] for k in ("auc05", "auc15", "auc30"))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=100)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--preset", default=None, help="a MatcherConfig preset (default: the default config)")
    parser.add_argument("--window", type=int, default=None, help="PairSelectionConfig.window (default: its default)")
    parser.add_argument("--retrieval-k", type=int, default=None, help="PairSelectionConfig.retrieval_k")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: the time a free core takes)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    pairs = {k: v for k, v in (("window", args.window), ("retrieval_k", args.retrieval_k)) if v is not None}
    import pycolmap

    pycolmap.logging.minloglevel = 2
    C.pin_threads(args.threads)
    machine_start = C.machine_record()
    row = run(args.views, args.width, args.height, args.preset, pairs)
    payload = {
        "benchmark": "bench_pairs",
        "seed": SEED,
        "machine_start": machine_start,
        "machine": C.machine_record(),
        "row": row,
    }
    name = "bench_pairs" if args.preset is None else f"bench_pairs_{args.preset}"
    path = C.write_json(name, payload, args.out)
    sel, a = row["selected"], row["all_pairs"]
    sys.stdout.write(
        f"{row['n_views']} views: {row['selection']['pairs']['mode']} {row['selection']['pairs']['n_pairs']} pairs "
        f"(recall {row['selection_recall']['recall']:.3f} of {row['pairs_true']} overlapping), "
        f"match stage {row['match_stage_s']:.0f} s wall, {row['match_stage_cpu_s']:.0f} s CPU "
        f"(goal {row['goal_s']:.0f} s)\n"
        f"subset of {len(row['subset'])}: selected AUC@5/15/30 "
        f"{sel['auc05']:.3f}/{sel['auc15']:.3f}/{sel['auc30']:.3f} "
        f"({sel['registered']} registered) vs all pairs {a['auc05']:.3f}/{a['auc15']:.3f}/{a['auc30']:.3f} "
        f"({a['registered']} registered)\nwritten {path}\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
