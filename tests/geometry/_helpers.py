"""What the geometry tests share: hypothesis seeds and settings, the dtype, random poses."""

from __future__ import annotations

import torch
from hypothesis import settings
from hypothesis import strategies as st

from selfgeom.geometry.camera import to_homogeneous_pose
from selfgeom.geometry.so3 import axis_angle_to_rotmat

F64 = torch.float64
SEEDS = st.integers(min_value=0, max_value=2**31 - 1)
"""Seeds of the property tests' ``torch.Generator``."""


def property_settings(max_examples: int) -> settings:
    """Hypothesis settings of a geometry property test: ``max_examples``, no deadline."""
    return settings(max_examples=max_examples, deadline=None)


def random_pose(
    g: torch.Generator, batch: tuple[int, ...] = (), dtype: torch.dtype = F64, translation_std: float = 3.0
) -> torch.Tensor:
    """``(*batch, 4, 4)`` rigid transform with rotation angle up to ~2.7 rad."""
    R = axis_angle_to_rotmat(torch.randn(*batch, 3, generator=g, dtype=dtype))
    t = translation_std * torch.randn(*batch, 3, 1, generator=g, dtype=dtype)
    return to_homogeneous_pose(torch.cat([R, t], dim=-1))
