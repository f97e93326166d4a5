"""A checkpoint that simulates a kill right after its first save (shared by the resume tests)."""

from __future__ import annotations

from pathlib import Path

import pytest

from selfgeom.tta.loop import FileCheckpoint


class CheckpointCrash(RuntimeError):
    """Raised right after the first checkpoint is written."""


def crashing_checkpoint(directory: Path, monkeypatch: pytest.MonkeyPatch) -> FileCheckpoint:
    """A :class:`FileCheckpoint` in ``directory`` whose first save completes, then raises
    :class:`CheckpointCrash`, so a run stops with exactly one checkpoint on disk."""
    ckpt = FileCheckpoint(directory)
    real_save = ckpt.save

    def save_then_crash(state):
        real_save(state)
        raise CheckpointCrash

    monkeypatch.setattr(ckpt, "save", save_then_crash)
    return ckpt
