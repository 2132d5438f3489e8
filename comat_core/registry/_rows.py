"""What the two SQL indexes (:mod:`~comat_core.registry.sqlite_index`, :mod:`~comat_core.registry.postgres_index`)
share: turning rows into records, the errors they raise, and the steps of a transaction that do not depend on the
database. The SQL itself, and the locks, stay with each database."""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from typing import Any

from comat_core.errors import ModelNotFound, RegistryError
from comat_core.registry.backend import BlobsMissing, IndexStore, ModelSummary, ModelVersion, NewVersion


def no_version(name: str, version: int) -> ModelNotFound:
    """The error for a version that does not exist."""
    return ModelNotFound(f"model {name!r} has no version {version}")


def no_alias(name: str, alias: str) -> ModelNotFound:
    """The error for an alias that does not exist."""
    return ModelNotFound(f"model {name!r} has no alias {alias!r}")


def require(found: ModelVersion | None, name: str, version: int) -> ModelVersion:
    """``found``, or :func:`no_version` raised when it is None."""
    if found is None:
        raise no_version(name, version)
    return found


def refuse_if_aliased(found: ModelVersion) -> None:
    """A version an alias points to cannot be deleted."""
    if found.aliases:
        names = ", ".join(f"{found.name}@{a}" for a in found.aliases)
        raise RegistryError(
            f"refusing to delete {found.ref}: {names} point(s) to it; move or remove the alias first"
        )


def model_version(
    row: Sequence[Any], aliases: Iterable[str], tags: dict[str, str], metrics: dict[str, float]
) -> ModelVersion:
    """A version from the first six columns of a ``versions`` row (name, version, weights_sha256, manifest_sha256,
    weights_size, created_at) and its aliases, tags and metrics as the database decoded them."""
    name, version, w_sha, m_sha, size, created = row[:6]
    return ModelVersion(
        name=name,
        version=int(version),
        weights_sha256=w_sha,
        manifest_sha256=m_sha,
        weights_size=int(size),
        created_at=float(created),
        aliases=tuple(aliases),
        tags=tags,
        metrics=metrics,
    )


def model_summary(name: str, count: Any, latest: Any, updated_at: Any, aliases: Mapping[str, Any]) -> ModelSummary:
    """A model's summary; its aliases sorted by name."""
    return ModelSummary(name, int(count), int(latest), {a: int(t) for a, t in sorted(aliases.items())},
                        float(updated_at))


class SQLIndex(IndexStore):
    """An :class:`IndexStore` on an SQL database: the transactions of a publish, an alias move, an annotation and a
    deletion, written once over the statements each database implements (its SQL, its placeholders, its locks).

    ``conn`` below is the database's connection: it has ``execute(sql, params)`` returning a cursor."""

    # -- what each database implements --

    @abc.abstractmethod
    def _write(self) -> AbstractContextManager[Any]:
        """One write transaction (a connection holding the write lock, where the database has one)."""

    @abc.abstractmethod
    def _read(self) -> AbstractContextManager[Any]:
        """A connection for one read."""

    @abc.abstractmethod
    def _get(self, conn: Any, name: str, version: int) -> ModelVersion | None:
        """The version with its aliases, or None."""

    @abc.abstractmethod
    def _content_version(self, conn: Any, new: NewVersion) -> int | None:
        """The oldest version of ``new.name`` with ``new``'s weights and manifest, or None."""

    @abc.abstractmethod
    def _insert(self, conn: Any, new: NewVersion) -> int:
        """Take the next version number and write the version row (empty tags and metrics); return the number."""

    @abc.abstractmethod
    def _annotate(
        self, conn: Any, name: str, version: int, tags: Mapping[str, str], metrics: Mapping[str, float]
    ) -> None:
        """Merge tags and metrics into a version's (raise :func:`no_version` when it does not exist)."""

    @abc.abstractmethod
    def _point(self, conn: Any, name: str, alias: str, version: int, now: float) -> int | None:
        """Point ``alias`` at an existing ``version``; return the previous target."""

    @abc.abstractmethod
    def _delete_row(self, conn: Any, name: str, version: int) -> None:
        """Delete a version row."""

    def _lock_name(self, conn: Any, new: NewVersion) -> None:
        """Take the locks a publish of ``new.name`` needs before it checks its blobs (none by default: the write
        transaction holds the database's write lock)."""

    def _get_for_delete(self, conn: Any, name: str, version: int) -> ModelVersion | None:
        """The version a deletion is about to remove, with the locks the deletion needs."""
        return self._get(conn, name, version)

    @staticmethod
    def _referenced(conn: Any) -> set[str]:
        rows = conn.execute("SELECT weights_sha256, manifest_sha256 FROM versions").fetchall()
        return {key for row in rows for key in row}

    # -- the transactions --

    def record_version(self, new: NewVersion, blobs_present: Callable[[], bool]) -> tuple[ModelVersion, bool]:
        """See :meth:`IndexStore.record_version` (and :meth:`_lock_name`)."""
        with self._write() as conn:
            self._lock_name(conn, new)
            if not blobs_present():
                raise BlobsMissing(new.name)
            existing = self._content_version(conn, new)
            created = existing is None
            version = self._insert(conn, new) if existing is None else existing
            self._annotate(conn, new.name, version, new.tags, new.metrics)
            for alias in new.aliases:
                self._point(conn, new.name, alias, version, new.created_at)
            return require(self._get(conn, new.name, version), new.name, version), created

    def set_alias(self, name: str, alias: str, version: int) -> int | None:
        """See :meth:`IndexStore.set_alias`."""
        with self._write() as conn:
            return self._point(conn, name, alias, version, time.time())

    def update_annotations(
        self, name: str, version: int, tags: Mapping[str, str], metrics: Mapping[str, float]
    ) -> ModelVersion:
        """See :meth:`IndexStore.update_annotations`."""
        with self._write() as conn:
            self._annotate(conn, name, version, tags, metrics)
            return require(self._get(conn, name, version), name, version)

    def delete_version(self, name: str, version: int, drop_blobs: Callable[[set[str]], None]) -> None:
        """See :meth:`IndexStore.delete_version` (and :meth:`_get_for_delete`)."""
        with self._write() as conn:
            found = require(self._get_for_delete(conn, name, version), name, version)
            refuse_if_aliased(found)
            self._delete_row(conn, name, version)
            drop_blobs({found.weights_sha256, found.manifest_sha256} - self._referenced(conn))

    def referenced_blobs(self) -> set[str]:
        """See :meth:`IndexStore.referenced_blobs`."""
        with self._read() as conn:
            return self._referenced(conn)

    def get_version(self, name: str, version: int) -> ModelVersion | None:
        """See :meth:`IndexStore.get_version`."""
        with self._read() as conn:
            return self._get(conn, name, version)
