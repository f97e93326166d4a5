"""Content digests (sha256) of input files, cached by ``(path, size, mtime_ns, inode)``.

Stage keys cover what raw input files *contain*, so a file copied back unchanged (new mtime,
same bytes) keeps every key. The stat tuple is only the fast path: a file whose stat matches a
cached entry is not read again. The cache is an SQLite file in ``$SELFGEOM_CACHE_DIR`` (default
``$XDG_CACHE_HOME/selfgeom``, else ``~/.cache/selfgeom``), shared by processes; when it cannot be
opened (read-only home, say) digests are kept for the process only.
"""

from __future__ import annotations

import hashlib
import logging
import os
import sqlite3
import threading
from pathlib import Path

__all__ = ["cache_path", "file_sha256"]

logger = logging.getLogger(__name__)

_CHUNK = 1 << 20
_memory: dict[tuple[str, int, int, int], str] = {}
_lock = threading.Lock()
_db: dict[str, sqlite3.Connection | None] = {}


def cache_path() -> Path:
    """Where the persistent digest cache lives (see the module docstring)."""
    env = os.environ.get("SELFGEOM_CACHE_DIR")
    if env:
        return Path(env) / "file_digests.sqlite"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "selfgeom" / "file_digests.sqlite"


def _connection() -> sqlite3.Connection | None:
    path = str(cache_path())
    if path not in _db:
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            con = sqlite3.connect(path, timeout=10.0, check_same_thread=False, isolation_level=None)
            con.execute(
                "CREATE TABLE IF NOT EXISTS digests (path TEXT, size INTEGER, mtime_ns INTEGER, inode INTEGER,"
                " sha256 TEXT, PRIMARY KEY (path, size, mtime_ns, inode))"
            )
        except (OSError, sqlite3.Error) as exc:
            logger.debug("file digest cache %s unavailable (%s); digests kept in memory", path, exc)
            con = None
        _db[path] = con
    return _db[path]


def _lookup(key: tuple[str, int, int, int]) -> str | None:
    if key in _memory:
        return _memory[key]
    con = _connection()
    if con is None:
        return None
    try:
        row = con.execute(
            "SELECT sha256 FROM digests WHERE path=? AND size=? AND mtime_ns=? AND inode=?", key
        ).fetchone()
    except sqlite3.Error as exc:
        logger.debug("file digest cache lookup failed (%s)", exc)
        return None
    return None if row is None else str(row[0])


def _store(key: tuple[str, int, int, int], digest: str) -> None:
    _memory[key] = digest
    con = _connection()
    if con is None:
        return
    try:
        con.execute("DELETE FROM digests WHERE path=?", key[:1])
        con.execute("INSERT OR REPLACE INTO digests VALUES (?, ?, ?, ?, ?)", (*key, digest))
    except sqlite3.Error as exc:  # a read-only or locked cache only costs a re-read next time
        logger.debug("file digest cache write failed (%s)", exc)


def file_sha256(path: str | Path) -> tuple[int, str]:
    """``(size, sha256 hex)`` of the file at ``path`` (read only when its stat is not cached)."""
    p = os.path.abspath(os.fspath(path))
    st = os.stat(p)
    key = (p, st.st_size, st.st_mtime_ns, st.st_ino)
    with _lock:
        cached = _lookup(key)
    if cached is not None:
        return st.st_size, cached
    h = hashlib.sha256()
    with open(p, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    digest = h.hexdigest()
    with _lock:
        _store(key, digest)
    return st.st_size, digest
