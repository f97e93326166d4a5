"""HTML reports of a run root: one page per scene with PNG figures, one page per batch of scenes.

Scene report (``<out>/index.html`` and ``<out>/figures/*.png``; default ``out`` is
``layout.report_dir(scene)``), sections in order:

1. overview: the scene, its models and the state of every stage, as ``selfgeom status`` gives it
   (:func:`selfgeom.pipeline.status.scene_status`: markers plus the runner's ``_logs/run.json``);
2. metrics: baseline / adapted / COLMAP (whatever methods the evaluate stage wrote) with the
   change in % against the baseline, coloured by whether the metric improved;
3. adaptation: loss terms, DWA weights, learning rate and the best iteration; the gradient
   conflict histogram (angle between grad MVC and grad EC); the adapt result and the guard's decision;
4. view selection: the select_views stage's target, bins, angles and GRV scores
   (:func:`selfgeom.artifacts.select_views.read_selected_views`), drawn on the baseline's top-down
   camera centres, and the source views per SO(3) bin;
5. trajectories: top-down camera centres of the reference (GT, else the COLMAP reference, else the
   baseline) and of every prediction, each Sim(3)-aligned onto the reference over the views both
   have (:func:`selfgeom.report.plots.align_centres`), in the PCA plane of the reference centres;
6. depth: median-scaled relative error maps of a few views (the target first), baseline vs adapted;
7. outputs: the export and COLMAP reference summaries.

A section whose inputs are missing says which stage has no output (and the runner's recorded
error, if any); an unreadable artifact gives a section naming the error. Building never takes the
scene lock: stages publish complete directories by rename, so a report sees each stage as it was
or not at all. The pages are Jinja2 templates (``selfgeom/report/templates``: the page, the
table / figure macros and one macro per section) filled with what each section's builder read;
text is HTML-escaped; figures are linked relatively, so a report directory can be
moved as a whole. Same artifacts and config give the same bytes (no timestamps). Every PNG in
``<out>/figures`` is replaced on each build.

Batch report (``<out>/index.html``, default ``layout.batch_report_dir()``): the stage states of
every scene, the summary metrics (AUC@3, AUC@30, F1 w/o and w/ poses, AbsRel) of every method per
scene with mean rows, and links to the scene reports, which it builds under ``<out>/scenes/<scene>/``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import urllib.parse
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jinja2
import numpy as np
from markupsafe import Markup

from selfgeom.errors import ArtifactError, ConfigError, SelfGeomError
from selfgeom.pipeline.layout import PredictionStage, RunLayout, StageName
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import StageConfig

logger = logging.getLogger(__name__)

__all__ = ["ReportConfig", "StageState", "build_batch_report", "build_scene_report", "stage_states"]

_ADAPTED = "adapted"
_FIGURES_DIR = "figures"
"""The scene report's figure directory, beside its ``index.html``."""
_METHOD_ORDER = ("baseline", "self-geometry", "export", "colmap")
_HIGHER_IS_BETTER: Mapping[str, bool] = {
    "fscore": True,
    "precision": True,
    "recall": True,
    "delta_1_25": True,
    "delta_1_25_median_scaled": True,
    "acc": False,
    "comp": False,
    "overall": False,
    "abs_rel": False,
    "abs_rel_median_scaled": False,
    "centre_rmse_m": False,
    "ratio": True,
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReportConfig(StageConfig):
    """What the HTML reports show and how figures are drawn."""

    depth_views: int = 4
    """Views in the depth-error figure: the target view first, then evenly spaced ones."""
    depth_error_vmax: float = 0.3
    """Upper end of the relative depth error colour scale (larger errors saturate)."""
    dpi: int = 100
    """Resolution of the PNG figures."""
    baseline_method: str = "baseline"
    """Method of the metric tables that the others are compared with (change in %)."""

    def validate(self) -> None:
        if self.depth_views < 1:
            raise ConfigError(f"ReportConfig.depth_views must be >= 1, got {self.depth_views}")
        if not self.depth_error_vmax > 0:
            raise ConfigError(f"ReportConfig.depth_error_vmax must be > 0, got {self.depth_error_vmax}")
        if not 30 <= self.dpi <= 600:
            raise ConfigError(f"ReportConfig.dpi must be in [30, 600], got {self.dpi}")


# --------------------------------------------------------------------------------------------
# Templates (selfgeom/report/templates): text is escaped unless it is markup
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Cell:
    """A table cell with a tooltip, CSS class or link; plain cells are just their text."""

    content: object
    title: str | None = None
    cls: str | None = None
    href: str | None = None


@functools.cache
def _templates() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("selfgeom.report", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.tests["cell"] = lambda value: isinstance(value, _Cell)
    env.globals["figures_dir"] = _FIGURES_DIR
    return env


def _macros(template: str) -> Any:
    """The macros of ``template``, each a function returning markup."""
    return _templates().get_template(template).module


def _page(title: str, nav: Sequence[tuple[str, str]], sections: Sequence[Markup]) -> bytes:
    text = _templates().get_template("page.html.j2").render(title=title, nav=nav, sections=sections)
    return (text.rstrip("\n") + "\n").encode("utf-8")


def _number(value: float) -> str:
    if not math.isfinite(value):
        return str(value)
    if value != 0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
        return f"{value:.4g}"
    return f"{value:.4f}"


def _value_cell(value: float | None, base: float | None = None, higher: bool | None = None) -> _Cell | str:
    """``0.4512 (+3.2%)``; the exact value (``repr``) is the cell's title. Green/red when better/worse."""
    if value is None:
        return "-"
    text, cls = _number(value), None
    if base is not None and base != 0 and math.isfinite(base) and math.isfinite(value):
        change = (value - base) / abs(base) * 100.0
        text += f" ({change:+.1f}%)"
        if higher is not None and change != 0:
            cls = "better" if (change > 0) == higher else "worse"
    return _Cell(text, title=repr(float(value)), cls=cls)


def _higher_is_better(metric: str) -> bool | None:
    return True if metric.startswith("auc") else _HIGHER_IS_BETTER.get(metric)


def _flat(data: Any, prefix: str = "") -> list[tuple[str, str]]:
    """``(dotted key, text)`` pairs of a JSON value, nested mappings flattened, in key order."""
    if isinstance(data, Mapping):
        out: list[tuple[str, str]] = []
        for k in sorted(data, key=str):
            out += _flat(data[k], f"{prefix}{k}.")
        return out
    if isinstance(data, bool):
        text = json.dumps(data)
    elif isinstance(data, float):
        text = _number(data)
    elif isinstance(data, (list, tuple)):
        text = json.dumps(data)
        text = text if len(text) <= 160 else text[:157] + "..."
    else:
        text = "null" if data is None else str(data)
    return [(prefix.rstrip("."), text)]


# --------------------------------------------------------------------------------------------
# Stage states
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StageState:
    """One stage of a scene: ``state`` as :func:`selfgeom.pipeline.status.scene_status` says
    (done, stale, failed, blocked, running, interrupted, pending) and a one-line ``detail``: the output's
    key and duration, or the recorded error."""

    stage: StageName
    state: str
    detail: str


def stage_states(layout: RunLayout, scene: str) -> list[StageState]:
    """:class:`StageState` of every stage of ``scene``, in the runner's stage order (markers + ``run.json``)."""
    from selfgeom.pipeline.status import scene_status
    from selfgeom.pipeline.store import read_marker

    out = []
    for stage, st in scene_status(layout, scene).stages.items():
        if st.state == "failed":
            detail = ": ".join(p for p in (st.error_type, st.message) if p) or "failed"
            detail += f" (fix: {st.fix})" if st.fix else ""
        elif st.state == "done":
            try:
                marker = read_marker(layout, scene, stage)  # type: ignore[arg-type]
            except ArtifactError as exc:
                out.append(StageState(stage, "failed", str(exc)))  # type: ignore[arg-type]
                continue
            detail = "" if marker is None else f"key {marker.key[:12]}, {marker.duration_s:.1f} s"
        elif st.state == "blocked":
            detail = f"blocked by {', '.join(st.blocked_by)}"
        elif st.state == "stale":
            detail = f"stale: {st.reason}; the next run recomputes it"
        else:
            detail = {"pending": "not run", "running": "running now", "interrupted": "its run was killed"}.get(
                st.state, st.state
            )
        out.append(StageState(stage, st.state, detail))  # type: ignore[arg-type]
    return out


# --------------------------------------------------------------------------------------------
# A scene's artifacts, read on demand
# --------------------------------------------------------------------------------------------


class _Unavailable(Exception):
    """A section's input is missing; the message says which and why."""


class _Scene:
    """Lazy, cached readers of one scene's artifacts; a missing one raises :class:`_Unavailable`."""

    def __init__(self, layout: RunLayout, scene: str) -> None:
        self.layout = layout
        self.scene = scene
        self.states = {s.stage: s for s in stage_states(layout, scene)}
        self._predictions: dict[str, Any] = {}

    def need(self, stage: StageName, path: Path, what: str) -> Path:
        """``path`` if it exists, else :class:`_Unavailable` saying why ``what`` is missing."""
        if path.exists():
            return path
        state = self.states[stage]
        if state.state == "failed":
            raise _Unavailable(f"No {what}: the {stage} stage failed: {state.detail}")
        if state.state in ("done", "stale"):
            raise _Unavailable(f"No {what}: the {stage} stage's output has no {path.name}")
        if state.state == "pending":
            raise _Unavailable(f"No {what}: the {stage} stage has not run")
        raise _Unavailable(f"No {what}: the {stage} stage is {state.state} ({state.detail})")

    def _json(self, stage: StageName, path: Path, what: str) -> dict[str, Any]:
        self.need(stage, path, what)
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            raise ArtifactError(f"{path}: expected a JSON object, got {type(data).__name__}")
        return data

    def json_or_reason(self, stage: StageName, path: Path, what: str) -> tuple[dict[str, Any] | None, str]:
        """The JSON object at ``path`` (an output of ``stage``), or ``None`` and why it is missing."""
        try:
            return self._json(stage, path, what), ""
        except _Unavailable as exc:
            return None, str(exc)

    @functools.cached_property
    def manifest(self) -> Any:
        from selfgeom.artifacts.ingest import read_manifest

        self.need("ingest", self.layout.manifest(self.scene), "scene manifest")
        return read_manifest(self.layout, self.scene)

    def predictions(self, stage: PredictionStage) -> Any:
        """``Predictions`` of ``baseline`` or ``predict`` (read once)."""
        from selfgeom.artifacts.predictions import read_predictions

        if stage not in self._predictions:
            what = "baseline predictions" if stage == "baseline" else "adapted predictions"
            self.need(stage, self.layout.predictions(self.scene, stage), what)
            self._predictions[stage] = read_predictions(self.layout, self.scene, stage)
        return self._predictions[stage]

    def has(self, stage: StageName, path: Path) -> bool:
        return path.exists() and self.states[stage].state in ("done", "stale")  # stale: published, inputs changed

    @functools.cached_property
    def selection(self) -> Any:
        """The select_views stage's ``SelectedViews``."""
        from selfgeom.artifacts.select_views import read_selected_views

        self.need("select_views", self.layout.selected_views(self.scene), "view selection")
        return read_selected_views(self.layout, self.scene)

    @functools.cached_property
    def history(self) -> dict[str, Any]:
        """The adapt history by column, sorted by iteration (``skipped``/``views`` as lists)."""
        from selfgeom.artifacts.adapt import read_history

        self.need("adapt", self.layout.adapt_history(self.scene), "adaptation history")
        table = read_history(self.layout, self.scene).sort_by("iteration")
        return {
            name: table[name].to_pylist()
            if name in ("skipped", "views")
            else table[name].to_numpy(zero_copy_only=False)
            for name in table.column_names
        }

    @functools.cached_property
    def metrics(self) -> tuple[list[dict[str, Any]], list[str]]:
        from selfgeom.artifacts.evaluate import read_scene_metrics

        self.need("evaluate", self.layout.metrics(self.scene), "metrics")
        rows, notes = read_scene_metrics(self.layout, self.scene)
        return [dict(r) for r in rows], [str(n) for n in notes]

    @functools.cached_property
    def target(self) -> int | None:
        """The selected target view, or None without a (readable) selection."""
        try:
            return int(self.selection.target)
        except (_Unavailable, SelfGeomError, OSError, ValueError):
            return None

    @functools.cached_property
    def colmap(self) -> Any:
        """The colmap_reference stage's ``ColmapReference`` (model + ``reference.json``)."""
        from selfgeom.artifacts.colmap_reference import read_colmap_reference

        self.need("colmap_reference", self.layout.colmap_reference_dir(self.scene), "COLMAP reference")
        return read_colmap_reference(self.layout, self.scene)

    @functools.cached_property
    def colmap_poses(self) -> np.ndarray:
        """``(N, 4, 4)`` COLMAP reference ``cam_from_world`` per view, NaN for unregistered views."""
        from selfgeom.eval.reference import predictions_from_reconstruction

        names = self.manifest.view_names
        poses = predictions_from_reconstruction(self.colmap.reconstruction, names)
        out = np.full((len(names), 4, 4), np.nan)
        out[poses.indices] = poses.cam_from_world
        return out


def _methods(names: Iterable[str], baseline: str) -> list[str]:
    names = set(names)
    order = [baseline, *(m for m in _METHOD_ORDER if m != baseline)]
    return [m for m in order if m in names] + sorted(names - set(order))


# --------------------------------------------------------------------------------------------
# Scene sections
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Context:
    scene: _Scene
    config: ReportConfig
    figures: Path
    """Directory of the PNGs (``<out>/`` :data:`_FIGURES_DIR`, which the templates link relatively)."""

    def figure_path(self, name: str) -> Path:
        return self.figures / name


def _status_class(state: str) -> str:
    return {"done": "done", "failed": "failed", "blocked": "failed", "interrupted": "failed"}.get(state, "pending")


def _gt_kind(manifest: Any) -> str:
    if not manifest.has_gt_poses:
        return "no GT poses (a COLMAP reference stands in, if it was run)"
    with_depth = all(v.gt.depth_path is not None for v in manifest.views)
    return "poses and depth" if with_depth else "poses"


def _section_overview(ctx: _Context) -> Markup:
    sc = ctx.scene
    info: list[tuple[str, object]] = [("scene", sc.scene)]
    try:
        m = sc.manifest
        sizes = sorted({(v.width, v.height) for v in m.views})
        info += [
            ("dataset", m.dataset),
            ("views", len(m.views)),
            ("image size (px)", ", ".join(f"{w}x{h}" for w, h in sizes)),
            ("ground truth", _gt_kind(m)),
        ]
    except _Unavailable as exc:
        info.append(("manifest", str(exc)))
    for stage, label in (("baseline", "baseline model"), ("predict", "adapted model")):
        path = sc.layout.predictions(sc.scene, stage)  # type: ignore[arg-type]
        if sc.has(stage, path):
            from selfgeom.schemas.artifacts import PREDICTIONS, open_view_arrays

            group = open_view_arrays(path, require_complete=False, spec=PREDICTIONS)
            text = f"{group.extra.get('model', '?')}, input {group.width}x{group.height} px"
            if group.extra.get("source") == "baseline":
                text += "; the guard rejected the adaptation, so these are the baseline's predictions"
            info.append((label, text))
    states = [
        (st.stage, _Cell(st.state, cls=_status_class(st.state)), _Cell(st.detail, cls="l")) for st in sc.states.values()
    ]
    return _macros("sections.html.j2").overview(info, states)


def _section_metrics(ctx: _Context) -> Markup:
    from selfgeom.eval.tables import SUMMARY_COLUMNS

    rows, notes = ctx.scene.metrics
    base = ctx.config.baseline_method
    values: dict[str, dict[tuple[str, str], float]] = {}
    for r in rows:
        values.setdefault(str(r["method"]), {})[(str(r["mode"]), str(r["metric"]))] = float(r["value"])
    methods = _methods(values, base)
    if not methods:
        raise _Unavailable("The metrics table is empty.")

    def cell(method: str, key: tuple[str, str]) -> _Cell | str:
        ref = values.get(base, {}).get(key) if method != base else None
        return _value_cell(values[method].get(key), ref, _higher_is_better(key[1]))

    summary = [(m, *(cell(m, (mode, metric)) for _, mode, metric, _ in SUMMARY_COLUMNS)) for m in methods]
    keys = sorted({k for v in values.values() for k in v})
    full = [(mode, metric, *(cell(m, (mode, metric)) for m in methods)) for mode, metric in keys]
    columns = [label for label, *_ in SUMMARY_COLUMNS]
    return _macros("sections.html.j2").metrics(columns, summary, base, methods, full, list(dict.fromkeys(notes)))


def _history_summary(h: Mapping[str, Any], best: int | None) -> list[tuple[str, object]]:
    it = np.asarray(h["iteration"])
    skipped = [s for s in h.get("skipped", []) if s is not None]
    rows: list[tuple[str, object]] = [("iterations", len(it)), ("skipped steps", len(skipped))]
    for reason in sorted(set(skipped)):
        rows.append((f"skipped: {reason}", skipped.count(reason)))
    if "metric" in h:
        metric = np.asarray(h["metric"], dtype=np.float64)
        finite = np.isfinite(metric)
        if finite.any():
            rows.append(("metric sqrt(L_ec L_mvc), first finite", _number(float(metric[finite][0]))))
            rows.append(("metric, lowest", _number(float(np.min(metric[finite])))))
    if best is not None:
        rows.append(("best iteration", best))
    return rows


def _best_iteration(h: Mapping[str, Any], result: Mapping[str, Any] | None) -> int | None:
    if result is not None and isinstance(result.get("best_iteration"), int):
        return int(result["best_iteration"])
    if "is_best" in h:
        flags = np.asarray(h["is_best"], dtype=bool)
        if flags.any():
            return int(np.asarray(h["iteration"])[flags][-1])
    return None


def _section_adaptation(ctx: _Context) -> Markup:
    from selfgeom.report.plots import conflict_share, plot_grad_conflict, plot_history

    sc, dpi = ctx.scene, ctx.config.dpi
    result, _ = sc.json_or_reason("adapt", sc.layout.adapt_result(sc.scene), "adapt result")
    guard, no_guard = sc.json_or_reason("predict", sc.layout.guard(sc.scene), "guard decision")
    missing, summary, conflict = None, None, None
    try:
        h = sc.history
    except _Unavailable as exc:
        if result is None and guard is None:
            raise
        missing = str(exc)
    else:
        best = _best_iteration(h, result)
        summary = _history_summary(h, best)
        plot_history(h, ctx.figure_path("history.png"), best_iteration=best, dpi=dpi)
        share, n = conflict_share(np.asarray(h.get("grad_cos", []), dtype=np.float64))
        if n:
            plot_grad_conflict(
                np.asarray(h["grad_cos"], dtype=np.float64), ctx.figure_path("grad_conflict.png"), dpi=dpi
            )
            conflict = {"n": n, "share": f"{share:.1%}"}
    return _macros("sections.html.j2").adaptation(
        missing,
        summary,
        conflict,
        None if result is None else _flat(result),
        None if guard is None else _flat(guard),
        no_guard,
    )


def _section_views(ctx: _Context) -> Markup:
    from selfgeom.report.plots import plot_so3_bins, top_down_frame

    sc = ctx.scene
    sel = sc.selection
    base = sc.predictions("baseline")
    if tuple(sel.view_names) != tuple(base.image_names):
        raise ArtifactError("the selection's views differ from the baseline's; re-run select_views")
    bins = np.asarray(sel.bins, dtype=np.int64)
    centres = -np.einsum("nji,nj->ni", base.cam_from_world[:, :3, :3], base.cam_from_world[:, :3, 3])
    origin, axes = top_down_frame(centres)
    plot_so3_bins((centres - origin) @ axes.T, bins, sel.num_bins, sel.bin_width_deg, ctx.figure_path("so3_bins.png"),
                  dpi=ctx.config.dpi)  # fmt: skip
    summary = [
        ("target view", f"{sel.target} ({sel.target_name})"),
        ("target mode", sel.target_mode + ("" if sel.target == sel.grv_target else f" (GRV would pick {sel.grv_target})")),
        ("bin width", f"{sel.bin_width_deg:g} deg ({sel.num_bins} bins over 0-180 deg)"),
        ("active bins of the target", int(sel.active_bins[sel.target])),
        ("GRV candidates (most active bins)", ", ".join(str(c) for c in sel.candidates)),
    ]  # fmt: skip
    per_view = [
        (i, name, _number(float(sel.angles_deg[i])), "target" if bins[i] < 0 else int(bins[i]),
         int(sel.active_bins[i]), _number(float(sel.entropy[i])))
        for i, name in enumerate(sel.view_names)
    ]  # fmt: skip
    return _macros("sections.html.j2").views(summary, per_view)


def _reference(sc: _Scene) -> tuple[str, np.ndarray]:
    """``(label, cam_from_world (N, 4, 4))`` of the trajectory reference, NaN rows for missing views."""
    try:
        m = sc.manifest
        if m.has_gt_poses:
            return "GT", np.stack([np.asarray(v.gt.cam_from_world, dtype=np.float64) for v in m.views])
    except _Unavailable:
        pass
    try:
        return "COLMAP", sc.colmap_poses
    except _Unavailable:
        return "baseline", sc.predictions("baseline").cam_from_world.astype(np.float64)


def _section_trajectories(ctx: _Context) -> Markup:
    from selfgeom.errors import GeometryError
    from selfgeom.report.plots import Track, align_centres, plot_trajectories, top_down_frame

    sc = ctx.scene
    label, ref = _reference(sc)
    have_ref = np.isfinite(ref).all(axis=(1, 2))
    ref_centres = np.full((len(ref), 3), np.nan)
    ref_centres[have_ref] = -np.einsum("nji,nj->ni", ref[have_ref, :3, :3], ref[have_ref, :3, 3])
    origin, axes = top_down_frame(ref_centres)

    def xy(c: np.ndarray) -> np.ndarray:
        return (c - origin) @ axes.T

    tracks = [Track(label, xy(ref_centres), "black", "s")]
    candidates: list[tuple[str, str, str, Callable[[], np.ndarray]]] = [
        ("baseline", "tab:orange", "o", lambda: sc.predictions("baseline").cam_from_world),
        (_ADAPTED, "tab:blue", "^", lambda: sc.predictions("predict").cam_from_world),
    ]
    if label != "COLMAP":
        candidates.append(("COLMAP", "tab:green", "d", lambda: sc.colmap_poses))
    rows, notes = [], []
    for name, colour, marker, load in candidates:
        if name == label:
            continue
        try:
            poses = np.asarray(load(), dtype=np.float64)
        except _Unavailable as exc:
            notes.append(str(exc))
            continue
        common = have_ref & np.isfinite(poses).all(axis=(1, 2))
        try:
            aligned, rmse = align_centres(ref[common], poses[common])
        except GeometryError as exc:
            notes.append(f"{name}: no Sim(3) onto {label} over {int(common.sum())} common views ({exc})")
            continue
        centres = np.full((len(ref), 3), np.nan)
        centres[common] = aligned
        tracks.append(Track(name, xy(centres), colour, marker, "--" if name == _ADAPTED else "-"))
        rows.append((name, int(common.sum()), _value_cell(rmse)))
    plot_trajectories(tracks, ctx.figure_path("trajectories.png"), target=sc.target,
                      title=f"Camera centres aligned to {label}, top-down", dpi=ctx.config.dpi)  # fmt: skip
    return _macros("sections.html.j2").trajectories(label, rows, notes)


def _depth_views(n: int, target: int | None, k: int) -> list[int]:
    """Up to ``k`` views: the target first, then evenly spaced others, in a fixed order."""
    chosen = [] if target is None else [target]
    for i in np.linspace(0, n - 1, num=min(k, n) + 1).round().astype(int):
        if len(chosen) >= min(k, n):
            break
        if int(i) not in chosen:
            chosen.append(int(i))
    for i in range(n):
        if len(chosen) >= min(k, n):
            break
        if i not in chosen:
            chosen.append(i)
    return chosen


def _section_depth(ctx: _Context) -> Markup:
    from selfgeom.datasets.gt_depth import read_gt_depth
    from selfgeom.datasets.images import read_image_rgb
    from selfgeom.errors import GeometryError
    from selfgeom.report.plots import DepthPanel, plot_depth_errors, relative_depth_error

    sc = ctx.scene
    m = sc.manifest
    if not all(v.gt is not None and v.gt.depth_path is not None for v in m.views):
        raise _Unavailable("No GT depth for this scene: depth error maps need it.")
    preds: dict[str, Any] = {"baseline": sc.predictions("baseline")}
    notes = []
    try:
        preds[_ADAPTED] = sc.predictions("predict")
    except _Unavailable as exc:
        notes.append(str(exc))
    views = _depth_views(len(m.views), sc.target, ctx.config.depth_views)
    panels, rows = [], []
    for i in views:
        v = m.views[i]
        gt, valid = read_gt_depth(m, v)
        errors: dict[str, tuple[np.ndarray, float]] = {}
        for method, pred in preds.items():
            try:
                errors[method] = relative_depth_error(pred.depth[i], gt, valid)
            except GeometryError as exc:
                notes.append(f"view {v.name}: {exc}")
        panels.append(DepthPanel(v.name, read_image_rgb(m.resolve(v.image_path), scene=sc.scene), errors))
        rows.append((i, v.name, *(_value_cell(errors[k][1]) if k in errors else "-" for k in preds)))
    plot_depth_errors(panels, list(preds), ctx.figure_path("depth_errors.png"), vmax=ctx.config.depth_error_vmax,
                      dpi=ctx.config.dpi)  # fmt: skip
    return _macros("sections.html.j2").depth(list(preds), rows, f"{ctx.config.depth_error_vmax:g}", notes)


def _section_outputs(ctx: _Context) -> Markup:
    from selfgeom.artifacts.export import read_export_info

    sc = ctx.scene
    export = colmap = export_missing = colmap_missing = None
    try:
        sc.need("export", sc.layout.export_dir(sc.scene), "COLMAP export")
        export = _flat(read_export_info(sc.layout, sc.scene))
    except _Unavailable as exc:
        export_missing = str(exc)
    try:
        colmap = _flat(sc.colmap.info)
    except _Unavailable as exc:
        colmap_missing = str(exc)
    return _macros("sections.html.j2").outputs(export, export_missing, colmap, colmap_missing)


_SECTIONS: tuple[tuple[str, str, Callable[[_Context], Markup]], ...] = (
    ("overview", "Overview", _section_overview),
    ("metrics", "Metrics", _section_metrics),
    ("adaptation", "Adaptation", _section_adaptation),
    ("views", "View selection (FAN)", _section_views),
    ("trajectories", "Camera trajectories", _section_trajectories),
    ("depth", "Depth errors", _section_depth),
    ("outputs", "Outputs", _section_outputs),
)


def _render_section(anchor: str, title: str, build: Callable[[_Context], Markup], ctx: _Context) -> Markup:
    section = _macros("sections.html.j2").section
    try:
        return section(anchor, title, body=build(ctx))
    except _Unavailable as exc:
        return section(anchor, title, missing=str(exc))
    except (SelfGeomError, OSError, ValueError, KeyError, IndexError) as exc:
        logger.warning("scene %s: report section %r failed: %s: %s", ctx.scene.scene, anchor, type(exc).__name__, exc)
        return section(anchor, title, failed=f"This section could not be built: {type(exc).__name__}: {exc}")


def _clean_figures(figures: Path) -> None:
    if figures.is_dir():
        for p in sorted(figures.glob("*.png")):
            p.unlink()
    figures.mkdir(parents=True, exist_ok=True)


def build_scene_report(
    layout: RunLayout, scene: str, out_dir: str | Path | None = None, *, config: ReportConfig | None = None
) -> Path:
    """Write the HTML report of ``scene`` (module docstring) and return the path of its ``index.html``.

    Args:
        out_dir: report directory (default ``layout.report_dir(scene)``); its ``figures/*.png``
            are replaced.

    Raises:
        BadInputError: ``scene`` is not a sanitised scene id.
        ArtifactError: the scene has no directory under the run root.
    """
    config = config or ReportConfig()
    if not layout.scene_dir(scene).is_dir():
        raise ArtifactError(f"scene {scene!r} has no directory under {layout.root}")
    out = Path(out_dir) if out_dir is not None else layout.report_dir(scene)
    ctx = _Context(_Scene(layout, scene), config, out / _FIGURES_DIR)
    _clean_figures(ctx.figures)
    body = [_render_section(anchor, title, build, ctx) for anchor, title, build in _SECTIONS]
    page = _page(f"Self-Geometry report: {scene}", [(a, t) for a, t, _ in _SECTIONS], body)
    index = out / "index.html"
    atomic_write_bytes(index, page)
    logger.info("scene %s: report written to %s", scene, index)
    return index


# --------------------------------------------------------------------------------------------
# Batch report
# --------------------------------------------------------------------------------------------


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _batch_metric_rows(
    per_scene: Mapping[str, dict[str, dict[tuple[str, str], float]]], datasets: Mapping[str, str], base: str
) -> list[Sequence[object]]:
    from selfgeom.eval.tables import SUMMARY_COLUMNS

    keys = [(mode, metric) for _, mode, metric, _ in SUMMARY_COLUMNS]
    rows: list[Sequence[object]] = []
    all_methods = _methods({m for v in per_scene.values() for m in v}, base)
    for scene, values in per_scene.items():
        for method in _methods(values, base):
            ref = values.get(base, {}) if method != base else {}
            rows.append((scene, method, *(_value_cell(values[method].get(k), ref.get(k), _higher_is_better(k[1]))
                                          for k in keys)))  # fmt: skip
    groups = [("all scenes", list(per_scene))]
    if len(set(datasets.values())) > 1:
        groups += [(d, [s for s in per_scene if datasets.get(s) == d]) for d in sorted(set(datasets.values()))]
    for group, scenes in groups:
        for method in all_methods:
            cells: list[object] = []
            for k in keys:
                have = [s for s in scenes if k in per_scene[s].get(method, {})]
                value = _mean([per_scene[s][method][k] for s in have])
                ref = None
                if method != base and have and all(k in per_scene[s].get(base, {}) for s in have):
                    ref = _mean([per_scene[s][base][k] for s in have])
                cells.append(_value_cell(value, ref, _higher_is_better(k[1])))
            rows.append((_Cell(f"mean, {group}", cls="l"), method, *cells))
    return rows


def build_batch_report(
    layout: RunLayout,
    scenes: Sequence[str] | None = None,
    out_dir: str | Path | None = None,
    *,
    config: ReportConfig | None = None,
) -> Path:
    """Write the batch report over ``scenes`` (default: every scene of the run root) and the scene
    reports it links to; return the path of its ``index.html``.

    Args:
        out_dir: report directory (default ``layout.batch_report_dir()``); scene reports go to
            ``<out_dir>/scenes/<scene>/``.
    """
    from selfgeom.eval.tables import SUMMARY_COLUMNS
    from selfgeom.pipeline.stages import STAGE_ORDER

    config = config or ReportConfig()
    scenes = list(layout.scene_ids() if scenes is None else scenes)
    out = Path(out_dir) if out_dir is not None else layout.batch_report_dir()
    base = config.baseline_method
    status_rows, per_scene, datasets, failures = [], {}, {}, []
    for scene in scenes:
        link = f"scenes/{urllib.parse.quote(scene)}/index.html"
        try:
            build_scene_report(layout, scene, out / "scenes" / scene, config=config)
        except ArtifactError as exc:
            failures.append(f"{scene}: {exc}")
            continue
        sc = _Scene(layout, scene)
        cells = [_Cell(st.state, title=st.detail, cls=_status_class(st.state)) for st in sc.states.values()]
        status_rows.append((_Cell(scene, href=link), *cells))
        try:
            rows, _ = sc.metrics
        except (_Unavailable, SelfGeomError, OSError, ValueError) as exc:
            logger.info("scene %s: no metrics for the batch report (%s)", scene, exc)
            continue
        values: dict[str, dict[tuple[str, str], float]] = {}
        for r in rows:
            values.setdefault(str(r["method"]), {})[(str(r["mode"]), str(r["metric"]))] = float(r["value"])
            datasets[scene] = str(r["dataset"])
        per_scene[scene] = values
    batch = _macros("batch.html.j2")
    section = _macros("sections.html.j2").section
    columns = [label for label, *_ in SUMMARY_COLUMNS]
    metric_rows = _batch_metric_rows(per_scene, datasets, base) if per_scene else []
    sections = [
        section("stages", "Stages", body=batch.stages(list(STAGE_ORDER), status_rows, failures)),
        section("metrics", "Metrics", body=batch.metrics(columns, metric_rows, base)),
    ]
    page = _page(f"Self-Geometry batch report: {len(scenes)} scenes", [("stages", "Stages"), ("metrics", "Metrics")],
                 sections)  # fmt: skip
    index = out / "index.html"
    atomic_write_bytes(index, page)
    logger.info("batch report over %d scenes written to %s", len(scenes), index)
    return index
