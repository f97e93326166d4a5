"""VGGT and π3 adapters: LoRA regexes against the documented module names, output conversions
with hand-built predictions, the π3 intrinsics fit, missing-package errors, and (only where the
git-only packages are installed) LoRA counts on the real module trees."""

from __future__ import annotations

import importlib.util
import math
import sys

import pytest
import torch

from selfgeom.errors import BadInputError, ConfigError, GeometryError, ShapeError
from selfgeom.geometry.camera import invert_pose, pixel_grid, relative_pose, unproject_depth_map
from selfgeom.geometry.conventions import intrinsics_from_local_points, vggt_pose_encoding_to_cam_from_world
from selfgeom.geometry.so3 import axis_angle_to_rotmat
from selfgeom.models.base import match_module_names
from selfgeom.models.lora import LoRAConfig, inject_lora
from selfgeom.models.pi3 import PI3_QKV_REGEX, PI3X_UNBUILT_KEYS, Pi3Adapter, pi3_predictions_to_output
from selfgeom.models.registry import get_adapter
from selfgeom.models.vggt import VGGT_QKV_REGEX, VGGT_UNBUILT_KEYS, VGGTAdapter, vggt_predictions_to_output

# Module names as docs/vfm-adapters.md lists them (VGGT 44b3afb, Pi3 9fa3ddb).
VGGT_TARGETS = [
    f"aggregator.{part}.{i}.attn.qkv"
    for part in ("patch_embed.blocks", "frame_blocks", "global_blocks")
    for i in range(24)
]
VGGT_OTHERS = [
    *(f"camera_head.trunk.{i}.attn.qkv" for i in range(4)),
    "aggregator.frame_blocks.0.attn.proj",
    "aggregator.frame_blocks.0.attn",
    "aggregator.patch_embed.blocks.0.attn.qkv.lora_A",
    "depth_head.projects.0",
    "track_head.tracker.updateformer.time_blocks.0.attn.out_proj",
]
PI3_TARGETS = [f"encoder.blocks.{i}.attn.qkv" for i in range(24)]
PI3_OTHERS = [
    *(f"decoder.{i}.attn.qkv" for i in range(36)),
    *(f"{head}.blocks.{i}.attn.qkv" for head in ("point_decoder", "conf_decoder", "camera_decoder") for i in range(5)),
    "encoder.blocks.0.attn.proj",
    "encoder.patch_embed.proj",
]
PI3X_EXTRA = [
    *(f"depth_encoder.blocks.{i}.attn.qkv" for i in range(24)),
    *(f"pose_inject_blk.{i}.attn.qkv" for i in range(5)),
]
R64 = 4 * 64 * 1024  # LoRA parameters of one Linear(1024, 3072) at r=64


def test_vggt_regex_selects_the_72_aggregator_qkvs_and_not_the_camera_head() -> None:
    names = VGGT_OTHERS + VGGT_TARGETS
    assert match_module_names(names, VGGT_QKV_REGEX) == VGGT_TARGETS
    assert len(VGGT_TARGETS) * R64 == 18_874_368


def test_pi3_regex_selects_the_encoder_only_and_is_anchored_against_depth_encoder() -> None:
    names = PI3X_EXTRA + PI3_OTHERS + PI3_TARGETS
    assert match_module_names(names, PI3_QKV_REGEX) == PI3_TARGETS
    assert len(PI3_TARGETS) * R64 == 6_291_456
    # the pitfall the anchor avoids: an unanchored search also hits depth_encoder
    import re

    assert any(re.search(r"encoder\.blocks\.\d+\.attn\.qkv", n) for n in PI3X_EXTRA)
    with pytest.raises(ConfigError, match="anchored"):
        match_module_names(names, r"encoder\.blocks\.\d+\.attn\.qkv")


