"""Fixtures of the pipeline runner / flow tests: tiny synthetic scenes, datasets of them, one Prefect server.

Prefect is quiet (warnings only, no analytics) and its state lives in a temporary home. The
server (``prefect_test_harness``) is started once per session and only by tests that ask for it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="selfgeom-prefect-"))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("PREFECT_LOGGING_TO_API_ENABLED", "false")


@pytest.fixture(scope="session")
def prefect_server() -> Iterator[None]:
    """One Prefect API server (a real one in a subprocess: Dask workers reach it too)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


def _scene(root: Path, n_views: int) -> Path:
    import torch

    from selfgeom.datasets.synthetic import SyntheticSceneConfig, load_or_generate

    torch.set_num_threads(1)
    cfg = SyntheticSceneConfig.preset(
        "demo", trajectory="walk", n_views=n_views, width=160, height=120, gt_points=20_000
    )
    return Path(load_or_generate(cfg, root).root)


@pytest.fixture(scope="session")
def tiny_scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-view 160x120 synthetic indoor walk with exact GT (generated once per session)."""
    return _scene(tmp_path_factory.mktemp("scenes"), 4)


@pytest.fixture(scope="session")
def colmap_scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same walk with 8 views: COLMAP's global mapper reconstructs it (the 4-view one it does not)."""
    return _scene(tmp_path_factory.mktemp("scenes8"), 8)


def copy_scene(src: Path, dst: Path, scene_id: str) -> Path:
    """A copy of the scene folder ``src`` at ``dst`` whose manifest names it ``scene_id``."""
    shutil.copytree(src, dst)
    manifest = dst / "manifest.json"
    data = json.loads(manifest.read_text(encoding="utf-8"))
    data["scene_id"] = scene_id
    manifest.write_text(json.dumps(data), encoding="utf-8")
    return dst


@pytest.fixture(scope="session")
def make_dataset(tiny_scene_dir: Path):
    """``make_dataset(root, ["a", "b"])`` -> ``root``, a dataset directory with one copy of a scene
    (default the tiny one) per id."""

    def make(root: Path, ids: list[str], source: Path | None = None) -> Path:
        root.mkdir(parents=True, exist_ok=True)
        for sid in ids:
            copy_scene(source or tiny_scene_dir, root / sid, sid)
        return root

    return make


@pytest.fixture
def fail_once(monkeypatch: pytest.MonkeyPatch):
    """``fail_once(module, name, error)`` makes the stage runner ``module.name`` raise ``error`` on
    its first call and run normally after; returns the list that gets one entry per call."""

    def patch(module: Any, name: str, error: BaseException) -> list[int]:
        real, calls = getattr(module, name), []

        def flaky(config, layout, scene):
            calls.append(1)
            if len(calls) == 1:
                raise error
            return real(config, layout, scene)

        monkeypatch.setattr(module, name, flaky)
        return calls

    return patch
