"""The registry index on PostgreSQL, shared by every replica of a deployment (psycopg 3 and its connection pool).

The contract is SQLite's (:mod:`comat_core.registry.sqlite_index`); only the locks differ.

**Version numbers.** Each model name has a counter row in ``models``. A publish creates it when missing
(``INSERT ... ON CONFLICT DO NOTHING``), then locks it with ``SELECT ... FOR UPDATE`` and holds that row lock until
it commits, so two publishers of one name, in any processes on any machines, serialize on the row and take
consecutive numbers (``last_version + 1``). The counter only grows: a deleted version's number is never handed out
again, and a publish that rolls back (a publisher killed mid-transaction, blobs gone missing) consumed nothing.
Publishers of different names do not wait for each other.

**Blobs before rows, and garbage collection.** One transaction-scoped advisory lock (:data:`GC_LOCK`) orders
publishes against deletions: a publish takes it in *shared* mode (``pg_advisory_xact_lock_shared``) before it locks
its counter row, and ``collect`` (``Registry.gc``) and ``delete_version`` take it *exclusively*
(``pg_advisory_xact_lock``). The ``blobs_present`` callback of a publish runs while its shared lock and row lock are
held, so between that check and the commit no collection or deletion can start, and a collection or deletion that
holds the lock sees every publish that committed before it (read committed: each statement sees the commits made
before it started). Publishes never block each other on it; only collections and deletions, which are rare, wait
for the publishes in flight and block new ones while they run. Lock order is always the advisory lock, then rows,
then the generation row, so no two transactions can wait on each other in a cycle.

**Aliases** are written in the publish's own transaction. Pointing an alias takes ``FOR KEY SHARE`` on the version
row (and the foreign key does too), deleting a version takes ``FOR UPDATE`` on it, so a version cannot be deleted
while an alias is being pointed at it: one of the two waits, then sees the other's outcome.

**Generation.** ``registry_state`` holds one row whose ``generation`` every write transaction bumps last, just
before it commits; :meth:`PostgresIndex.generation` reads it (one indexed read), which is what lets
``Registry.resolve`` cache answers until anything is committed by any replica.

**Schema migrations** are numbered SQL files, ``migrations/postgres/NNNN_name.sql``, applied in order in one
transaction under a second advisory lock (:data:`MIGRATION_LOCK`), so replicas that start at once apply each file
exactly once; each applied file is recorded in ``schema_migrations`` with its sha256, and a file changed after it
was applied, or a database newer than this code, is refused. A runner of a few dozen lines rather than alembic:
alembic is built on SQLAlchemy, which this project does not use anywhere, and the index has five tables written in
plain SQL; PostgreSQL's transactional DDL makes the plain files as safe as anything alembic would generate.

A database that cannot be reached (down, a closed port, refused credentials, no pool connection in time) raises
:class:`~comat_core.errors.RegistryUnavailable`; the URL in every message, ``repr`` and log goes through
:func:`~comat_core.registry.registry.redact_url`, so its password is never shown.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import resources
from typing import Any

import psycopg
import psycopg_pool
from psycopg import errors as pg_errors

from comat_core.errors import ModelNotFound, RegistryBusy, RegistryError, RegistryUnavailable
from comat_core.registry._rows import SQLIndex, model_summary, model_version, no_alias, no_version
from comat_core.registry.backend import ModelSummary, ModelVersion, NewVersion

GC_LOCK = 0x636F6D6174_4743
"""Advisory lock key: shared by publishes, exclusive for collections and deletions ('comat' 'GC')."""
MIGRATION_LOCK = 0x636F6D6174_4D49
"""Advisory lock key held while migrations are checked and applied ('comat' 'MI')."""

_MIGRATION_FILE = re.compile(r"^(\d{4})_([a-z0-9_]+)\.sql$")
_VERSION_COLS = (
    "v.name, v.version, v.weights_sha256, v.manifest_sha256, v.weights_size, v.created_at, v.tags, v.metrics, "
    "ARRAY(SELECT a.alias FROM aliases a WHERE a.name = v.name AND a.version = v.version "
    'ORDER BY a.alias COLLATE "C")'
)
_UNAVAILABLE_STATES = ("08", "53", "57P")
"""SQLSTATE classes that mean the server cannot serve: connection exceptions, insufficient resources (too many
connections), operator intervention (shutting down, starting up)."""


@dataclass(frozen=True)
class Migration:
    """One numbered SQL file of ``migrations/postgres``."""

    number: int
    name: str
    sql: str
    sha256: str


def migrations() -> list[Migration]:
    """The shipped migrations in order; refuses a misnamed file or a gap in the numbers."""
    root = resources.files("comat_core.registry.migrations").joinpath("postgres")
    found = []
    for entry in root.iterdir():
        if not entry.name.endswith(".sql"):
            continue
        match = _MIGRATION_FILE.match(entry.name)
        if match is None:
            raise RegistryError(f"migration file {entry.name!r}: expected NNNN_lowercase_name.sql")
        text = entry.read_text(encoding="utf-8")
        found.append(Migration(int(match[1]), entry.name, text, hashlib.sha256(text.encode()).hexdigest()))
    found.sort(key=lambda m: m.number)
    numbers = [m.number for m in found]
    if numbers != list(range(1, len(found) + 1)):
        raise RegistryError(f"migration files must be numbered 1, 2, 3, ... without gaps, got {numbers}")
    return found


def _applied(conn: psycopg.Connection[Any]) -> dict[int, tuple[str, str]] | None:
    """``{number: (name, sha256)}`` recorded in ``schema_migrations``, or None before the table exists."""
    exists = conn.execute("SELECT to_regclass('schema_migrations') IS NOT NULL").fetchone()
    if not exists or not exists[0]:
        return None
    rows = conn.execute("SELECT version, name, sha256 FROM schema_migrations").fetchall()
    return {int(v): (str(n), str(s)) for v, n, s in rows}


def _pending(known: list[Migration], applied: dict[int, tuple[str, str]]) -> list[Migration]:
    newest = max(applied, default=0)
    if newest > len(known):
        raise RegistryError(
            f"the index's schema is at migration {newest}, newer than this version of comat knows "
            f"({len(known)}): upgrade comat before opening this registry"
        )
    for m in known:
        if m.number in applied and applied[m.number][1] != m.sha256:
            raise RegistryError(
                f"migration {m.name} differs from the one applied to this database as "
                f"{applied[m.number][0]}: applied migrations must never be edited; add a new numbered file"
            )
    return [m for m in known if m.number not in applied]


def migrate(conn: psycopg.Connection[Any]) -> list[str]:
    """Bring the database's schema up to date; return the names of the files applied now (empty when none).

    A database already up to date is checked without any lock. Otherwise every pending file and its
    ``schema_migrations`` row are applied in one transaction under :data:`MIGRATION_LOCK`, so a concurrent runner
    waits and then finds nothing left to do, and a failing file leaves the schema as it was.
    """
    known = migrations()
    applied = _applied(conn)
    if applied is not None and not _pending(known, applied):
        return []
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, name TEXT NOT NULL, "
            "sha256 TEXT NOT NULL, applied_at TIMESTAMPTZ NOT NULL DEFAULT now())"
        )
        pending = _pending(known, _applied(conn) or {})
        for m in pending:
            conn.execute(m.sql.encode())  # several statements and no parameters: sent as one simple query
            conn.execute(
                "INSERT INTO schema_migrations (version, name, sha256) VALUES (%s, %s, %s)",
                (m.number, m.name, m.sha256),
            )
    return [m.name for m in pending]


class PostgresIndex(SQLIndex):
    """:class:`IndexStore` on a PostgreSQL database, through a pool of connections per process (a forked child
    opens its own pool: a connection never crosses processes). Reads are single statements in autocommit mode,
    so each sees one snapshot of every commit made before it; writes are one transaction each.

    ``url`` is a libpq URI, ``postgresql://user:password@host:port/dbname``. ``pool_timeout_s`` bounds how long
    an operation waits for a connection before :class:`~comat_core.errors.RegistryUnavailable`.
    """

    def __init__(
        self,
        url: str,
        *,
        max_connections: int = 8,
        connect_timeout_s: float = 10.0,
        pool_timeout_s: float = 15.0,
    ) -> None:
        from comat_core.registry.registry import redact_url

        self.url = url
        self.shown = redact_url(url)
        self.max_connections = max_connections
        self.connect_timeout_s = connect_timeout_s
        self.pool_timeout_s = pool_timeout_s
        self._lock = threading.Lock()
        self._held: tuple[int, psycopg_pool.ConnectionPool[Any]] | None = None
        with self._errors(), psycopg.connect(url, **self._connect_kwargs()) as conn:
            self.migrated = migrate(conn)

    def __repr__(self) -> str:
        return f"PostgresIndex({self.shown!r})"

    def _connect_kwargs(self) -> dict[str, Any]:
        return {
            "autocommit": True,
            "connect_timeout": max(1, round(self.connect_timeout_s)),
            "application_name": "comat-registry",
        }

    # -- connections and errors --

    def _pool(self) -> psycopg_pool.ConnectionPool[Any]:
        """This process's pool, opened on first use."""
        held = self._held
        if held is not None and held[0] == os.getpid():
            return held[1]
        with self._lock:
            if self._held is None or self._held[0] != os.getpid():
                pool: psycopg_pool.ConnectionPool[Any] = psycopg_pool.ConnectionPool(
                    self.url,
                    min_size=1,
                    max_size=self.max_connections,
                    kwargs=self._connect_kwargs(),
                    check=psycopg_pool.ConnectionPool.check_connection,
                    timeout=self.pool_timeout_s,
                    name="comat-registry",
                    open=False,
                )
                pool.open(wait=False)
                self._held = (os.getpid(), pool)
            return self._held[1]

    def close(self) -> None:
        """Close this process's connections (the index can be used again: it then opens a new pool)."""
        with self._lock:
            held, self._held = self._held, None
        if held is not None and held[0] == os.getpid():
            held[1].close()

    def _saturated(self) -> bool:
        """Whether this process's pool holds all the connections it may and none is free: a wait for one that
        timed out then says the index is busy, not that it is gone."""
        held = self._held
        if held is None or held[0] != os.getpid():
            return False
        stats = held[1].get_stats()
        return stats.get("pool_size", 0) >= self.max_connections and stats.get("pool_available", 0) == 0

    def _scrub(self, text: str) -> str:
        from comat_core.registry.registry import scrub_secrets

        return scrub_secrets(text, self.url)

    @contextmanager
    def _errors(self) -> Iterator[None]:
        """Report database failures as comat's errors, naming the database by its redacted URL."""
        try:
            yield
        except psycopg_pool.PoolTimeout as exc:
            if self._saturated():
                raise RegistryBusy(
                    f"the registry index {self.shown}: all {self.max_connections} connections of this process "
                    f"stayed busy for {self.pool_timeout_s:g} s; retry"
                ) from None
            raise RegistryUnavailable(
                f"the registry index {self.shown} cannot be reached: no connection within "
                f"{self.pool_timeout_s:g} s ({self._scrub(str(exc))})"
            ) from None
        except pg_errors.ForeignKeyViolation as exc:
            raise ModelNotFound(f"the version was deleted meanwhile ({self._scrub(str(exc))})") from None
        except psycopg.Error as exc:
            state = getattr(exc, "sqlstate", None)
            if isinstance(exc, psycopg.OperationalError | psycopg.InterfaceError) and (
                state is None or state.startswith(_UNAVAILABLE_STATES)
            ):
                raise RegistryUnavailable(
                    f"the registry index {self.shown} cannot be reached: {self._scrub(str(exc)).strip()}"
                ) from None
            raise RegistryError(f"the registry index {self.shown}: {self._scrub(str(exc)).strip()}") from None

    @contextmanager
    def _conn(self) -> Iterator[psycopg.Connection[Any]]:
        with self._errors(), self._pool().connection() as conn:
            yield conn

    _read = _conn  # a read is one statement in autocommit mode on a pooled connection

    @contextmanager
    def _write(self) -> Iterator[psycopg.Connection[Any]]:
        """One write transaction; the generation is bumped last, just before the commit."""
        with self._conn() as conn, conn.transaction():
            yield conn
            conn.execute("UPDATE registry_state SET generation = generation + 1")

    def generation(self) -> object | None:
        """The counter every write transaction bumps (see the module's docstring)."""
        with self._conn() as conn:
            row = conn.execute("SELECT generation FROM registry_state").fetchone()
        return None if row is None else int(row[0])

    # -- rows --

    @staticmethod
    def _version_from_row(row: tuple[Any, ...]) -> ModelVersion:
        *_, tags, metrics, aliases = row
        return model_version(
            row, aliases, dict(sorted(tags.items())), {k: float(v) for k, v in sorted(metrics.items())}
        )

    def _get(self, conn: psycopg.Connection[Any], name: str, version: int) -> ModelVersion | None:
        row = conn.execute(
            f"SELECT {_VERSION_COLS} FROM versions v WHERE v.name = %s AND v.version = %s", (name, version)
        ).fetchone()
        return None if row is None else self._version_from_row(row)

    # -- writes (the transactions are :class:`SQLIndex`'s; the locks are in the module's docstring) --

    @staticmethod
    def _lock_name(conn: psycopg.Connection[Any], new: NewVersion) -> None:
        """A publish: the shared advisory lock, then the name's counter row (created when missing), locked."""
        conn.execute("SELECT pg_advisory_xact_lock_shared(%s)", (GC_LOCK,))
        conn.execute(
            "INSERT INTO models (name, last_version, created_at, updated_at) VALUES (%s, 0, %s, %s)"
            " ON CONFLICT (name) DO NOTHING",
            (new.name, new.created_at, new.created_at),
        )
        conn.execute("SELECT last_version FROM models WHERE name = %s FOR UPDATE", (new.name,))

    @staticmethod
    def _content_version(conn: psycopg.Connection[Any], new: NewVersion) -> int | None:
        row = conn.execute(
            "SELECT version FROM versions WHERE name = %s AND weights_sha256 = %s AND manifest_sha256 = %s"
            " ORDER BY version LIMIT 1",
            (new.name, new.weights_sha256, new.manifest_sha256),
        ).fetchone()
        return None if row is None else int(row[0])

    @staticmethod
    def _insert(conn: psycopg.Connection[Any], new: NewVersion) -> int:
        """The next number from the (locked) counter row, and the version row."""
        row = conn.execute(
            "UPDATE models SET last_version = last_version + 1, updated_at = %s WHERE name = %s"
            " RETURNING last_version",
            (new.created_at, new.name),
        ).fetchone()
        assert row is not None  # the caller created and locked the row
        version = int(row[0])
        conn.execute(
            "INSERT INTO versions (name, version, weights_sha256, manifest_sha256, weights_size, created_at)"
            " VALUES (%s, %s, %s, %s, %s, %s)",
            (new.name, version, new.weights_sha256, new.manifest_sha256, new.weights_size, new.created_at),
        )
        return version

    @staticmethod
    def _annotate(
        conn: psycopg.Connection[Any], name: str, version: int, tags: Mapping[str, str], metrics: Mapping[str, float]
    ) -> None:
        row = conn.execute(
            "UPDATE versions SET tags = tags || %s::jsonb, metrics = metrics || %s::jsonb"
            " WHERE name = %s AND version = %s RETURNING 1",
            (json.dumps(dict(tags)), json.dumps(dict(metrics)), name, version),
        ).fetchone()
        if row is None:
            raise no_version(name, version)

    @staticmethod
    def _point(conn: psycopg.Connection[Any], name: str, alias: str, version: int, now: float) -> int | None:
        exists = conn.execute(
            "SELECT 1 FROM versions WHERE name = %s AND version = %s FOR KEY SHARE", (name, version)
        ).fetchone()
        if exists is None:
            raise no_version(name, version)
        row = conn.execute(
            "SELECT version FROM aliases WHERE name = %s AND alias = %s FOR UPDATE", (name, alias)
        ).fetchone()
        conn.execute(
            "INSERT INTO aliases (name, alias, version, updated_at) VALUES (%s, %s, %s, %s)"
            " ON CONFLICT (name, alias) DO UPDATE SET version = excluded.version, updated_at = excluded.updated_at",
            (name, alias, version, now),
        )
        return None if row is None else int(row[0])

    def remove_alias(self, name: str, alias: str) -> int:
        """See :meth:`IndexStore.remove_alias`."""
        with self._write() as conn:
            row = conn.execute(
                "DELETE FROM aliases WHERE name = %s AND alias = %s RETURNING version", (name, alias)
            ).fetchone()
            if row is None:
                raise no_alias(name, alias)
            return int(row[0])

    def _get_for_delete(self, conn: psycopg.Connection[Any], name: str, version: int) -> ModelVersion | None:
        """A deletion: under the exclusive advisory lock, the version row locked."""
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (GC_LOCK,))
        locked = conn.execute(
            "SELECT 1 FROM versions WHERE name = %s AND version = %s FOR UPDATE", (name, version)
        ).fetchone()
        return self._get(conn, name, version) if locked else None

    @staticmethod
    def _delete_row(conn: psycopg.Connection[Any], name: str, version: int) -> None:
        conn.execute("DELETE FROM versions WHERE name = %s AND version = %s", (name, version))

    def collect(self, collect_blobs: Callable[[set[str]], None]) -> None:
        """See :meth:`IndexStore.collect`: ``collect_blobs`` runs under the exclusive advisory lock."""
        with self._conn() as conn, conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (GC_LOCK,))
            collect_blobs(self._referenced(conn))

    # -- reads --

    def alias_target(self, name: str, alias: str) -> int | None:
        """See :meth:`IndexStore.alias_target`."""
        with self._conn() as conn:
            row = conn.execute(
                "SELECT version FROM aliases WHERE name = %s AND alias = %s", (name, alias)
            ).fetchone()
        return None if row is None else int(row[0])

    def latest_version(self, name: str) -> int | None:
        """See :meth:`IndexStore.latest_version`."""
        with self._conn() as conn:
            row = conn.execute("SELECT MAX(version) FROM versions WHERE name = %s", (name,)).fetchone()
        return None if row is None or row[0] is None else int(row[0])

    def list_models(self) -> list[ModelSummary]:
        """See :meth:`IndexStore.list_models`; names sorted bytewise, as SQLite sorts them."""
        with self._conn() as conn:
            rows = conn.execute(
                "SELECT m.name, COUNT(v.version), MAX(v.version), m.updated_at,"
                " (SELECT COALESCE(jsonb_object_agg(a.alias, a.version), '{}'::jsonb) FROM aliases a"
                "  WHERE a.name = m.name)"
                ' FROM models m JOIN versions v ON v.name = m.name GROUP BY m.name ORDER BY m.name COLLATE "C"'
            ).fetchall()
        return [model_summary(n, c, v, u, aliases) for n, c, v, u, aliases in rows]

    def list_versions(self, name: str | None = None) -> list[ModelVersion]:
        """See :meth:`IndexStore.list_versions`."""
        where, params = ("WHERE v.name = %s", (name,)) if name is not None else ("", ())
        with self._conn() as conn:
            rows = conn.execute(
                f'SELECT {_VERSION_COLS} FROM versions v {where} ORDER BY v.name COLLATE "C", v.version', params
            ).fetchall()
        return [self._version_from_row(row) for row in rows]

    def check(self) -> list[str]:
        """The schema's migrations against this code's, and every version number against its name's counter."""
        problems = []
        with self._conn() as conn:
            applied = _applied(conn) or {}
            try:
                pending = _pending(migrations(), applied)
            except RegistryError as exc:
                problems.append(f"index: {exc}")
                pending = []
            problems += [f"index: migration {m.name} is not applied" for m in pending]
            rows = conn.execute(
                "SELECT v.name, v.version, m.last_version FROM versions v JOIN models m ON m.name = v.name"
                ' WHERE v.version > m.last_version ORDER BY v.name COLLATE "C", v.version'
            ).fetchall()
        problems += [
            f"index: {name}:{version} is above its name's counter ({last}): the next publish would reuse it"
            for name, version, last in rows
        ]
        return problems
