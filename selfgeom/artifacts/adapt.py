"""The adapt stage's ``result.json`` (:class:`AdaptRecord`) and its per-iteration history table
(``adapt_history`` in :data:`selfgeom.schemas.artifacts.TABLES`). Its LoRA weights are read and
written by :mod:`selfgeom.models.lora`."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from selfgeom.errors import SchemaError
from selfgeom.pipeline.layout import RunLayout
from selfgeom.schemas.artifacts import HISTORY_SCHEMA, atomic_write_bytes, read_table, write_table
from selfgeom.schemas.config import canonical_json

__all__ = ["AdaptRecord", "read_adapt_result", "read_history", "write_adapt_result", "write_history"]

_RESULT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class AdaptRecord:
    """``result.json`` of the adapt stage."""

    scene: str
    model: str
    weights: str | None
    target: int
    best_iteration: int | None
    best_metric: float | None
    stop_reason: str | None
    train_pairs: list[list[int]]
    holdout_pairs: list[list[int]]
    guard_note: str
    lora_targets: list[str]
    timings: dict[str, float]
    iterations: int
    model_options: list[str] = dataclasses.field(default_factory=list)
    """The adapter options the LoRA was trained with (:func:`~selfgeom.models.runtime.canonical_model_options`)."""


def write_adapt_result(path: Path, record: AdaptRecord, *, stage_key: str) -> None:
    """Store ``record`` as canonical JSON at ``path`` (``layout.adapt_result(..., within=...)``)."""
    payload = {"result_version": _RESULT_VERSION, "stage_key": stage_key, **dataclasses.asdict(record)}
    atomic_write_bytes(path, canonical_json(payload).encode())


def read_adapt_result(layout: RunLayout, scene: str) -> AdaptRecord:
    """The adapt stage's ``result.json``."""
    path = layout.adapt_result(scene)
    data = json.loads(path.read_text(encoding="utf-8"))
    if data.pop("result_version", None) != _RESULT_VERSION:
        raise SchemaError(f"{path}: unknown result_version; re-run the adapt stage")
    data.pop("stage_key", None)
    return AdaptRecord(**data)


def write_history(path: Path, history: Sequence[dict[str, Any]], *, stage_key: str, config_json: str) -> None:
    """Store the loop's history rows (a missing column is null) as the ``adapt_history`` table."""
    table = pa.table({f.name: [row.get(f.name) for row in history] for f in HISTORY_SCHEMA}, schema=HISTORY_SCHEMA)
    write_table(path, table, kind="adapt_history", stage_key=stage_key, config_json=config_json)


def read_history(layout: RunLayout, scene: str) -> pa.Table:
    """The adapt history table of ``scene`` (schema checked)."""
    return read_table(layout.adapt_history(scene), "adapt_history")
