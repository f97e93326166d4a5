"""A run root with every artifact the report reads, written by the real writers.

The scene is the shipped sample (12 views, 192x144, GT poses and depth), ingested by the real
ingest stage. Predictions are GT seen through a known similarity plus noise (baseline noisier than
adapted), at the sg-tiny input size 128x96; the real select_views stage runs on the fake baseline.
The other stages' files follow the stages' own schemas (history in the adapt
stage's schema, run.json as the runner writes it) and are published with ``run_stage``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pycolmap

from selfgeom.artifacts.select_views import read_selected_views
from selfgeom.datasets.gt_depth import read_gt_depth
from selfgeom.datasets.registry import load_synthetic
from selfgeom.eval.tables import write_metrics
from selfgeom.pipeline.layout import RunLayout
from selfgeom.pipeline.scene import RUN_RECORD_NAME, StageRecord
from selfgeom.pipeline.store import make_stage_key, run_stage, upstream_key
from selfgeom.resources import sample_scene_dir
from selfgeom.schemas.artifacts import HISTORY_SCHEMA, PREDICTIONS, create_view_arrays, write_view
from selfgeom.stages.ingest import IngestConfig, ingest
from selfgeom.stages.select_views import SelectViewsConfig, run_select_views

MODEL_HW = (96, 128)
METRICS = {
    "baseline": {("pose", "auc03"): 0.125, ("pose", "auc30"): 0.5, ("depth", "abs_rel"): 0.2,
                 ("recon_unposed", "fscore"): 0.3, ("recon_posed", "fscore"): 0.35, ("sim3", "scale"): 2.0},
    "self-geometry": {("pose", "auc03"): 0.25, ("pose", "auc30"): 0.625, ("depth", "abs_rel"): 0.1,
                      ("recon_unposed", "fscore"): 0.4, ("recon_posed", "fscore"): 0.3, ("sim3", "scale"): 2.1},
    "colmap": {("pose", "auc03"): 0.75, ("pose", "auc30"): 0.9, ("sim3", "scale"): 1.0},
}  # fmt: skip
"""Metric rows of the fake evaluate stage: {method: {(mode, metric): value}}."""


def _key(layout: RunLayout, scene: str, stage: str, up: str, payload: object) -> str:
    return make_stage_key(stage, "test-1", {"fake": payload}, upstream_keys=[upstream_key(layout, scene, up)]).digest


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * k @ k


def fake_predictions(manifest, noise: float, seed: int) -> dict[str, np.ndarray]:
    """GT mapped into a model frame (world scaled by 0.5, rotated, shifted) with pose/depth noise."""
    rng = np.random.default_rng(seed)
    s, Q, t = 0.5, _rotation(np.array([0.3, -1.0, 0.2]), 0.7), np.array([0.4, -0.2, 1.0])
    h, w = MODEL_HW
    out = {"cam_from_world": [], "K": [], "depth": [], "conf": []}
    for v in manifest.views:
        T = np.asarray(v.gt.cam_from_world, dtype=np.float64)
        R, C = T[:3, :3], -T[:3, :3].T @ T[:3, 3]
        R_model = _rotation(rng.normal(size=3), noise * 0.2) @ R @ Q.T
        C_model = s * Q @ C + t + rng.normal(scale=noise * 0.05, size=3)
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R_model, -R_model @ C_model
        K = np.asarray(v.gt.K, dtype=np.float64).copy()
        sx, sy = w / v.width, h / v.height
        K[0, 0], K[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
        gt, valid = read_gt_depth(manifest, v)
        small = cv2.resize(np.where(valid, gt, np.nan).astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
        small = np.where(np.isfinite(small), small, np.nanmedian(small))
        coarse = rng.normal(size=(6, 8)).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
        depth = s * small * (1.0 + noise * field)
        out["cam_from_world"].append(pose)
        out["K"].append(K)
        out["depth"].append(np.abs(depth).astype(np.float32))
        out["conf"].append(np.ones((h, w), dtype=np.float32))
    return {k: np.stack(v) for k, v in out.items()}


def _write_predictions(layout: RunLayout, scene: str, stage: str, manifest, pred, extra_files=None) -> None:
    up = "ingest" if stage == "baseline" else "baseline"

    def write(out: Path) -> None:
        group = create_view_arrays(
            layout.predictions(scene, stage, within=out), PREDICTIONS, len(manifest.views), *MODEL_HW,
            image_names=manifest.view_names, stage_key="fake", extra_attrs={"model": "sg-tiny"},
        )  # fmt: skip
        for i in range(len(manifest.views)):
            write_view(group, i, **{k: v[i] for k, v in pred.items()})
        for name, data in (extra_files or {}).items():
            layout.stage_file(scene, stage, name, within=out).write_text(json.dumps(data), encoding="utf-8")

    run_stage(layout, scene, stage, _key(layout, scene, stage, up, stage), write)


def history_table(target: int, n: int = 12) -> pa.Table:
    """An adapt history in the adapt stage's schema; iteration 4 skipped, best at 9."""
    it = np.arange(n)
    decay = np.exp(-it / 6.0)
    skipped = [None] * n
    skipped[4] = "too few matches in the sampled views"
    cols = {
        "iteration": pa.array(it, pa.int32()),
        "lr": pa.array(5e-5 * np.cos(np.pi * it / (2 * n)) + 1e-8, pa.float64()),
        "target_view": pa.array(np.full(n, target), pa.int32()),
        "views": pa.array([json.dumps([target, (target + k + 1) % 12]) for k in range(n)], pa.string()),
        "n_matches": pa.array(np.full(n, 300), pa.int32()),
    }
    for k, scale in (("mvc", 3.0), ("ec", 1.0), ("pc", 0.2), ("eds", 0.01), ("bdc", 0.05)):
        cols[f"loss_{k}"] = pa.array(scale * (0.5 + decay), pa.float64())
        cols[f"w_{k}"] = pa.array(np.where(it < 2, 1.0, 1.0 + 0.1 * np.sin(it + len(k))), pa.float64())
    cols["raw_mvc_px"] = pa.array(4.0 * (0.5 + decay), pa.float64())
    cols["raw_ec_px"] = pa.array(1.5 * (0.5 + decay), pa.float64())
    for k in ("mvc", "ec", "bdc"):
        cols[f"delta_{k}"] = pa.array(np.full(n, 2.0), pa.float64())
    grad_cos = np.linspace(-0.8, 0.9, n)
    grad_cos[4] = np.nan
    cols["grad_cos"] = pa.array(grad_cos, pa.float64())
    cols["grad_norm"] = pa.array(np.full(n, 3.0), pa.float64())
    cols["metric"] = pa.array(np.sqrt(cols["loss_ec"].to_numpy() * cols["loss_mvc"].to_numpy()), pa.float64())
    cols["select_metric"] = pa.array(np.full(n, np.nan), pa.float64())
    cols["is_best"] = pa.array(it == 9, pa.bool_())
    cols["skipped"] = pa.array(skipped, pa.string())
    cols["time_s"] = pa.array(np.full(n, 0.5), pa.float64())
    cols["terms"] = pa.array([None] * n, pa.string())
    meta = {"kind": "adapt_history", "schema_version": "2", "stage_key": "fake", "config": "{}"}
    return pa.table(cols, schema=HISTORY_SCHEMA).replace_schema_metadata(meta)


