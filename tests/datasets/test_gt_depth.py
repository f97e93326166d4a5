"""GT depth formats, invalid values, mask rules, shape and unit checks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from selfgeom.datasets.gt_depth import read_gt_depth, read_gt_valid_mask
from selfgeom.errors import BadInputError
from selfgeom.schemas.manifest import SceneManifest, ViewGT, ViewRecord

H, W = 24, 32


def _manifest(root: Path, **gt: object) -> SceneManifest:
    views = (
        ViewRecord(name="a", image_path="a.png", width=W, height=H, gt=ViewGT(**gt)),  # type: ignore[arg-type]
        ViewRecord(name="b", image_path="b.png", width=W, height=H),
    )
    return SceneManifest(scene_id="s", root=str(root), views=views)


def _depth_m(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.5, 4.0, (H, W))


def test_png_u16_millimetres_with_invalid_value(tmp_path: Path) -> None:
    d = _depth_m()
    raw = np.round(d * 1000).astype(np.uint16)
    raw[0, :5] = 65535
    raw[1, :3] = 0
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    m = _manifest(tmp_path, depth_path="d.png", depth_format="png_u16", depth_scale=0.001, depth_invalid_value=65535)
    depth, valid = read_gt_depth(m, "a")
    assert depth.dtype == np.float32 and depth.shape == (H, W) and valid.dtype == bool
    assert not valid[0, :5].any() and not valid[1, :3].any()
    assert valid.sum() == H * W - 8
    assert np.all(depth[~valid] == 0)
    np.testing.assert_allclose(depth[valid], (raw.astype(np.float64) * 0.001)[valid], rtol=1e-6)
    # Same view by index and by record.
    assert np.array_equal(read_gt_depth(m, 0)[1], valid)


def test_npy_and_raw_f32(tmp_path: Path) -> None:
    d = _depth_m(1).astype(np.float32)
    d[2, 2] = np.nan
    d[3, 3] = np.inf
    d[4, 4] = -1.0
    np.save(tmp_path / "d.npy", d)
    d.tofile(tmp_path / "d.raw")
    for fmt, name in (("npy", "d.npy"), ("raw_f32", "d.raw")):
        depth, valid = read_gt_depth(_manifest(tmp_path, depth_path=name, depth_format=fmt), "a")
        assert not valid[2, 2] and not valid[3, 3] and not valid[4, 4]
        assert valid.sum() == H * W - 3
        np.testing.assert_array_equal(depth[valid], d[valid])


def test_mask_rules(tmp_path: Path) -> None:
    np.save(tmp_path / "d.npy", _depth_m(2))
    mask = np.zeros((H, W), np.uint8)
    mask[5, :] = 1
    mask[6, :] = 2  # not 1: valid under valid_if_ne_1, invalid under valid_if_eq_0
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    _, v1 = read_gt_depth(_manifest(tmp_path, depth_path="d.npy", mask_path="m.png", mask_rule="valid_if_ne_1"), "a")
    assert not v1[5].any() and v1[6].all() and v1.sum() == H * W - W
    _, v0 = read_gt_depth(_manifest(tmp_path, depth_path="d.npy", mask_path="m.png", mask_rule="valid_if_eq_0"), "a")
    assert not v0[5].any() and not v0[6].any() and v0.sum() == H * W - 2 * W


def test_valid_mask_fallbacks(tmp_path: Path) -> None:
    mask = np.zeros((H, W), np.uint8)
    mask[0] = 1
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    only_mask = _manifest(tmp_path, depth_path=None, mask_path="m.png", mask_rule="valid_if_ne_1")
    v = read_gt_valid_mask(only_mask, "a")
    assert v is not None and not v[0].any() and v[1:].all()
    assert read_gt_valid_mask(_manifest(tmp_path), "a") is None
    assert read_gt_valid_mask(only_mask, "b") is None  # no GT at all
    with pytest.raises(BadInputError, match="no GT depth"):
        read_gt_depth(only_mask, "a")


def test_shape_mismatch_names_file(tmp_path: Path) -> None:
    np.save(tmp_path / "d.npy", np.ones((H + 1, W)))
    with pytest.raises(BadInputError, match="d.npy") as exc:
        read_gt_depth(_manifest(tmp_path, depth_path="d.npy"), "a")
    assert "image is 32x24" in str(exc.value)
    np.ones(H * W - 1, np.float32).tofile(tmp_path / "d.raw")
    with pytest.raises(BadInputError, match="d.raw"):
        read_gt_depth(_manifest(tmp_path, depth_path="d.raw", depth_format="raw_f32"), "a")
    cv2.imwrite(str(tmp_path / "m.png"), np.zeros((H, W + 2), np.uint8))
    np.save(tmp_path / "ok.npy", _depth_m())
    with pytest.raises(BadInputError, match="m.png"):
        read_gt_depth(_manifest(tmp_path, depth_path="ok.npy", mask_path="m.png"), "a")


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(BadInputError, match="missing"):
        read_gt_depth(_manifest(tmp_path, depth_path="nope.png", depth_format="png_u16"), "a")
    raw = np.round(_depth_m() * 1000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    data = (tmp_path / "d.png").read_bytes()
    (tmp_path / "half.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInputError, match="half.png"):
        read_gt_depth(_manifest(tmp_path, depth_path="half.png", depth_format="png_u16", depth_scale=0.001), "a")
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(BadInputError, match="uint16"):
        read_gt_depth(_manifest(tmp_path, depth_path="rgb.png", depth_format="png_u16"), "a")
    with pytest.raises(BadInputError, match="no ground truth"):
        read_gt_depth(_manifest(tmp_path, depth_path="d.png"), "b")


def test_wrong_units_are_rejected(tmp_path: Path) -> None:
    raw = np.round(_depth_m() * 1000).astype(np.uint16)  # millimetres
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    mm_as_m = _manifest(tmp_path, depth_path="d.png", depth_format="png_u16", depth_scale=1.0)
    with pytest.raises(BadInputError, match="millimetres declared as metres") as exc:
        read_gt_depth(mm_as_m, "a")
    assert "d.png" in str(exc.value)
    np.save(tmp_path / "m.npy", _depth_m())  # metres
    m_as_mm = _manifest(tmp_path, depth_path="m.npy", depth_scale=0.001)
    with pytest.raises(BadInputError, match="metres declared as millimetres"):
        read_gt_depth(m_as_mm, "a")
    depth, _ = read_gt_depth(mm_as_m, "a", plausible_median_m=None)  # check can be disabled
    assert depth.max() > 400
    # The protocol mask path does not apply the unit check.
    assert read_gt_valid_mask(mm_as_m, "a") is not None
