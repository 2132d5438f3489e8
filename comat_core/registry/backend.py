"""The two storage interfaces behind a registry, and the records they exchange.

A registry is an *index* (names, version numbers, aliases, tags, metrics: small rows that need transactions)
plus a *blob store* (immutable, content-addressed bytes: weights and manifests). The local implementation is
SQLite plus a directory; a team that outgrows one machine can implement :class:`IndexStore` on a shared
database and :class:`BlobStore` on an object store without touching :class:`~comat_core.registry.Registry`.

Contract shared by every implementation:

- version numbers are assigned by the index, per name, 1, 2, 3, ... with no gaps between published
  versions, even under concurrent publishers; a deleted version's number is never reused;
- a version row is recorded only after its blobs are durable, and in one transaction with its aliases;
- a blob's key is the lowercase hex sha256 of its bytes; a partly written blob is never visible under its key.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ModelVersion:
    """One immutable published version of a model, with its mutable annotations as of reading."""

    name: str
    version: int
    weights_sha256: str
    manifest_sha256: str
    weights_size: int
    """Size of the safetensors file in bytes."""
    created_at: float
    """Publish time, seconds since the Unix epoch (UTC)."""
    aliases: tuple[str, ...] = ()
    tags: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def ref(self) -> str:
        """The exact reference ``name:version``."""
        return f"{self.name}:{self.version}"

    @property
    def content_key(self) -> str:
        """Identifies the content (weights and manifest) independently of name and version."""
        return f"{self.weights_sha256}.{self.manifest_sha256}"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict of every field."""
        return {
            "name": self.name,
            "version": self.version,
            "weights_sha256": self.weights_sha256,
            "manifest_sha256": self.manifest_sha256,
            "weights_size": self.weights_size,
            "created_at": self.created_at,
            "aliases": list(self.aliases),
            "tags": dict(self.tags),
            "metrics": dict(self.metrics),
        }


@dataclass(frozen=True)
class ModelSummary:
    """One model name with its version count, newest version and aliases."""

    name: str
    n_versions: int
    latest_version: int | None
    aliases: dict[str, int]
    updated_at: float


@dataclass(frozen=True)
class NewVersion:
    """What a publisher asks the index to record."""

    name: str
    weights_sha256: str
    manifest_sha256: str
    weights_size: int
    created_at: float
    aliases: tuple[str, ...] = ()
    tags: Mapping[str, str] = field(default_factory=dict)
    metrics: Mapping[str, float] = field(default_factory=dict)