def build_full_scene(layout: RunLayout) -> str:
    """Every stage the report reads, complete; the runner's run.json records an export failure."""
    manifest = load_synthetic(sample_scene_dir(), check_images="header")
    scene = manifest.scene_id
    ingest(IngestConfig(check_images="header"), layout, manifest)
    manifest = load_synthetic(sample_scene_dir(), check_images="header")
    _write_predictions(layout, scene, "baseline", manifest, fake_predictions(manifest, 0.3, seed=1))
    guard = {"accepted": True, "mvc_base": 2.5, "mvc_adapted": 1.5, "ec_base": 1.0, "ec_adapted": 0.8, "reason": None}
    _write_predictions(
        layout, scene, "predict", manifest, fake_predictions(manifest, 0.05, seed=2), {"guard.json": guard}
    )

    run_select_views(SelectViewsConfig(), layout, scene)
    target = read_selected_views(layout, scene).target

    def write_adapt(out: Path) -> None:
        pq.write_table(history_table(target), layout.adapt_history(scene, within=out))
        result = {"best_iteration": 9, "stop_reason": None, "target": target,
                  "timings": {"init_s": 1.0, "fan_s": 0.1, "gdo_s": 6.0, "total_s": 7.1}}  # fmt: skip
        layout.stage_file(scene, "adapt", "result.json", within=out).write_text(json.dumps(result), encoding="utf-8")

    run_stage(layout, scene, "adapt", _key(layout, scene, "adapt", "baseline", 1), write_adapt)

    _write_colmap_reference(layout, scene, manifest)

    def write_eval(out: Path) -> None:
        rows = [
            {"dataset": "synthetic", "scene": scene, "method": method, "mode": mode, "metric": metric, "value": value}
            for method, vals in METRICS.items()
            for (mode, metric), value in vals.items()
        ]
        write_metrics(layout.metrics(scene, within=out), rows, stage_key="fake", config_json="{}")
        layout.stage_file(scene, "evaluate", "notes.json", within=out).write_text(
            json.dumps(["a note <with> markup"]), encoding="utf-8"
        )

    run_stage(layout, scene, "evaluate", _key(layout, scene, "evaluate", "predict", 1), write_eval)
    failed = StageRecord(
        stage="export",
        state="failed",
        error_type="BadInputError",
        message="no tracks <script>alert(1)</script>",
        fix="match more",
    )
    write_run_record(layout, scene, [failed])
    return scene


