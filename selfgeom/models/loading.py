"""Strict checkpoint reading and loading: every key accounted for, or a clear error.

The hub mixins of VGGT, π3 and DA3 load with ``strict=False``, so a renamed key silently stays
random. Here a state dict must match the module exactly, except for keys an adapter declares
by name (DA3's six shared ``output_conv2_aux`` LayerNorm aliases) or by pattern (heads an
adapter does not build, e.g. VGGT's point and track heads); those are logged.

Formats: a ``.safetensors`` file; a directory holding ``model.safetensors`` (or a sharded
``model.safetensors.index.json``) and optionally ``config.json`` (DA3's layout); or a
``.pt``/``.pth``/``.bin`` file read with ``torch.load(weights_only=True)`` unless the caller
requires safetensors. The format is sniffed from the file's first bytes, not its suffix.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import pickle
import re
import struct
from collections.abc import Callable, Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from selfgeom.errors import BadInputError, ConfigError

__all__ = [
    "Checkpoint",
    "LoadReport",
    "build_network",
    "check_weights_choice",
    "file_sha256",
    "load_state_dict_strict",
    "meta_device_init",
    "read_checkpoint",
    "sniff_format",
]

logger = logging.getLogger(__name__)

SAFETENSORS_FILE = "model.safetensors"
SAFETENSORS_INDEX = "model.safetensors.index.json"
CONFIG_FILE = "config.json"
_PICKLE_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")
_LIST_LIMIT = 8
_TO_SAFETENSORS = (
    'convert it once with: python -c "import sys, torch, safetensors.torch as st; '
    'st.save_file(torch.load(sys.argv[1], weights_only=True), sys.argv[2])" IN.pth OUT.safetensors'
)


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """A state dict read from ``path``; ``config`` is the directory's ``config.json`` if any."""

    state_dict: dict[str, torch.Tensor]
    path: Path
    format: str  # "safetensors" or "torch"
    config: dict[str, Any] | None = None


@dataclasses.dataclass(frozen=True)
class LoadReport:
    """What a strict load did: tensors copied, and the declared exceptions that applied."""

    loaded: int
    allowed_missing: tuple[str, ...]
    ignored_unexpected: tuple[str, ...]


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks (weights files can be GBs)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sniff_format(path: Path) -> str:
    """``"safetensors"``, ``"torch-zip"`` (torch.save since 1.6), ``"pickle"`` or ``"unknown"``."""
    with path.open("rb") as fh:
        head = fh.read(9)
    # safetensors first: its 8-byte little-endian header length may itself start with 0x80
    if len(head) == 9 and head[8:9] == b"{" and struct.unpack("<Q", head[:8])[0] > 1:
        return "safetensors"
    if head[:4] == b"PK\x03\x04":
        return "torch-zip"
    if head[:1] == b"\x80":
        return "pickle"
    return "unknown"


def _read_safetensors(path: Path, device: str = "cpu") -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    kind = sniff_format(path)
    if kind != "safetensors":
        what = "a torch pickle/zip checkpoint" if kind in ("pickle", "torch-zip") else "not a safetensors file"
        raise BadInputError(f"expected safetensors but the file is {what}", path=path, fix=_TO_SAFETENSORS)
    try:
        return load_file(str(path), device=device)
    except (SafetensorError, OSError, ValueError) as exc:
        raise BadInputError(f"cannot read safetensors file: {exc}", path=path, fix="re-download the weights") from exc


