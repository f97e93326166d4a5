"""The select_views stage's ``selection.json``: the FAN target view and the GRV record behind it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from selfgeom.errors import ArtifactError, SchemaError
from selfgeom.pipeline.layout import RunLayout
from selfgeom.schemas.artifacts import atomic_write_bytes
from selfgeom.schemas.config import canonical_json

__all__ = ["SelectedViews", "read_selected_views", "write_selected_views"]

_SELECTION_VERSION = 1


@dataclasses.dataclass(frozen=True)
class SelectedViews:
    """The stored selection. Per view ``v``: ``active_bins[v]`` / ``entropy[v]`` (nats) with ``v``
    as the target, ``bins[v]`` (``-1`` for the target) and ``angles_deg[v]`` to the target;
    ``bin_counts`` sources per bin of the target."""

    scene: str
    view_names: tuple[str, ...]
    target: int
    target_mode: str
    candidates: tuple[int, ...]
    grv_target: int
    bin_width_deg: float
    num_bins: int
    active_bins: tuple[int, ...]
    entropy: tuple[float, ...]
    bins: tuple[int, ...]
    angles_deg: tuple[float, ...]
    bin_counts: tuple[int, ...]

    @property
    def target_name(self) -> str:
        return self.view_names[self.target]


def write_selected_views(path: Path, selection: SelectedViews, *, stage_key: str) -> None:
    """Store ``selection`` as canonical JSON at ``path`` (``layout.selected_views(..., within=...)``)."""
    record = {"selection_version": _SELECTION_VERSION, "stage_key": stage_key, **dataclasses.asdict(selection)}
    atomic_write_bytes(path, canonical_json(record).encode("utf-8"))


def read_selected_views(layout: RunLayout, scene: str) -> SelectedViews:
    """The :class:`SelectedViews` the select_views stage stored for ``scene``."""
    path = layout.selected_views(scene)
    if not path.is_file():
        raise ArtifactError(f"{path} does not exist; run the select_views stage of scene {scene!r}")
    data = json.loads(path.read_text(encoding="utf-8"))
    if data.pop("selection_version", None) != _SELECTION_VERSION:
        raise SchemaError(f"{path}: selection_version is not {_SELECTION_VERSION}; re-run select_views")
    data.pop("stage_key", None)
    fields = {f.name for f in dataclasses.fields(SelectedViews)}
    if set(data) != fields:
        raise SchemaError(f"{path}: keys {sorted(data)} differ from {sorted(fields)}; re-run select_views")
    return SelectedViews(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
