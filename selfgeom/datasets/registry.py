"""Loaders by name, and the ingest config.

Kinds: ``folder``, ``colmap``, ``strecha``, ``middlebury`` (a root that is one scene, or a
directory of such scenes), ``7scenes``, ``eth3d``, ``scannetpp``, ``hiroom`` (a DA3 dataset root;
``scene`` is required) and ``synthetic`` (a directory with a ``manifest.json`` written by the
synthetic generator, or a directory of those). ``7scenes`` also takes sequences as users download
them (a folder of ``frame-XXXXXX.{color.png|jpg, pose.txt, depth.png}``, a scene folder of such
``seq-XX`` folders, or a folder of scene folders; scene names are the sequence folders' paths
below the root, e.g. ``chess/seq-01``).

:func:`detect_kind` finds the kind of a directory: the DA3 roots by their marker folders and files
(without the loaders' logging of missing protocol scenes), then the first of :data:`DETECT_ORDER`
that finds a scene.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal, get_args

from selfgeom.datasets._scene import ImageCheck
from selfgeom.datasets.colmap import find_model_dir, load_colmap
from selfgeom.datasets.da3 import DA3_DEFAULT_ROOTS, eth3d, hiroom, scannetpp, sevenscenes
from selfgeom.datasets.folder import is_folder_scene, load_folder
from selfgeom.datasets.images import image_size, natural_sort_key, validate_image
from selfgeom.datasets.middlebury import load_middlebury
from selfgeom.datasets.sampling import DA3_MAX_FRAMES, DA3_SEED, subsample_manifest
from selfgeom.datasets.strecha import is_strecha_scene, load_strecha
from selfgeom.errors import BadInputError, ConfigError
from selfgeom.schemas.config import StageConfig
from selfgeom.schemas.manifest import SceneManifest

__all__ = [
    "DA3_KINDS",
    "DETECT_ORDER",
    "LOADER_KINDS",
    "MANIFEST_FILE",
    "DatasetConfig",
    "LoaderKind",
    "detect_kind",
    "list_scenes",
    "load_from_config",
    "load_scene",
    "load_synthetic",
    "scene_names",
]

logger = logging.getLogger(__name__)

LoaderKind = Literal[
    "folder", "colmap", "strecha", "middlebury", "7scenes", "eth3d", "scannetpp", "hiroom", "synthetic"
]
LOADER_KINDS: tuple[str, ...] = get_args(LoaderKind)
DA3_KINDS = ("7scenes", "eth3d", "scannetpp", "hiroom")
MANIFEST_FILE = "manifest.json"

# Extra keyword options each loader accepts on top of max_frames / seed / check_images.
_OPTIONS: dict[str, tuple[str, ...]] = {
    "folder": ("scene_id",),
    "colmap": ("scene_id", "model_dir", "images_dir"),
    "strecha": ("scene_id",),
    "middlebury": ("scene_id", "par_file"),
    "synthetic": (),
    **{k: () for k in DA3_KINDS},
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class DatasetConfig(StageConfig):
    """Which scenes to ingest and how."""

    kind: LoaderKind
    """Loader name."""
    root: str
    """Dataset root (DA3 kinds) or a scene / directory of scenes (other kinds)."""
    scenes: tuple[str, ...] = ()
    """Scenes to load; empty = every scene :func:`list_scenes` finds."""
    max_frames: int | None = DA3_MAX_FRAMES
    """DA3 frame sampling cap (``random.seed(42)`` recipe); ``None`` keeps all frames."""
    seed: int = DA3_SEED
    """Seed of the frame sampling."""
    check_images: Literal["decode", "header"] = "decode"
    """``decode`` every selected image (catches truncation) or read only headers."""
    model_dir: str | None = None
    """``colmap`` only: model directory relative to each scene (default ``sparse/0``, ``sparse``, ``.``)."""
    images_dir: str | None = None
    """``colmap`` only: image directory relative to each scene (default ``images``)."""

    PRESETS: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        name: {"kind": name, "root": root} for name, root in DA3_DEFAULT_ROOTS.items()
    }

    def validate(self) -> None:
        if not self.root:
            raise ConfigError("DatasetConfig.root must not be empty")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"DatasetConfig.max_frames must be >= 1 or null, got {self.max_frames}")
        if self.kind != "colmap" and (self.model_dir is not None or self.images_dir is not None):
            raise ConfigError("DatasetConfig.model_dir / images_dir only apply to kind 'colmap'")


def _check_kind(kind: str) -> None:
    if kind not in LOADER_KINDS:
        raise ConfigError(f"unknown dataset kind {kind!r}; choose from {list(LOADER_KINDS)}")


def _is_synthetic_scene(p: Path) -> bool:
    return (p / MANIFEST_FILE).is_file()


def _is_middlebury_scene(p: Path) -> bool:
    return p.is_dir() and any(p.glob("*_par.txt"))


def _is_colmap_scene(p: Path) -> bool:
    return p.is_dir() and find_model_dir(p) is not None


_IS_SCENE: dict[str, Callable[[Path], bool]] = {
    "folder": is_folder_scene,
    "colmap": _is_colmap_scene,
    "strecha": is_strecha_scene,
    "middlebury": _is_middlebury_scene,
    "synthetic": _is_synthetic_scene,
}


def _sevenscenes_sequences(root: Path) -> list[str]:
    """Download-layout sequences at ``root``, one or two folder levels below it (relative POSIX paths)."""
    if sevenscenes.is_sequence_folder(root):
        return [root.name]
    found = []
    subdirs = [d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")]
    for d in sorted(subdirs, key=lambda d: natural_sort_key(d.name)):
        if sevenscenes.is_sequence_folder(d):
            found.append(d.name)
            continue
        children = sorted((e for e in d.iterdir() if e.is_dir()), key=lambda e: natural_sort_key(e.name))
        found += [f"{d.name}/{e.name}" for e in children if sevenscenes.is_sequence_folder(e)]
    return found


DETECT_ORDER: tuple[str, ...] = (
    "synthetic", "colmap", "strecha", "middlebury", "7scenes", "eth3d", "scannetpp", "hiroom", "folder",
)  # fmt: skip
"""Loader kinds tried, in this order, when a dataset directory's kind is not given."""