def test_unbuilt_head_patterns() -> None:
    rx_v = VGGT_UNBUILT_KEYS
    assert match_module_names(["point_head.scratch.x.weight", "track_head.a.b", "depth_head.x"], rx_v) == [
        "point_head.scratch.x.weight", "track_head.a.b"]
    keys = ["depth_encoder.blocks.0.attn.qkv.weight", "depth_emb", "ray_embed.proj.weight",
            "pose_inject_blk.0.attn.qkv.bias", "encoder.blocks.0.attn.qkv.weight", "depth_embx"]
    assert match_module_names(keys, PI3X_UNBUILT_KEYS) == keys[:4]


def _fov(f: float, side: int) -> float:
    return 2 * math.atan((side / 2) / f)


def test_vggt_predictions_are_converted_to_selfgeom_conventions() -> None:
    h, w, n = 28, 42, 2
    s = math.sqrt(0.5)
    pose_enc = torch.tensor(
        [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, _fov(30.0, h), _fov(40.0, w)],
         [1.0, 2.0, 3.0, 0.0, 0.0, s, s, _fov(50.0, h), _fov(50.0, w)]]
    )[None]
    depth = torch.rand(1, n, h, w, 1) + 0.5
    conf = 1 + torch.rand(1, n, h, w)
    out = vggt_predictions_to_output({"pose_enc": pose_enc, "depth": depth, "depth_conf": conf}, (h, w))
    torch.testing.assert_close(out.cam_from_world[0], torch.eye(4))
    # quat xyzw (0, 0, sin 45, cos 45): +90 degrees about z; translation is cam_from_world's t
    expected = torch.tensor([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0, 0, 0, 1.0]])
    torch.testing.assert_close(out.cam_from_world[1], expected, atol=1e-6, rtol=0)
    K0 = torch.tensor([[40.0, 0.0, w / 2], [0.0, 30.0, h / 2], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(out.K[0], K0)
    assert torch.equal(out.depth, depth[0, ..., 0]) and torch.equal(out.depth_conf, conf[0])
    # view 0's predicted pose is not exactly the identity: the cameras are re-based on it
    moved = pose_enc.clone()
    moved[0, 0, :3] = torch.tensor([0.5, -0.2, 0.1])
    moved[0, 0, 3:7] = torch.tensor([0.0, math.sin(0.1), 0.0, math.cos(0.1)])
    again = vggt_predictions_to_output({"pose_enc": moved, "depth": depth, "depth_conf": conf}, (h, w))
    assert torch.equal(again.cam_from_world[0], torch.eye(4))
    raw, _ = vggt_pose_encoding_to_cam_from_world(moved[0], (h, w))
    torch.testing.assert_close(again.cam_from_world[1], relative_pose(raw[1], raw[0]), atol=1e-6, rtol=0)
    with pytest.raises(ShapeError, match="pose_enc"):
        vggt_predictions_to_output({"pose_enc": pose_enc, "depth": depth[..., 0], "depth_conf": conf}, (h, w))
    with pytest.raises(BadInputError, match="no 'depth'"):
        vggt_predictions_to_output({"pose_enc": pose_enc, "depth_conf": conf}, (h, w))


def _scene(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three world_from_cam poses, a known K and local point maps at 28x42."""
    g = torch.Generator().manual_seed(0)
    h, w = 28, 42
    R = axis_angle_to_rotmat(torch.randn(3, 3, generator=g, dtype=dtype) * 0.4)
    world_from_cam = torch.eye(4, dtype=dtype).repeat(3, 1, 1)
    world_from_cam[:, :3, :3] = R
    world_from_cam[:, :3, 3] = torch.randn(3, 3, generator=g, dtype=dtype)
    K = torch.tensor([[55.0, 0.0, 19.3], [0.0, 52.0, 14.8], [0.0, 0.0, 1.0]], dtype=dtype)
    depth = 1.0 + torch.rand(3, h, w, generator=g, dtype=dtype)
    return world_from_cam, K, unproject_depth_map(depth, K)


def test_intrinsics_fit_recovers_a_hand_built_camera_exactly() -> None:
    _, K, points = _scene()
    torch.testing.assert_close(intrinsics_from_local_points(points), K.expand(3, 3, 3), atol=1e-9, rtol=0)
    # outliers with zero weight and points behind the camera are ignored
    corrupt = points.clone()
    corrupt[:, 3, 5] = torch.tensor([9.0, -9.0, 1.0], dtype=torch.float64)
    corrupt[:, 7, 9, 2] = -1.0
    weights = torch.ones(3, 28, 42, dtype=torch.float64)
    weights[:, 3, 5] = 0.0
    torch.testing.assert_close(intrinsics_from_local_points(corrupt, weights), K.expand(3, 3, 3), atol=1e-9, rtol=0)
    assert not torch.allclose(intrinsics_from_local_points(corrupt), K.expand(3, 3, 3), atol=1e-3)


def test_intrinsics_fit_with_the_principal_point_at_the_centre() -> None:
    h, w = 28, 42
    K = torch.tensor([[60.0, 0.0, w / 2], [0.0, 61.0, h / 2], [0.0, 0.0, 1.0]])
    points = unproject_depth_map(torch.full((2, 1, h, w), 3.0), K)  # batch (2, 1)
    out = intrinsics_from_local_points(points, center_principal_point=True)
    assert out.shape == (2, 1, 3, 3)
    torch.testing.assert_close(out, K.expand(2, 1, 3, 3), atol=1e-4, rtol=0)


def test_intrinsics_fit_is_differentiable_and_rejects_degenerate_maps() -> None:
    _, _, points = _scene()
    p = points[:1, :6, :7].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: intrinsics_from_local_points(x)[..., :2, :], (p,))
    flat = points.clone()
    flat[..., 0] = flat[..., 2]  # x/z = 1 everywhere: fx undetermined
    with pytest.raises(GeometryError, match="no spread"):
        intrinsics_from_local_points(flat)
    behind = points.clone()
    behind[..., 2] = -1.0
    with pytest.raises(GeometryError, match="no pixel"):
        intrinsics_from_local_points(behind)
    with pytest.raises(ShapeError):
        intrinsics_from_local_points(points[..., :2])
    assert pixel_grid(2, 3)[1, 2].tolist() == [2.0, 1.0]  # the grid the fit assumes


def test_pi3_predictions_are_converted_to_selfgeom_conventions() -> None:
    world_from_cam, K, points = _scene(torch.float32)
    logits = torch.randn(1, 3, 28, 42, 1)
    out = pi3_predictions_to_output(
        {"camera_poses": world_from_cam[None], "local_points": points[None], "conf": logits}
    )
    assert torch.equal(out.cam_from_world[0], torch.eye(4))  # view 0 re-based exactly
    cam_from_world = invert_pose(world_from_cam)
    for i, j in ((1, 0), (2, 1)):
        torch.testing.assert_close(
            relative_pose(out.cam_from_world[i], out.cam_from_world[j]),
            relative_pose(cam_from_world[i], cam_from_world[j]), atol=1e-5, rtol=0,
        )
    assert torch.equal(out.depth, points[..., 2])
    torch.testing.assert_close(out.depth_conf, torch.sigmoid(logits[0, ..., 0]))
    assert bool((out.depth_conf > 0).all())
    torch.testing.assert_close(out.K, K.expand(3, 3, 3), atol=2e-3, rtol=0)
    with pytest.raises(ShapeError, match="camera_poses"):
        pi3_predictions_to_output({"camera_poses": world_from_cam, "local_points": points[None], "conf": logits})
    with pytest.raises(BadInputError, match="no 'conf'"):
        pi3_predictions_to_output({"camera_poses": world_from_cam[None], "local_points": points[None]})


@pytest.mark.parametrize(
    ("module", "build", "needle"),
    [
        ("vggt", lambda: VGGTAdapter(random_init=True), "git clone https://github.com/facebookresearch/vggt.git"),
        ("pi3", lambda: Pi3Adapter("pi3", random_init=True), "git clone https://github.com/yyfz/Pi3.git"),
        ("pi3", lambda: Pi3Adapter("pi3x", device="meta"), "git checkout 9fa3ddb"),
        ("vggt", lambda: get_adapter("vggt", random_init=True), "pip install --no-deps -e ."),
    ],
)
def test_missing_package_names_the_install_command(
    monkeypatch: pytest.MonkeyPatch, module: str, build: object, needle: str
) -> None:
    for name in [module, *(m for m in sys.modules if m.startswith(f"{module}."))]:
        monkeypatch.setitem(sys.modules, name, None)  # import fails even where the package is installed and loaded
    with pytest.raises(ConfigError, match="git-only") as info:
        build()  # type: ignore[operator]
    assert needle in str(info.value)
    assert f"{sys.executable} -m pip install" in str(info.value)


def test_constructor_errors_before_any_import() -> None:
    with pytest.raises(ConfigError, match="facebook/VGGT-1B"):
        VGGTAdapter()
    with pytest.raises(ConfigError, match="yyfz233/Pi3X"):
        Pi3Adapter("pi3x")
    with pytest.raises(ConfigError, match="unknown π3 variant"):
        Pi3Adapter("pi4", random_init=True)
    assert not Pi3Adapter.reference_view_is_first and VGGTAdapter.reference_view_is_first


def _have(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


@pytest.mark.skipif(not _have("vggt"), reason="git-only package 'vggt' not installed; see selfgeom.models.vggt")
def test_vggt_real_module_tree_lora_count() -> None:
    adapter = VGGTAdapter(device="meta")
    qkvs = [n for n, _ in adapter.module.named_modules() if n.endswith(".attn.qkv")]
    assert set(VGGT_TARGETS) <= set(qkvs) and "camera_head.trunk.0.attn.qkv" in qkvs
    report = inject_lora(adapter.module, adapter.qkv_target_regex, LoRAConfig(r=64))
    assert report.target_modules == tuple(VGGT_TARGETS)
    assert report.trainable_params == 18_874_368


@pytest.mark.skipif(not _have("vggt"), reason="git-only package 'vggt' not installed; see selfgeom.models.vggt")
def test_vggt_depth_head_is_checkpointed_per_frame_unless_switched_off() -> None:
    checkpointed = VGGTAdapter(device="meta").module.depth_head
    plain = VGGTAdapter(device="meta", checkpointing=False).module.depth_head
    assert getattr(type(checkpointed), "_selfgeom_checkpointed", False)
    assert not getattr(type(plain), "_selfgeom_checkpointed", False)
    assert type(checkpointed).__mro__[1] is type(plain)  # the official class, subclassed
    assert list(checkpointed.state_dict()) == list(plain.state_dict())


@pytest.mark.skipif(not _have("pi3"), reason="git-only package 'pi3' not installed; see selfgeom.models.pi3")
@pytest.mark.parametrize("variant", ["pi3", "pi3x"])
def test_pi3_real_module_tree_lora_count(variant: str) -> None:
    from selfgeom.models.loading import meta_device_init
    from selfgeom.models.pi3 import build_pi3_network

    with meta_device_init():
        net = build_pi3_network(variant, multimodal=True)  # Pi3X with depth_encoder present
    qkvs = [n for n, _ in net.named_modules() if n.endswith(".attn.qkv")]
    if variant == "pi3x":
        assert "depth_encoder.blocks.0.attn.qkv" in qkvs
    report = inject_lora(net, PI3_QKV_REGEX, LoRAConfig(r=64))
    assert report.target_modules == tuple(PI3_TARGETS)
    assert report.trainable_params == 6_291_456
