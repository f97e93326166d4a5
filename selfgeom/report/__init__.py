"""HTML reports of a run root: per scene (PNG figures beside the page) and per batch of scenes.

- :func:`build_scene_report` ``(layout, scene, out_dir=None, *, config=None) -> Path`` of ``index.html``;
- :func:`build_batch_report` ``(layout, scenes=None, out_dir=None, *, config=None) -> Path``;
- :class:`ReportConfig`: depth views, colour scale, DPI, the baseline method of the Δ% columns;
- :func:`stage_states`: per-stage done / failed / pending of a scene (markers + the runner's run.json).

Sections and rules: :mod:`selfgeom.report.html`; figures: :mod:`selfgeom.report.plots`
(matplotlib is imported only when a figure is drawn).
"""

from selfgeom.report.html import ReportConfig, StageState, build_batch_report, build_scene_report, stage_states

__all__ = ["ReportConfig", "StageState", "build_batch_report", "build_scene_report", "stage_states"]
