"""Content digests of input files: computed once per (path, size, mtime, inode), shared across processes."""

from __future__ import annotations

import hashlib
import os

from selfgeom.pipeline import digests


def test_digest_is_the_sha256_and_the_cache_skips_unchanged_files(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SELFGEOM_CACHE_DIR", str(tmp_path / "cache"))
    f = tmp_path / "img.png"
    f.write_bytes(b"pixels" * 1000)
    assert digests.file_sha256(f) == (6000, hashlib.sha256(b"pixels" * 1000).hexdigest())
    assert digests.cache_path().is_file()
    reads = []
    real_open = open
    monkeypatch.setattr("builtins.open", lambda p, *a, **k: reads.append(p) or real_open(p, *a, **k))
    monkeypatch.setattr(digests, "_memory", {})  # a new process: only the SQLite cache is left
    assert digests.file_sha256(f)[1] == hashlib.sha256(b"pixels" * 1000).hexdigest() and reads == []
    f.write_bytes(b"pixelz" * 1000)  # same size, new content and mtime: read again
    os.utime(f, ns=(5, 5))
    assert digests.file_sha256(f)[1] == hashlib.sha256(b"pixelz" * 1000).hexdigest() and reads == [str(f)]


def test_an_unwritable_cache_keeps_digests_in_memory(tmp_path, monkeypatch) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    monkeypatch.setenv("SELFGEOM_CACHE_DIR", str(blocker / "cache"))  # cannot be created
    f = tmp_path / "a.bin"
    f.write_bytes(b"abc")
    assert digests.file_sha256(f) == (3, hashlib.sha256(b"abc").hexdigest())