def _read_torch(path: Path, device: str = "cpu") -> dict[str, torch.Tensor]:
    try:
        obj = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise BadInputError(
            "torch.load(weights_only=True) refused the checkpoint: it stores Python objects, not just tensors",
            path=path,
            fix=_TO_SAFETENSORS + " (from a trusted source only)",
        ) from exc
    except (RuntimeError, OSError, EOFError) as exc:
        raise BadInputError(f"cannot read torch checkpoint: {exc}", path=path, fix="re-download the weights") from exc
    if isinstance(obj, Mapping) and len(obj) == 1:
        ((key, inner),) = obj.items()
        if key in ("state_dict", "model") and isinstance(inner, Mapping):
            logger.info("checkpoint %s: using the state dict nested under %r", path, key)
            obj = inner
    if not isinstance(obj, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise BadInputError(
            "checkpoint is not a flat mapping of parameter names to tensors",
            path=path,
            fix="save model.state_dict() itself, preferably as safetensors",
        )
    return dict(obj)


def _read_dir(
    path: Path, require_safetensors: bool, device: str
) -> tuple[dict[str, torch.Tensor], str, dict[str, Any] | None]:
    config = None
    if (path / CONFIG_FILE).is_file():
        try:
            config = json.loads((path / CONFIG_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise BadInputError(f"unreadable {CONFIG_FILE}: {exc}", path=path / CONFIG_FILE) from exc
        if not isinstance(config, dict):
            raise BadInputError(f"{CONFIG_FILE} must hold a JSON object", path=path / CONFIG_FILE)
    if (path / SAFETENSORS_FILE).is_file():
        return _read_safetensors(path / SAFETENSORS_FILE, device), "safetensors", config
    if (path / SAFETENSORS_INDEX).is_file():
        try:
            weight_map = json.loads((path / SAFETENSORS_INDEX).read_text(encoding="utf-8"))["weight_map"]
            shards = sorted(set(weight_map.values()))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise BadInputError(f"unreadable shard index: {exc}", path=path / SAFETENSORS_INDEX) from exc
        state: dict[str, torch.Tensor] = {}
        for shard in shards:
            part = _read_safetensors(path / shard, device)
            if set(part) != {k for k, v in weight_map.items() if v == shard}:
                raise BadInputError("shard keys disagree with the index", path=path / shard)
            state.update(part)
        return state, "safetensors", config
    others = sorted(p.name for p in path.iterdir() if p.suffix in _PICKLE_SUFFIXES)
    hint = f"; found pickle checkpoints {others}: " + _TO_SAFETENSORS if others else ""
    if others and not require_safetensors and len(others) == 1:
        return _read_torch(path / others[0], device), "torch", config
    raise BadInputError(f"weights directory has no {SAFETENSORS_FILE}{hint}", path=path)


def read_checkpoint(
    path: str | Path, *, require_safetensors: bool = False, device: str | torch.device = "cpu"
) -> Checkpoint:
    """Read a state dict from a safetensors file, a weights directory or a torch checkpoint.

    ``require_safetensors`` refuses pickle-based files (even under a ``.safetensors`` name);
    ``device``: where the tensors are read to (safetensors reads a CUDA device's straight there).
    """
    device = str(device)
    p = Path(path).expanduser()
    if not p.exists():
        raise BadInputError("weights path does not exist", path=p, fix="pass a local file or directory")
    if p.is_dir():
        state, fmt, config = _read_dir(p, require_safetensors, device)
        return Checkpoint(state_dict=state, path=p, format=fmt, config=config)
    kind = sniff_format(p)
    if kind == "safetensors" or p.suffix == ".safetensors":
        return Checkpoint(state_dict=_read_safetensors(p, device), path=p, format="safetensors")
    if require_safetensors:
        what = "a pickle-based torch checkpoint" if kind in ("pickle", "torch-zip") else "not a safetensors file"
        raise BadInputError(f"safetensors weights are required but the file is {what}", path=p, fix=_TO_SAFETENSORS)
    return Checkpoint(state_dict=_read_torch(p, device), path=p, format="torch")


def _listing(names: Collection[str]) -> str:
    shown = sorted(names)[:_LIST_LIMIT]
    more = len(names) - len(shown)
    return ", ".join(shown) + (f", … ({more} more)" if more > 0 else "")


def load_state_dict_strict(
    module: nn.Module,
    state_dict: Mapping[str, torch.Tensor],
    *,
    model_name: str,
    source: str | Path,
    strip_prefix: str | None = None,
    allowed_missing: Collection[str] = (),
    ignore_unexpected: str | None = None,
    assign: bool = False,
) -> LoadReport:
    """Copy ``state_dict`` into ``module``; every expected key must be present with its shape.

    Args:
        strip_prefix: removed from every key that starts with it (DA3's ``model.``).
        allowed_missing: keys that may be absent (declared aliases of stored tensors).
        ignore_unexpected: anchored regex of extra keys to drop (heads the adapter does not build).
        assign: the given tensors become the module's parameters and buffers (cast to each
            one's dtype, no copy otherwise): loads a network built on the meta device. Declared
            aliases (``allowed_missing``) must then be tied to a loaded tensor.

    Raises:
        ConfigError: the module already carries LoRA layers, or sits on the meta device without
            ``assign``.
        BadInputError: missing, unexpected or mis-shaped keys, listed (truncated).
    """
    if any(".base_layer." in k or "lora_" in k for k, _ in module.named_parameters()):
        raise ConfigError(
            f"{model_name}: load the base weights before injecting LoRA (injection renames the QKV weights)"
        )
    expected = module.state_dict()
    if not assign and any(t.is_meta for t in expected.values()):
        raise ConfigError(f"{model_name}: cannot load weights into a meta-device model (built for counting only)")
    given: dict[str, torch.Tensor] = {}
    for k, v in state_dict.items():
        given[k[len(strip_prefix) :] if strip_prefix and k.startswith(strip_prefix) else k] = v
    rx = re.compile(ignore_unexpected) if ignore_unexpected else None
    ignored = sorted(k for k in given if k not in expected and rx is not None and rx.fullmatch(k))
    for k in ignored:
        del given[k]
    missing = set(expected) - set(given) - set(allowed_missing)
    unexpected = set(given) - set(expected)
    mismatched = {
        k: (tuple(given[k].shape), tuple(expected[k].shape))
        for k in set(given) & set(expected)
        if tuple(given[k].shape) != tuple(expected[k].shape)
    }
    if missing or unexpected or mismatched:
        matched = len(set(given) & set(expected)) - len(mismatched)
        parts = [f"weights do not fit {model_name}: {matched} of {len(expected)} expected tensors match"]
        if missing:
            parts.append(f"missing {len(missing)}: {_listing(missing)}")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)}: {_listing(unexpected)}")
        if mismatched:
            shown = sorted(mismatched)[:_LIST_LIMIT]
            parts.append(
                f"wrong shape {len(mismatched)}: "
                + ", ".join(f"{k} {mismatched[k][0]} vs {mismatched[k][1]}" for k in shown)
            )
        another = mismatched or matched < 0.5 * len(expected)
        fix = (
            f"these look like weights for another model; pass the checkpoint of {model_name}"
            if another
            else f"pass an unmodified checkpoint of {model_name}"
        )
        raise BadInputError("; ".join(parts), path=source, fix=fix)
    if assign:
        given = {k: v if v.dtype == expected[k].dtype else v.to(expected[k].dtype) for k, v in given.items()}
    result = module.load_state_dict(given, strict=False, assign=assign)
    if result.unexpected_keys or set(result.missing_keys) - set(allowed_missing):
        raise BadInputError(f"load_state_dict disagreed with the key check: {result}", path=source)
    still_meta = [k for k, t in module.state_dict().items() if t.is_meta]
    if still_meta:
        raise BadInputError(
            f"weights do not fill {model_name}: {len(still_meta)} tensors stay unloaded: {_listing(still_meta)}",
            path=source, fix=f"pass a complete checkpoint of {model_name}",
        )
    absent = tuple(sorted(set(allowed_missing) & set(result.missing_keys)))
    if ignored:
        logger.info("%s: ignored %d tensors of modules not built (%s)", model_name, len(ignored), _listing(ignored))
    logger.info("%s: loaded %d tensors strictly from %s", model_name, len(given), source)
    return LoadReport(loaded=len(given), allowed_missing=absent, ignored_unexpected=tuple(ignored))


@contextlib.contextmanager
def meta_device_init() -> Iterator[None]:
    """Build modules with parameters on the meta device (no memory, no init cost).

    Buffers and set-up arithmetic stay on the CPU: DA3's constructor calls ``.item()``, which a
    plain ``torch.device("meta")`` context cannot run.
    """
    from accelerate import init_empty_weights

    with init_empty_weights(include_buffers=False):
        yield


def check_weights_choice(
    model_name: str, *, weights: str | Path | None, random_init: bool, device: torch.device, where: str
) -> None:
    """Exactly one of ``weights`` / ``random_init`` (a meta-device model takes neither weights).

    ``where`` tells the user what to download, e.g. ``"a local copy of facebook/VGGT-1B"``.
    """
    if device.type == "meta":
        if weights is not None:
            raise ConfigError(f"{model_name}: a meta-device model holds no weights; omit weights")
        return
    if weights is None and not random_init:
        raise ConfigError(f"{model_name} needs weights=PATH ({where}) or random_init=True")
    if weights is not None and random_init:
        raise ConfigError(f"{model_name}: pass either weights or random_init=True, not both")


def build_network(build: Callable[[], nn.Module], *, device: torch.device, seed: int) -> nn.Module:
    """``build()`` on the meta device, or randomly initialised from ``seed`` without touching the
    global RNG state."""
    if device.type == "meta":
        with meta_device_init():
            return build()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()
