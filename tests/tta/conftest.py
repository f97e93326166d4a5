"""Fixtures shared by the TTA tests."""

from __future__ import annotations

import pytest

from selfgeom.datasets.synthetic import SyntheticSceneConfig, generate_scene


@pytest.fixture(scope="module")
def synth():
    """A 4-view 128 x 96 synthetic orbit (exact GT) for the loop's mechanics."""
    cfg = SyntheticSceneConfig(trajectory="orbit", n_views=4, width=128, height=96, seed=200010, n_objects=6)
    return generate_scene(cfg)
