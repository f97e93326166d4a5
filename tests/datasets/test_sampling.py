"""DA3 frame sampling, reference view and model input resolution (protocol §4, §5)."""

from __future__ import annotations

import random

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from selfgeom.datasets.sampling import (
    da3_sample_indices,
    model_input_intrinsics,
    model_input_size,
    nearest_multiple,
    reference_view,
    resize_for_model,
    subsample_manifest,
)
from selfgeom.errors import ConfigError
from selfgeom.schemas.manifest import SceneManifest, ViewRecord

# Protocol §4 test vectors (Python 3.11): N -> max, first ten sorted indices, last three.
VECTORS = [
    (1000, 100, [1, 16, 18, 24, 33, 34, 38, 49, 53, 56], [928, 940, 965]),
    (500, 100, [4, 6, 7, 11, 21, 26, 37, 41, 45, 50], [462, 468, 479]),
    (30, 20, [1, 2, 5, 6, 9, 10, 11, 12, 13, 14], [26, 27, 29]),
]


def _global_recipe(n: int, max_frames: int) -> list[int]:
    """The protocol's code verbatim, on the global ``random`` module (state restored after)."""
    state = random.getstate()
    try:
        random.seed(42)
        idx = list(range(n))
        random.shuffle(idx)
        return sorted(idx[:max_frames])
    finally:
        random.setstate(state)


@pytest.mark.parametrize(("n", "max_frames", "first", "last"), VECTORS)
def test_protocol_vectors(n: int, max_frames: int, first: list[int], last: list[int]) -> None:
    sel = da3_sample_indices(n, max_frames)
    assert len(sel) == max_frames
    assert sel[:10] == first
    assert sel[-3:] == last
    assert sel == sorted(set(sel))
    assert sel == _global_recipe(n, max_frames)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 400), max_frames=st.integers(1, 150))
def test_local_rng_equals_global_recipe(n: int, max_frames: int) -> None:
    sel = da3_sample_indices(n, max_frames)
    expected = list(range(n)) if n <= max_frames else _global_recipe(n, max_frames)
    assert sel == expected


def test_sampling_leaves_global_random_state_alone() -> None:
    random.seed(7)
    before = random.getstate()
    da3_sample_indices(1000, 100)
    assert random.getstate() == before


def test_small_scenes_and_none_keep_all_frames() -> None:
    assert da3_sample_indices(100, 100) == list(range(100))
    assert da3_sample_indices(7, 100) == list(range(7))
    assert da3_sample_indices(1000, None) == list(range(1000))
    assert da3_sample_indices(1000, 100, seed=1) != da3_sample_indices(1000, 100, seed=42)
    with pytest.raises(ConfigError):
        da3_sample_indices(10, 0)


def _manifest(n: int) -> SceneManifest:
    views = tuple(ViewRecord(name=f"v{i:04d}", image_path=f"v{i:04d}.png", width=8, height=6) for i in range(n))
    return SceneManifest(scene_id="s", root="/tmp", views=views)


def test_subsample_manifest_and_reference_view() -> None:
    m = _manifest(1000)
    sub = subsample_manifest(m, 100)
    sel = da3_sample_indices(1000, 100)
    assert [v.name for v in sub.views] == [f"v{i:04d}" for i in sel]
    assert sub.provenance["frame_indices"] == sel
    assert reference_view(sub).name == "v0001"  # first of the sorted selection
    assert sub.provenance["reference_view"] == "v0001"
    # A second sampling composes: indices still point into the original order.
    sub2 = subsample_manifest(sub, 20)
    inner = da3_sample_indices(100, 20)
    assert sub2.provenance["frame_indices"] == [sel[i] for i in inner]
    assert subsample_manifest(m, None) is m


@pytest.mark.parametrize(
    ("wh", "expected"),
    [
        ((640, 480), (504, 378)),  # 7Scenes
        ((1920, 1440), (504, 378)),  # ScanNet++ iPhone
        ((1600, 1200), (504, 378)),  # DTU
        ((6048, 4032), (504, 336)),  # ETH3D
        ((1920, 1080), (504, 280)),  # 16:9
        ((1280, 720), (504, 280)),
        ((480, 640), (378, 504)),  # portrait
    ],
)
def test_protocol_resolution_table(wh: tuple[int, int], expected: tuple[int, int]) -> None:
    assert model_input_size(*wh) == expected


def test_rounding_rules() -> None:
    assert nearest_multiple(21, 14) == 28  # tie 14 | 28 rounds up
    assert nearest_multiple(20, 14) == 14
    assert nearest_multiple(22, 14) == 28
    assert nearest_multiple(3, 14) == 14
    # 504 x 273 (tie between 266 and 280) -> 280
    assert model_input_size(1008, 546) == (504, 280)
    # longest side already 504: no first resize
    assert model_input_size(504, 300) == (504, 294)
    # configurable resolution
    assert model_input_size(640, 480, process_res=518) == (518, 392)
    # First step rounds half-to-even like Python's round(): 41 * 0.5 = 20.5 -> 20 -> 14.
    # (Half-up would give 21, a tie between 14 and 28, -> 28.)
    assert model_input_size(1008, 41) == (504, 14)


def test_model_input_intrinsics_centre_convention() -> None:
    K = torch.tensor([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K2 = model_input_intrinsics(K, 640, 480)
    s = 504 / 640
    assert torch.allclose(K2[0, 0], torch.tensor(585.0 * s, dtype=torch.float64))
    assert torch.allclose(K2[0, 2], torch.tensor((320.0 + 0.5) * s - 0.5, dtype=torch.float64))
    assert torch.allclose(K2[1, 2], torch.tensor((240.0 + 0.5) * (378 / 480) - 0.5, dtype=torch.float64))
    # The image edges map to the resized image edges: u = -0.5 -> -0.5, u = W - 0.5 -> W' - 0.5.
    for u, u2 in ((-0.5, -0.5), (639.5, 503.5)):
        x = (u - K[0, 2]) / K[0, 0]
        assert float(K2[0, 0] * x + K2[0, 2]) == pytest.approx(u2, abs=1e-9)
    batched = model_input_intrinsics(K.expand(3, 3, 3), 640, 480)
    assert batched.shape == (3, 3, 3)


def test_resize_for_model_matches_two_step_cv2() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    out = resize_for_model(img)
    assert out.shape == (378, 504, 3)
    step1 = cv2.resize(img, (504, 378), interpolation=cv2.INTER_AREA)
    assert np.array_equal(out, step1)  # 640x480 -> 504x378 already multiples of 14
    img2 = rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    out2 = resize_for_model(img2)
    a = cv2.resize(img2, (504, 284), interpolation=cv2.INTER_AREA)
    b = cv2.resize(a, (504, 280), interpolation=cv2.INTER_AREA)
    assert out2.shape == (280, 504, 3) and np.array_equal(out2, b)
    small = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    up = resize_for_model(small)
    assert up.shape == (378, 504, 3)
    assert np.array_equal(up, cv2.resize(small, (504, 378), interpolation=cv2.INTER_CUBIC))
