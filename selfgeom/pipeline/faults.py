"""Storage faults as typed errors: a read-only work directory, a full disk.

Stage code writes through many libraries (zarr, pyarrow, safetensors, pycolmap, plain ``open``),
each with its own way to say that a write failed. :func:`typed_storage_error` turns the ones that
mean "no space" or "not writable" into :class:`~selfgeom.errors.DiskFullError` and
:class:`~selfgeom.errors.WorkDirNotWritableError`, with the file and the fix, so that a run
records them (``run.json``, ``selfgeom status``) instead of a traceback, and does not retry them.
:func:`check_work_dir_writable` finds a read-only work directory before a batch starts.
"""

from __future__ import annotations

import errno
import os
import shutil
import uuid
from pathlib import Path

from selfgeom.errors import DiskFullError, SelfGeomError, WorkDirNotWritableError
from selfgeom.pipeline.layout import RunLayout

__all__ = ["check_work_dir_writable", "typed_storage_error"]

_FULL_ERRNO = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
_FULL_TEXT = ("no space left on device", "disk quota exceeded", "os error 28", "storagefull", "errno 28")
_READ_ONLY_TEXT = ("read-only file system", "os error 30", "errno 30")

FULL_FIX = (
    "free space on that disk (or use a --work-dir on a larger one) and rerun: published outputs are intact, "
    "the failed stage starts again (adapt resumes from its last checkpoint)"
)
READ_ONLY_FIX = (
    "make the work directory writable (`chmod -R u+w DIR`, or remount it read-write) or choose another "
    "--work-dir; `selfgeom status DIR` works on a read-only one"
)


def _free_mb(path: Path) -> str:
    for p in (path, *path.parents):
        try:
            return f"{shutil.disk_usage(p).free / 2**20:.0f} MB free"
        except OSError:
            continue
    return "free space unknown"


def _under(path: str | None, root: Path) -> bool:
    if not path:
        return False
    try:
        Path(os.path.abspath(path)).relative_to(root)
    except ValueError:
        return False
    return True


def typed_storage_error(
    exc: BaseException, layout: RunLayout, *, scene: str | None = None, where: Path | None = None
) -> SelfGeomError | None:
    """``exc`` as a :class:`DiskFullError` / :class:`WorkDirNotWritableError`, or None if it is neither.

    ``where`` (e.g. the stage directory) names the location when the exception has no file name
    (safetensors' and pyarrow's errors do not carry one).
    """
    if isinstance(exc, SelfGeomError):
        return None
    text = str(exc).lower()
    code = exc.errno if isinstance(exc, OSError) else None
    filename = getattr(exc, "filename", None) if isinstance(exc, OSError) else None
    path = str(filename) if filename else (str(where) if where is not None else None)
    if code in _FULL_ERRNO or any(t in text for t in _FULL_TEXT):
        at = Path(path) if path else layout.root
        return DiskFullError(
            f"the disk is full: writing failed with {type(exc).__name__}: {exc} ({_free_mb(at)})",
            scene=scene, path=path, fix=FULL_FIX,
        )  # fmt: skip
    read_only = code == errno.EROFS or any(t in text for t in _READ_ONLY_TEXT)
    denied = isinstance(exc, PermissionError) and _under(filename, layout.root)
    if read_only or denied:
        return WorkDirNotWritableError(
            f"the work directory {layout.root} cannot be written ({type(exc).__name__}: {exc})",
            scene=scene, path=path, fix=READ_ONLY_FIX,
        )  # fmt: skip
    return None


def check_work_dir_writable(layout: RunLayout) -> None:
    """Create the run root if needed and write (then remove) a probe file in it; typed error if that fails."""
    probe = layout.root / f".write-probe-{uuid.uuid4().hex[:12]}"
    try:
        layout.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        try:
            os.write(fd, b"selfgeom")
        finally:
            os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        typed = typed_storage_error(exc, layout, where=layout.root)
        if isinstance(exc, PermissionError) and typed is None:
            typed = WorkDirNotWritableError(
                f"the work directory {layout.root} cannot be written ({exc})", path=layout.root, fix=READ_ONLY_FIX
            )
        if typed is None:
            raise
        raise typed from exc
