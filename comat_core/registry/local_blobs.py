"""Content-addressed blobs in a local directory: ``<root>/<sha256>``.

A blob is written to a hidden temporary file in the same directory, flushed and fsynced, renamed to its
hash, and then the directory is fsynced, so after a crash a blob is either complete under its name or absent
(a leftover ``.tmp-*`` file is swept later and is never read).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

from comat_core.errors import ArtifactError
from comat_core.registry.backend import BlobStore

_CHUNK = 1 << 20
_TMP_PREFIX = ".tmp-"


def sha256_file(path: Path) -> tuple[str, int]:
    """The sha256 (hex) and size of a file, read in chunks."""
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            digest.update(chunk)
            size += len(chunk)
    return digest.hexdigest(), size


def _is_key(name: str) -> bool:
    return len(name) == 64 and all(c in "0123456789abcdef" for c in name)


def fsync_dir(path: Path) -> None:
    """Make a rename or unlink in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class LocalBlobStore(BlobStore):
    """Blobs as files named by their sha256 under one directory."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        """Where the blob ``key`` lives."""
        if not _is_key(key):
            raise ArtifactError(f"not a blob key (64 lowercase hex digits): {key!r}")
        return self.root / key

    def _intact(self, key: str) -> bool:
        target = self.root / key
        return target.is_file() and sha256_file(target)[0] == key

    def _commit(self, tmp: Path, key: str) -> None:
        os.replace(tmp, self.root / key)
        fsync_dir(self.root)

    def put_file(self, path: Path, sha256: str | None = None) -> tuple[str, int]:
        """Copy a file in while hashing it; an intact blob already stored under the same hash is kept."""
        if sha256 is not None and _is_key(sha256) and self._intact(sha256):
            return sha256, path.stat().st_size
        fd, tmp_name = tempfile.mkstemp(prefix=_TMP_PREFIX, dir=self.root)
        tmp = Path(tmp_name)
        try:
            digest = hashlib.sha256()
            size = 0
            with os.fdopen(fd, "wb") as out, open(path, "rb") as src:
                while chunk := src.read(_CHUNK):
                    digest.update(chunk)
                    size += len(chunk)
                    out.write(chunk)
                out.flush()
                os.fsync(out.fileno())
            key = digest.hexdigest()
            if self._intact(key):
                tmp.unlink()
            else:
                self._commit(tmp, key)
            return key, size
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def put_bytes(self, data: bytes) -> str:
        """Store ``data``; an intact blob already stored under the same hash is kept."""
        key = hashlib.sha256(data).hexdigest()
        if self._intact(key):
            return key
        fd, tmp_name = tempfile.mkstemp(prefix=_TMP_PREFIX, dir=self.root)
        tmp = Path(tmp_name)
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(data)
                out.flush()
                os.fsync(out.fileno())
            self._commit(tmp, key)
            return key
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def read(self, key: str) -> bytes:
        """The stored bytes (not verified here: the registry checks the hash)."""
        try:
            return self.path(key).read_bytes()
        except FileNotFoundError:
            raise ArtifactError(f"blob {key} is missing from {self.root}") from None

    def exists(self, key: str) -> bool:
        """Whether the blob file exists."""
        return self.path(key).is_file()

    def delete(self, keys: Iterable[str]) -> None:
        """Unlink blobs, then fsync the directory once."""
        removed = False
        for key in keys:
            try:
                self.path(key).unlink()
                removed = True
            except FileNotFoundError:
                pass
        if removed:
            fsync_dir(self.root)

    def list_blobs(self) -> dict[str, float]:
        """Complete blobs and their modification times; temporary files are skipped."""
        out: dict[str, float] = {}
        for entry in os.scandir(self.root):
            if entry.is_file() and _is_key(entry.name):
                out[entry.name] = entry.stat().st_mtime
        return out

    def sweep_partial(self, older_than_s: float) -> list[str]:
        """Remove ``.tmp-*`` files left by interrupted writes and older than ``older_than_s`` seconds."""
        cutoff = time.time() - older_than_s
        removed = []
        for entry in os.scandir(self.root):
            if entry.name.startswith(_TMP_PREFIX) and entry.stat().st_mtime <= cutoff:
                Path(entry.path).unlink(missing_ok=True)
                removed.append(entry.name)
        return removed