def _has_da3_marker(kind: str, root: Path) -> bool:
    """Whether ``root`` looks like a DA3 root of ``kind`` (checked before its loader lists scenes, and logs)."""
    if kind == "eth3d":
        return any((root / s / eth3d.CALIB_DIR).is_dir() for s in eth3d.SCENES)
    if kind == "scannetpp":
        return any((root / s / scannetpp.MODEL_SUBDIR).is_dir() for s in scannetpp.SCENES)
    if kind == "hiroom":
        return (root / hiroom.SCENE_LIST).is_file()
    return True


def detect_kind(path: str | Path) -> tuple[str, Path, tuple[str, ...]] | None:
    """``(kind, root, scenes)`` of a dataset directory, or None when no loader finds a scene.

    ``root`` is ``path`` except for one ETH3D or ScanNet++ scene directory (its dataset root is the
    parent, ``scenes`` names it); ``scenes`` is empty for "every scene".
    """
    p = Path(path)
    if not p.is_dir():
        return None
    for kind, module in (("eth3d", eth3d), ("scannetpp", scannetpp)):
        if p.name in module.SCENES and _has_da3_marker(kind, p.parent):
            return kind, p.parent, (p.name,)
    for kind in DETECT_ORDER:
        if _has_da3_marker(kind, p) and list_scenes(kind, p):
            return kind, p, ()
    return None


def list_scenes(kind: str, root: str | Path) -> list[str]:
    """Scene names under ``root`` for ``kind``.

    DA3 kinds: the protocol's scene list (those present on disk; HiRoom: its scene-list file);
    ``7scenes`` outside the DA3 layout: the download-layout sequences (see the module docstring).
    Other kinds: ``[root.name]`` when ``root`` itself is a scene, else its sub-directories that
    are scenes, in natural order.
    """
    _check_kind(kind)
    r = Path(root)
    if kind == "7scenes" and r.is_dir() and not sevenscenes.is_da3_root(r):
        return _sevenscenes_sequences(r)
    if kind in DA3_KINDS:
        module = {"7scenes": sevenscenes, "eth3d": eth3d, "scannetpp": scannetpp, "hiroom": hiroom}[kind]
        return module.list_scenes(r)
    if not r.is_dir():
        raise BadInputError("dataset root does not exist", path=r, fix="set DatasetConfig.root")
    is_scene = _IS_SCENE[kind]
    if is_scene(r):
        return [r.name]
    subdirs = [d for d in r.iterdir() if d.is_dir() and not d.name.startswith(".") and is_scene(d)]
    return [d.name for d in sorted(subdirs, key=lambda d: natural_sort_key(d.name))]


def _scene_dir(kind: str, root: Path, scene: str | None) -> Path:
    if scene is None:
        return root
    if (root / scene).is_dir():
        return root / scene
    if scene == root.name and _IS_SCENE[kind](root):
        return root
    raise BadInputError(f"no {kind} scene {scene!r}", scene=scene, path=root / scene, fix="check the scene name")


