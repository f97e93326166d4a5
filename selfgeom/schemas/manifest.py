"""Scene manifest: the one description of a scene that every stage reads.

Conventions: ``K`` is in pixels of the *original* image with the OpenCV centre-origin convention
(the centre of the top-left pixel is (0, 0)); ``cam_from_world`` is 4x4 row-major, OpenCV axes
(x right, y down, z forward); GT depth is z-depth and becomes metres after ``* depth_scale``.
Relative paths are resolved against ``SceneManifest.root``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import unicodedata
from pathlib import Path
from typing import Any, Literal

from selfgeom.errors import BadInputError, SchemaError, SelfGeomError

__all__ = [
    "MANIFEST_SCHEMA_VERSION",
    "MAX_SCENE_ID_BYTES",
    "DepthFormat",
    "MaskRule",
    "SceneGT",
    "SceneManifest",
    "ViewGT",
    "ViewRecord",
    "sanitize_scene_id",
]

MANIFEST_SCHEMA_VERSION = 1

DepthFormat = Literal["npy", "png_u16", "raw_f32"]
"""``npy``: float array; ``png_u16``: 16-bit PNG; ``raw_f32``: headerless float32 H×W (ETH3D)."""

MaskRule = Literal["valid_if_ne_1", "valid_if_eq_0"]
"""How a GT mask image marks valid pixels (ETH3D: value 1 = invalid; HiRoom aliasing: 0 = valid)."""

MAX_SCENE_ID_BYTES = 120
"""Longer ids are cut and get a hash suffix, so a scene directory name always fits a filesystem."""


def _safe_char(ch: str) -> bool:
    # Letters, digits and "_" (any script), "." and "-", and combining marks, so that ids in
    # scripts with vowel signs (Devanagari, Thai) keep their meaning instead of collapsing.
    return ch.isalnum() or ch in "_.-" or unicodedata.category(ch).startswith("M")


def _sanitize_pass(text: str) -> str:
    text = unicodedata.normalize("NFC", text).strip().replace("\\", "/")
    text = "-".join(p for p in text.split("/") if p not in ("", ".", ".."))
    text = "".join(ch if _safe_char(ch) else "\0" for ch in text)
    text = re.sub("\0+", "_", text).strip("._-")
    while ".." in text:
        text = text.replace("..", ".")
    return unicodedata.normalize("NFC", text)


def sanitize_scene_id(raw: str) -> str:
    """A filesystem-safe, stable scene id.

    NFC-normalised; path separators become ``-``; ``.``/``..`` components are dropped; runs of
    other characters become ``_``; no leading/trailing ``._-`` (so ids never look hidden and never
    collide with the layout's ``_``-prefixed directories); no ``..`` inside. Ids longer than
    :data:`MAX_SCENE_ID_BYTES` (UTF-8) are cut and get an 8-hex sha256 suffix of the full id.
    Idempotent: ``sanitize_scene_id(sanitize_scene_id(x)) == sanitize_scene_id(x)``.

    ``"eth3d/courtyard"`` → ``"eth3d-courtyard"``; ``"../x"`` → ``"x"``.
    """
    text, prev = str(raw), None
    while text != prev:
        prev, text = text, _sanitize_pass(text)
    if len(text.encode("utf-8")) > MAX_SCENE_ID_BYTES:
        digest = hashlib.sha256(text.encode("utf-8")).hexdigest()[:8]
        head = text
        while len(head.encode("utf-8")) > MAX_SCENE_ID_BYTES - 9:
            head = head[:-1]
        text = f"{_sanitize_pass(head)}-{digest}"
    if not text:
        raise BadInputError(f"scene id {raw!r} is empty after sanitising", fix="give the scene a name")
    return text


def _matrix(value: Any, shape: tuple[int, int], what: str) -> tuple[tuple[float, ...], ...]:
    rows = tuple(tuple(float(x) for x in row) for row in value)
    if len(rows) != shape[0] or any(len(r) != shape[1] for r in rows):
        raise SchemaError(f"{what} must be {shape[0]}x{shape[1]}")
    if not all(math.isfinite(x) for r in rows for x in r):
        raise SchemaError(f"{what} has non-finite entries")
    return rows


@dataclasses.dataclass(frozen=True, kw_only=True)
class ViewGT:
    """Ground truth of one view. Optional fields are ``None`` when the dataset lacks them."""

    K: tuple[tuple[float, ...], ...] | None = None
    cam_from_world: tuple[tuple[float, ...], ...] | None = None
    depth_path: str | None = None
    depth_format: DepthFormat = "npy"
    depth_scale: float = 1.0
    depth_invalid_value: float | None = None
    mask_path: str | None = None
    mask_rule: MaskRule = "valid_if_ne_1"

    def __post_init__(self) -> None:
        if self.K is not None:
            object.__setattr__(self, "K", _matrix(self.K, (3, 3), "K"))
        if self.cam_from_world is not None:
            m = self.cam_from_world
            if len(m) == 3:
                m = [*m, [0.0, 0.0, 0.0, 1.0]]
            m = _matrix(m, (4, 4), "cam_from_world")
            if max(abs(a - b) for a, b in zip(m[3], (0.0, 0.0, 0.0, 1.0), strict=True)) > 1e-6:
                raise SchemaError(f"cam_from_world last row must be [0, 0, 0, 1], got {list(m[3])}")
            object.__setattr__(self, "cam_from_world", (*m[:3], (0.0, 0.0, 0.0, 1.0)))
        if not (self.depth_scale > 0 and math.isfinite(self.depth_scale)):
            raise SchemaError(f"depth_scale must be positive, got {self.depth_scale}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ViewRecord:
    """One input view, in scene order."""

    name: str
    image_path: str
    width: int
    height: int
    gt: ViewGT | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SchemaError(f"view name must be a non-empty string, got {self.name!r}")
        for dim in (self.width, self.height):
            if isinstance(dim, bool) or not isinstance(dim, int):
                raise SchemaError(f"view {self.name!r}: width/height must be ints, got {self.width!r}x{self.height!r}")
        if self.width <= 0 or self.height <= 0:
            raise SchemaError(f"view {self.name!r}: non-positive size {self.width}x{self.height}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneGT:
    """Scene-level ground truth: geometry for the F-score, and the evaluation protocol preset."""

    geometry_path: str | None = None
    geometry_kind: Literal["mesh", "points"] | None = None
    eval_preset: str | None = None
    """Name of the reconstruction-metric constants.

    One of ``7scenes``, ``eth3d``, ``scannetpp``, ``hiroom``, ``synthetic``."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneManifest:
    """A scene: id, root, ordered views, optional GT, provenance."""

    scene_id: str
    root: str
    views: tuple[ViewRecord, ...]
    gt: SceneGT | None = None
    dataset: str = "folder"
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict)
    schema_version: int = MANIFEST_SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.schema_version != MANIFEST_SCHEMA_VERSION:
            raise SchemaError(
                f"manifest schema_version {self.schema_version} != {MANIFEST_SCHEMA_VERSION}; re-run the ingest stage"
            )
        if sanitize_scene_id(self.scene_id) != self.scene_id:
            raise SchemaError(f"scene id {self.scene_id!r} is not sanitised; use sanitize_scene_id()")
        object.__setattr__(self, "views", tuple(self.views))
        names = [v.name for v in self.views]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise BadInputError(f"duplicate view names {dup}", scene=self.scene_id)

    @property
    def view_names(self) -> tuple[str, ...]:
        """View names in scene order (the keys used by match tables and view arrays)."""
        return tuple(v.name for v in self.views)

    @property
    def has_gt_poses(self) -> bool:
        return bool(self.views) and all(v.gt is not None and v.gt.cam_from_world is not None for v in self.views)

    def resolve(self, path: str) -> Path:
        """Absolute path of a manifest path (relative paths are under ``root``)."""
        p = Path(path)
        return p if p.is_absolute() else Path(self.root) / p

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, indent=1, ensure_ascii=False)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneManifest:
        try:
            version = data.get("schema_version")
            if version != MANIFEST_SCHEMA_VERSION:
                raise SchemaError(
                    f"manifest schema_version {version} != {MANIFEST_SCHEMA_VERSION}; re-run the ingest stage"
                )
            views = tuple(
                ViewRecord(**{**v, "gt": None if v.get("gt") is None else ViewGT(**v["gt"])}) for v in data["views"]
            )
            gt = None if data.get("gt") is None else SceneGT(**data["gt"])
            return cls(**{**data, "views": views, "gt": gt})
        except SelfGeomError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise SchemaError(f"malformed scene manifest: {exc!r}; re-run the ingest stage") from exc

    @classmethod
    def from_json(cls, text: str) -> SceneManifest:
        return cls.from_dict(json.loads(text))

    def save(self, path: str | Path) -> None:
        """Write atomically (temporary file, fsync, rename)."""
        from selfgeom.schemas.artifacts import atomic_write_bytes

        atomic_write_bytes(Path(path), self.to_json().encode("utf-8"))

    @classmethod
    def load(cls, path: str | Path) -> SceneManifest:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise BadInputError(f"cannot read manifest: {exc}", path=path) from exc
        try:
            manifest = cls.from_json(text)
        except json.JSONDecodeError as exc:
            raise SchemaError(f"manifest {path} is not valid JSON: {exc}; re-run the ingest stage") from exc
        except SchemaError as exc:
            raise SchemaError(f"manifest {path}: {exc}") from exc
        if not Path(manifest.root).is_absolute():
            # A relative root is relative to the manifest's folder, so scene folders can move.
            manifest = dataclasses.replace(manifest, root=str((Path(path).parent / manifest.root).resolve()))
        return manifest