class IndexStore(abc.ABC):
    """Names, versions, aliases, tags and metrics. Every method is one transaction."""

    @abc.abstractmethod
    def record_version(self, new: NewVersion, blobs_present: Callable[[], bool]) -> tuple[ModelVersion, bool]:
        """Record ``new`` under the next version number, or find the version holding identical content.

        ``blobs_present`` is called while the write lock is held, so a concurrent garbage collection cannot
        remove a blob between the check and the commit; if it returns False nothing is recorded and
        ``BlobsMissing`` is raised so the caller can write the blobs again. Returns ``(version, created)``;
        on an identical re-publish ``created`` is False and the requested aliases, tags and metrics are
        applied to the existing version.
        """

    @abc.abstractmethod
    def get_version(self, name: str, version: int) -> ModelVersion | None:
        """The version, or None."""

    @abc.abstractmethod
    def alias_target(self, name: str, alias: str) -> int | None:
        """The version an alias points to, or None."""

    @abc.abstractmethod
    def latest_version(self, name: str) -> int | None:
        """The highest live version number of ``name``, or None when it has none."""

    @abc.abstractmethod
    def list_models(self) -> list[ModelSummary]:
        """Every model name that has at least one live version, sorted by name."""

    @abc.abstractmethod
    def list_versions(self, name: str | None = None) -> list[ModelVersion]:
        """Versions of ``name`` (of every model when None), ordered by name then version."""

    @abc.abstractmethod
    def set_alias(self, name: str, alias: str, version: int) -> int | None:
        """Point ``alias`` at ``version`` (which must exist); return the previous target, if any."""

    @abc.abstractmethod
    def remove_alias(self, name: str, alias: str) -> int:
        """Remove an alias and return the version it pointed to."""

    @abc.abstractmethod
    def update_annotations(
        self, name: str, version: int, tags: Mapping[str, str], metrics: Mapping[str, float]
    ) -> ModelVersion:
        """Merge ``tags`` and ``metrics`` into a version's annotations."""

    @abc.abstractmethod
    def delete_version(self, name: str, version: int, drop_blobs: Callable[[set[str]], None]) -> None:
        """Delete a version no alias points to; ``drop_blobs`` receives the blobs no longer referenced.

        ``drop_blobs`` runs while the write lock is held (see :meth:`record_version`).
        """

    @abc.abstractmethod
    def referenced_blobs(self) -> set[str]:
        """Every blob key a live version refers to."""

    @abc.abstractmethod
    def collect(self, collect_blobs: Callable[[set[str]], None]) -> None:
        """Call ``collect_blobs(referenced)`` while holding the write lock (garbage collection)."""

    @abc.abstractmethod
    def check(self) -> list[str]:
        """Problems the index finds in itself (an empty list when healthy)."""

    def generation(self) -> object | None:
        """A value that changes, as seen from the calling thread, whenever anything has been committed to the
        index since (by this process or any other); None when the store cannot tell (nothing is cached)."""
        return None

    def ping(self) -> None:
        """Reach the index once (a read of a name no model can have); raise
        :class:`~comat_core.errors.RegistryUnavailable` when it cannot be reached. Readiness probes call it."""
        self.latest_version("")

    def close(self) -> None:  # noqa: B027 (a store without connections has nothing to close)
        """Drop this process's connections to the index; the store stays usable and connects afresh on its next
        call. The registry calls it after the index was unreachable, so the first call after the index is back
        connects at once instead of waiting out a pool's reconnection backoff."""


class BlobStore(abc.ABC):
    """Immutable content-addressed bytes, keyed by their sha256."""

    @abc.abstractmethod
    def put_file(self, path: Path, sha256: str | None = None) -> tuple[str, int]:
        """Store a file's bytes durably; return ``(sha256, size)``.

        ``sha256``, when the caller already knows it, lets a store skip the copy if that blob is intact.
        """

    @abc.abstractmethod
    def put_bytes(self, data: bytes) -> str:
        """Store ``data`` durably; return its sha256."""

    @abc.abstractmethod
    def read(self, key: str) -> bytes:
        """The blob's bytes as stored (the caller verifies them); raise ``ArtifactError`` when missing."""

    def read_stored(self, key: str) -> bytes:
        """The blob's bytes from the store itself, past any local cache (what ``Registry.verify`` checks, so it
        sees what every replica would fetch); the same as :meth:`read` for a store without a cache."""
        return self.read(key)

    @abc.abstractmethod
    def exists(self, key: str) -> bool:
        """Whether a blob is stored under ``key``."""

    def ping(self) -> None:
        """Reach the store once (asks whether a blob no content hashes to is there); raise
        :class:`~comat_core.errors.RegistryUnavailable` when it cannot be reached. Readiness probes call it."""
        self.exists(PROBE_KEY)

    @abc.abstractmethod
    def delete(self, keys: Iterable[str]) -> None:
        """Remove blobs; missing ones are ignored."""

    @abc.abstractmethod
    def list_blobs(self) -> dict[str, float]:
        """Every complete blob key with its last modification time (seconds since the epoch)."""

    @abc.abstractmethod
    def sweep_partial(self, older_than_s: float) -> list[str]:
        """Remove leftovers of interrupted writes older than ``older_than_s``; return what was removed."""


PROBE_KEY = "0" * 64
"""The blob key :meth:`BlobStore.ping` asks for: well formed, and no stored content hashes to it."""


class BlobsMissing(Exception):
    """Raised by :meth:`IndexStore.record_version` when ``blobs_present`` said no; the publisher retries."""