def load_synthetic(
    path: str | Path,
    *,
    max_frames: int | None = DA3_MAX_FRAMES,
    seed: int = DA3_SEED,
    check_images: ImageCheck = "decode",
) -> SceneManifest:
    """A manifest written by the synthetic generator (``path`` = its directory or the file).

    A relative manifest root is taken relative to the manifest's directory. Views are sampled
    like every other loader, and the selected images are checked against the declared sizes.
    """
    p = Path(path)
    file = p / MANIFEST_FILE if p.is_dir() else p
    manifest = SceneManifest.load(file)
    if not Path(manifest.root).is_absolute():
        manifest = dataclasses.replace(manifest, root=str((file.parent / manifest.root).resolve()))
    if len(manifest.views) < 2:
        raise BadInputError(
            f"scene has {len(manifest.views)} view(s); at least 2 are needed",
            scene=manifest.scene_id,
            path=file,
            fix="regenerate the scene with more views",
        )
    manifest = subsample_manifest(manifest, max_frames, seed)
    probe = validate_image if check_images == "decode" else image_size
    for v in manifest.views:
        probe(manifest.resolve(v.image_path), scene=manifest.scene_id, expected_size=(v.width, v.height))
    return manifest


def load_scene(
    kind: str,
    root: str | Path,
    *,
    scene: str | None = None,
    max_frames: int | None = DA3_MAX_FRAMES,
    seed: int = DA3_SEED,
    check_images: ImageCheck = "decode",
    **options: Any,
) -> SceneManifest:
    """Load one scene with the loader ``kind``.

    Args:
        kind: one of :data:`LOADER_KINDS`.
        root: DA3 dataset root, or a scene directory / directory of scenes.
        scene: scene name (required for DA3 kinds; for the others a sub-directory of ``root``,
            default ``root`` itself).
        max_frames, seed: DA3 frame sampling.
        check_images: ``decode`` or ``header``.
        options: loader-specific (colmap: ``model_dir``, ``images_dir``; middlebury:
            ``par_file``; folder/colmap/strecha/middlebury: ``scene_id``).
    """
    _check_kind(kind)
    unknown = sorted(set(options) - set(_OPTIONS[kind]))
    if unknown:
        raise ConfigError(f"loader {kind!r} does not take options {unknown}; valid: {list(_OPTIONS[kind])}")
    common: dict[str, Any] = {"max_frames": max_frames, "seed": seed, "check_images": check_images}
    r = Path(root)
    if kind == "7scenes" and not sevenscenes.is_da3_root(r):
        folder = r if scene in (None, r.name) and sevenscenes.is_sequence_folder(r) else r / (scene or "")
        if not sevenscenes.is_sequence_folder(folder):
            raise BadInputError(
                "no 7Scenes DA3 root (7Scenes/) and no sequence of frame-XXXXXX.color.png|jpg + .pose.txt files",
                scene=scene,
                path=folder,
                fix=f"point at a 7Scenes root or a sequence folder; sequences here: {list_scenes(kind, r)[:5]}",
            )
        return sevenscenes.load_sevenscenes_sequence(folder, **common)
    if kind in DA3_KINDS:
        if not scene:
            raise ConfigError(f"loader {kind!r} needs a scene; available: {list_scenes(kind, r)}")
        fn = {
            "7scenes": sevenscenes.load_sevenscenes,
            "eth3d": eth3d.load_eth3d,
            "scannetpp": scannetpp.load_scannetpp,
            "hiroom": hiroom.load_hiroom,
        }[kind]
        return fn(r, scene, **common)
    sdir = _scene_dir(kind, r, scene)
    generic: dict[str, Callable[..., SceneManifest]] = {
        "folder": load_folder,
        "colmap": load_colmap,
        "strecha": load_strecha,
        "middlebury": load_middlebury,
        "synthetic": load_synthetic,
    }
    return generic[kind](sdir, **common, **options)


def scene_names(cfg: DatasetConfig) -> list[str]:
    """``cfg.scenes`` or, when empty, every scene :func:`list_scenes` finds."""
    return list(cfg.scenes) if cfg.scenes else list_scenes(cfg.kind, cfg.root)


def load_from_config(cfg: DatasetConfig, scene: str) -> SceneManifest:
    """:func:`load_scene` with the settings of ``cfg``."""
    options = {k: v for k, v in (("model_dir", cfg.model_dir), ("images_dir", cfg.images_dir)) if v is not None}
    return load_scene(
        cfg.kind,
        cfg.root,
        scene=scene,
        max_frames=cfg.max_frames,
        seed=cfg.seed,
        check_images=cfg.check_images,
        **options,
    )
