"""The manifest assembly common to the DA3 benchmark loaders."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from selfgeom.datasets._scene import SamplingOptions, ViewCandidate, build_manifest, gt_geometry
from selfgeom.schemas.manifest import SceneManifest

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing.Unpack from Python 3.11

__all__ = ["protocol_manifest"]


def protocol_manifest(
    dataset: str,
    scene: str,
    root: Path,
    candidates: Sequence[ViewCandidate],
    *,
    geometry: Path,
    kind: Literal["mesh", "points"],
    eval_preset: str,
    source: Path,
    provenance: dict[str, Any] | None = None,
    principal_point_offset_px: float = 0.0,
    **sampling: Unpack[SamplingOptions],
) -> SceneManifest:
    """Scene ``<dataset>-<scene>`` with its GT geometry; the provenance names the loader and the
    scene, then ``provenance``, then ``da3_principal_point_offset_px``."""
    sid = f"{dataset}-{scene}"
    return build_manifest(
        scene_id=sid,
        root=root,
        dataset=dataset,
        candidates=candidates,
        scene_gt=gt_geometry(geometry, root, kind=kind, eval_preset=eval_preset, scene=sid),
        provenance={
            "loader": dataset,
            "scene": scene,
            **(provenance or {}),
            "da3_principal_point_offset_px": principal_point_offset_px,
        },
        source=source,
        **sampling,
    )