COLMAP_UNREGISTERED = (5, 11)
"""Views the fake COLMAP reference leaves out; the others have their GT pose in a world scaled by 2."""


def _write_colmap_reference(layout: RunLayout, scene: str, manifest) -> None:
    def write(out: Path) -> None:
        rec = pycolmap.Reconstruction()
        v0 = manifest.views[0]
        (fx, _, cx), (_, fy, cy), _ = v0.gt.K
        camera = pycolmap.Camera(model="PINHOLE", width=v0.width, height=v0.height,
                                 params=[fx, fy, cx + 0.5, cy + 0.5], camera_id=1)  # fmt: skip
        rec.add_camera_with_trivial_rig(camera)
        for i, v in enumerate(manifest.views):
            if i in COLMAP_UNREGISTERED:
                continue
            T = np.asarray(v.gt.cam_from_world, dtype=np.float64)
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), 2.0 * T[:3, 3])
            rec.add_image_with_trivial_frame(pycolmap.Image(name=v.name, camera_id=1, image_id=i + 1), pose)
        sparse = layout.colmap_reference_dir(scene, within=out)
        sparse.mkdir(parents=True)
        rec.write(str(sparse))
        info = {"registered": len(manifest.views) - len(COLMAP_UNREGISTERED), "unregistered": ["view_005", "view_011"]}
        layout.stage_file(scene, "colmap_reference", "reference.json", within=out).write_text(
            json.dumps(info), encoding="utf-8"
        )

    run_stage(layout, scene, "colmap_reference", _key(layout, scene, "colmap_reference", "ingest", 1), write)


def write_run_record(layout: RunLayout, scene: str, records: list[StageRecord]) -> None:
    """The runner's ``run.json`` with these stage records."""
    layout.logs(scene).mkdir(parents=True, exist_ok=True)
    data = {"version": 1, "scene": scene, "stages": {r.stage: r.to_dict() for r in records}}
    (layout.logs(scene) / RUN_RECORD_NAME).write_text(json.dumps(data), encoding="utf-8")


def build_bare_scene(layout: RunLayout, scene: str) -> str:
    """A scene directory with nothing in it but the runner's record of a failed ingest."""
    records = [
        StageRecord(stage="ingest", state="failed", error_type="BadInputError", message="corrupt image view_003.png"),
        StageRecord(stage="baseline", state="blocked", blocked_by=("ingest",)),
    ]
    write_run_record(layout, scene, records)
    return scene
