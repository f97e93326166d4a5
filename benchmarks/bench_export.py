"""The COLMAP export on real captures at their native resolution, through ``selfgeom run`` defaults.

What runs: every stage with the default ``RunConfig`` (sg-tiny, the default matcher, the full TTA,
COLMAP reference, evaluation with the modes the scene's GT allows) on each scene directory given
(default: ``../shared/data/real/fountain-P11`` and ``templeSparseRing`` when present, and the
shipped sample scene), into ``--work-dir`` (stages already current there are not recomputed, so
a second call only re-reads). Per scene it records what the export made (``export.json``: images,
points, track length, reprojection error of the exported and the predicted cameras, focal length,
whether the refinement was kept), the focal-length error against GT, and the pose AUC of the
baseline, adapted, exported and COLMAP cameras (the evaluate stage's table; the COLMAP row counts
unregistered views as failed pairs).

Runtime (2 shared cores): fountain-P11 (11 views, 3072x2048) 5-10 min, most of it SIFT on full-size
images and the COLMAP reference; the export itself 30-70 s.

Usage: ``python benchmarks/bench_export.py [SCENE_DIR ...] [--work-dir DIR]``. Prints a table and
writes ``benchmarks/results/bench_export.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C


def _default_scenes() -> list[Path]:
    from selfgeom.resources import sample_scene_dir

    real = [C.REAL_ROOT / name for name in ("fountain-P11", "templeSparseRing") if (C.REAL_ROOT / name).is_dir()]
    return [*real, Path(sample_scene_dir())]


def _gt_focal(layout: Any, scene: str) -> float | None:
    from selfgeom.artifacts.ingest import read_manifest

    views = read_manifest(layout, scene).views
    if any(v.gt is None or v.gt.K is None for v in views):
        return None
    return C.median(0.5 * (v.gt.K[0][0] + v.gt.K[1][1]) for v in views)


def _scene_record(layout: Any, scene: str, run: dict[str, Any]) -> dict[str, Any]:
    from selfgeom.artifacts.export import read_export_info
    from selfgeom.errors import ArtifactError

    record: dict[str, Any] = {"scene": scene, "run": run}
    try:
        info = read_export_info(layout, scene)
    except ArtifactError:
        return record
    focal = [c["params"][0] for c in info["cameras"]]
    predicted = [c["params"][0] for c in info["predicted_cameras"]["cameras"]]
    gt = _gt_focal(layout, scene)
    record["export"] = {
        key: info[key]
        for key in (
            "num_images", "num_images_with_points", "num_points", "mean_track_length", "mean_reproj_px",
            "refined", "refinement_rejected", "epipolar_support_predicted", "epipolar_support_refined",
            "reproj_limit_px", "warnings",
        )
    }  # fmt: skip
    record["export"]["predicted_cameras"] = {k: v for k, v in info["predicted_cameras"].items() if k != "cameras"}
    record["export"]["compute_s"] = C.stage_compute_s(layout, scene, "export")
    record["focal_px"] = {"gt": gt, "predicted": C.median(predicted), "exported": C.median(focal)}
    if gt:
        record["focal_px"]["exported_error_pct"] = 100.0 * abs(C.median(focal) - gt) / gt
        record["focal_px"]["predicted_error_pct"] = 100.0 * abs(C.median(predicted) - gt) / gt
    try:
        record["metrics"] = C.scene_metrics(layout, scene)
    except (ArtifactError, OSError):
        pass
    return record


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenes", nargs="*", type=Path, help="scene directories (default: see the module docstring)")
    p.add_argument("--work-dir", type=Path, default=C.CACHE / "export_runs")
    args = p.parse_args(argv)
    C.pin_threads(1)
    from selfgeom.pipeline.config import RunConfig, dataset_from_path
    from selfgeom.pipeline.scene import batch_scene_names, load_scene_manifest

    records = []
    for scene_dir in args.scenes or _default_scenes():
        config = RunConfig(work_dir=str(args.work_dir), dataset=dataset_from_path(scene_dir))
        for name in batch_scene_names(config, config.layout()):
            manifest, _ = load_scene_manifest(config, config.layout(), name)
            run = C.run_pipeline(config, manifest)
            rec = _scene_record(config.layout(), manifest.scene_id, run)
            rec["scene_dir"] = C.record_path(scene_dir)
            records.append(rec)

    rows = []
    for r in records:
        e, f, m = r.get("export", {}), r.get("focal_px", {}), r.get("metrics", {})
        failed = [f"{k}: {v['error']}" for k, v in r["run"]["stages"].items() if v["state"] == "failed"]
        auc = [C.fmt(m.get(method, {}).get("pose/auc30")) for method in ("self-geometry", "export", "colmap")]
        rows.append([
            r["scene"], e.get("num_images", "-"), e.get("num_points", "-"), C.fmt(e.get("mean_track_length"), 2),
            C.fmt(e.get("predicted_cameras", {}).get("mean_reproj_px"), 2), C.fmt(e.get("mean_reproj_px"), 2),
            C.fmt(f.get("predicted_error_pct"), 1), C.fmt(f.get("exported_error_pct"), 1), *auc,
            e.get("refined", "-"), "; ".join(failed) or "-",
        ])  # fmt: skip
    C.print_table(
        "COLMAP export through `selfgeom run` defaults",
        ["scene", "images", "points", "track len", "px predicted", "px exported", "focal err % pred.",
         "focal err % exp.", "AUC@30 adapted", "AUC@30 export", "AUC@30 COLMAP", "refined", "failed stages"],
        rows,
    )  # fmt: skip
    path = C.write_json(
        "bench_export",
        {
            "command": C.python_cmd("bench_export.py", *map(str, argv or sys.argv[1:])),
            "machine": C.machine_record(),
            "scenes": records,
        },
    )
    print(f"wrote {path}")
    return 0 if all(r["run"]["ok"] for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
