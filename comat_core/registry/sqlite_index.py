"""The registry index in one SQLite file, in WAL mode with a busy timeout.

Every write runs in ``BEGIN IMMEDIATE``, which takes the database's write lock before reading, so two
processes publishing at once serialize on the lock and number their versions consecutively. ``models.
last_version`` only grows, so a deleted version's number is never handed out again. Readers in WAL mode see
the last committed state and never wait for writers.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from comat_core.errors import ModelNotFound, RegistryError
from comat_core.registry.backend import BlobsMissing, IndexStore, ModelSummary, ModelVersion, NewVersion

SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS models (
    name TEXT PRIMARY KEY, last_version INTEGER NOT NULL, created_at REAL NOT NULL, updated_at REAL NOT NULL);
CREATE TABLE IF NOT EXISTS versions (
    name TEXT NOT NULL REFERENCES models(name), version INTEGER NOT NULL,
    weights_sha256 TEXT NOT NULL, manifest_sha256 TEXT NOT NULL, weights_size INTEGER NOT NULL,
    created_at REAL NOT NULL, tags TEXT NOT NULL DEFAULT '{}', metrics TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (name, version));
CREATE INDEX IF NOT EXISTS versions_content ON versions (name, weights_sha256, manifest_sha256);
CREATE TABLE IF NOT EXISTS aliases (
    name TEXT NOT NULL, alias TEXT NOT NULL, version INTEGER NOT NULL, updated_at REAL NOT NULL,
    PRIMARY KEY (name, alias), FOREIGN KEY (name, version) REFERENCES versions (name, version));
"""
_VERSION_COLS = "name, version, weights_sha256, manifest_sha256, weights_size, created_at, tags, metrics"


class SQLiteIndex(IndexStore):
    """:class:`IndexStore` on one SQLite file, shared freely by threads and processes: reads reuse one
    connection per thread (and process), each read its own transaction, so it sees every commit made before
    it; writes take a fresh connection."""

    def __init__(self, path: Path, busy_timeout_s: float = 30.0) -> None:
        self.path = Path(path)
        self.busy_timeout_s = busy_timeout_s
        self._local = threading.local()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._init_schema()

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=self.busy_timeout_s, isolation_level=None)
        conn.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA synchronous = FULL")
        return conn

    def _init_schema(self) -> None:
        conn = self._connect()
        try:
            deadline = time.monotonic() + self.busy_timeout_s
            while not self._switched_to_wal(conn):
                if time.monotonic() > deadline:
                    raise RegistryError(f"could not switch {self.path} to WAL mode")
                time.sleep(0.02)
            with self._write_on(conn):
                # executescript would commit early; run the statements inside this transaction instead.
                for statement in filter(str.strip, _SCHEMA.split(";")):
                    conn.execute(statement)
                conn.execute(
                    "INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)",
                    (str(SCHEMA_VERSION),),
                )
        finally:
            conn.close()

    @staticmethod
    def _switched_to_wal(conn: sqlite3.Connection) -> bool:
        """Ask for WAL mode once. The switch needs the database to itself, and SQLite answers "locked" at
        once, without its busy handler, while another process is opening or switching the same new file:
        that is a reason to ask again, not an error."""
        try:
            return conn.execute("PRAGMA journal_mode = WAL").fetchone()[0].lower() == "wal"
        except sqlite3.OperationalError as exc:
            if "locked" in str(exc) or "busy" in str(exc):
                return False
            raise

    @staticmethod
    @contextmanager
    def _write_on(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        conn = self._connect()
        try:
            with self._write_on(conn):
                yield conn
        finally:
            conn.close()

    def _reader(self) -> sqlite3.Connection:
        """This thread's read connection (a new one after a fork: a connection never crosses processes)."""
        held = getattr(self._local, "conn", None)
        if held is not None and held[0] == os.getpid():
            return held[1]
        conn = self._connect()
        self._local.conn = (os.getpid(), conn)
        return conn

    def generation(self) -> object | None:
        """SQLite's ``data_version`` on this thread's read connection: it changes with every commit made by
        any other connection, and writes here always take a connection of their own."""
        return (os.getpid(), self._reader().execute("PRAGMA data_version").fetchone()[0])

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        conn = self._reader()
        # One read transaction, so a multi-statement read sees one snapshot (and a new one every read).
        conn.execute("BEGIN")
        try:
            yield conn
        finally:
            conn.execute("COMMIT")

    # -- rows --

    @staticmethod
    def _aliases_of(conn: sqlite3.Connection, name: str, version: int) -> tuple[str, ...]:
        rows = conn.execute(
            "SELECT alias FROM aliases WHERE name = ? AND version = ? ORDER BY alias", (name, version)
        ).fetchall()
        return tuple(r[0] for r in rows)

    def _version_from_row(self, conn: sqlite3.Connection, row: tuple) -> ModelVersion:
        name, version, w_sha, m_sha, size, created, tags, metrics = row
        return ModelVersion(
            name=name,
            version=version,
            weights_sha256=w_sha,
            manifest_sha256=m_sha,
            weights_size=size,
            created_at=created,
            aliases=self._aliases_of(conn, name, version),
            tags=json.loads(tags),
            metrics=json.loads(metrics),
        )

    def _get(self, conn: sqlite3.Connection, name: str, version: int) -> ModelVersion | None:
        row = conn.execute(
            f"SELECT {_VERSION_COLS} FROM versions WHERE name = ? AND version = ?", (name, version)
        ).fetchone()
        return None if row is None else self._version_from_row(conn, row)

    @staticmethod
    def _require(found: ModelVersion | None, name: str, version: int) -> ModelVersion:
        if found is None:
            raise ModelNotFound(f"model {name!r} has no version {version}")
        return found

    # -- writes --

    def record_version(self, new: NewVersion, blobs_present: Callable[[], bool]) -> tuple[ModelVersion, bool]:
        """See :meth:`IndexStore.record_version`."""
        with self._write() as conn:
            if not blobs_present():
                raise BlobsMissing(new.name)
            row = conn.execute(
                "SELECT version FROM versions WHERE name = ? AND weights_sha256 = ? AND manifest_sha256 = ?"
                " ORDER BY version LIMIT 1",
                (new.name, new.weights_sha256, new.manifest_sha256),
            ).fetchone()
            created = row is None
            version = self._insert(conn, new) if created else int(row[0])
            self._annotate(conn, new.name, version, new.tags, new.metrics)
            for alias in new.aliases:
                self._point(conn, new.name, alias, version, new.created_at)
            return self._require(self._get(conn, new.name, version), new.name, version), created

    @staticmethod
    def _insert(conn: sqlite3.Connection, new: NewVersion) -> int:
        row = conn.execute("SELECT last_version FROM models WHERE name = ?", (new.name,)).fetchone()
        version = 1 if row is None else int(row[0]) + 1
        conn.execute(
            "INSERT INTO models (name, last_version, created_at, updated_at) VALUES (?, ?, ?, ?)"
            " ON CONFLICT (name) DO UPDATE SET last_version = excluded.last_version,"
            " updated_at = excluded.updated_at",
            (new.name, version, new.created_at, new.created_at),
        )
        conn.execute(
            f"INSERT INTO versions ({_VERSION_COLS}) VALUES (?, ?, ?, ?, ?, ?, '{{}}', '{{}}')",
            (new.name, version, new.weights_sha256, new.manifest_sha256, new.weights_size, new.created_at),
        )
        return version

    def _annotate(
        self,
        conn: sqlite3.Connection,
        name: str,
        version: int,
        tags: Mapping[str, str],
        metrics: Mapping[str, float],
    ) -> None:
        row = conn.execute(
            "SELECT tags, metrics FROM versions WHERE name = ? AND version = ?", (name, version)
        ).fetchone()
        if row is None:
            raise ModelNotFound(f"model {name!r} has no version {version}")
        merged_tags = {**json.loads(row[0]), **tags}
        merged_metrics = {**json.loads(row[1]), **metrics}
        conn.execute(
            "UPDATE versions SET tags = ?, metrics = ? WHERE name = ? AND version = ?",
            (
                json.dumps(merged_tags, sort_keys=True),
                json.dumps(merged_metrics, sort_keys=True),
                name,
                version,
            ),
        )

    @staticmethod
    def _point(conn: sqlite3.Connection, name: str, alias: str, version: int, now: float) -> int | None:
        exists = conn.execute(
            "SELECT 1 FROM versions WHERE name = ? AND version = ?", (name, version)
        ).fetchone()
        if exists is None:
            raise ModelNotFound(f"model {name!r} has no version {version}")
        row = conn.execute(
            "SELECT version FROM aliases WHERE name = ? AND alias = ?", (name, alias)
        ).fetchone()
        conn.execute(
            "INSERT INTO aliases (name, alias, version, updated_at) VALUES (?, ?, ?, ?)"
            " ON CONFLICT (name, alias) DO UPDATE"
            " SET version = excluded.version, updated_at = excluded.updated_at",
            (name, alias, version, now),
        )
        return None if row is None else int(row[0])

    def set_alias(self, name: str, alias: str, version: int) -> int | None:
        """See :meth:`IndexStore.set_alias`."""
        with self._write() as conn:
            return self._point(conn, name, alias, version, time.time())

    def remove_alias(self, name: str, alias: str) -> int:
        """See :meth:`IndexStore.remove_alias`."""
        with self._write() as conn:
            row = conn.execute(
                "SELECT version FROM aliases WHERE name = ? AND alias = ?", (name, alias)
            ).fetchone()
            if row is None:
                raise ModelNotFound(f"model {name!r} has no alias {alias!r}")
            conn.execute("DELETE FROM aliases WHERE name = ? AND alias = ?", (name, alias))
            return int(row[0])

    def update_annotations(
        self, name: str, version: int, tags: Mapping[str, str], metrics: Mapping[str, float]
    ) -> ModelVersion:
        """See :meth:`IndexStore.update_annotations`."""
        with self._write() as conn:
            self._annotate(conn, name, version, tags, metrics)
            return self._require(self._get(conn, name, version), name, version)

    def delete_version(self, name: str, version: int, drop_blobs: Callable[[set[str]], None]) -> None:
        """See :meth:`IndexStore.delete_version`."""
        with self._write() as conn:
            found = self._require(self._get(conn, name, version), name, version)
            if found.aliases:
                names = ", ".join(f"{name}@{a}" for a in found.aliases)
                raise RegistryError(
                    f"refusing to delete {found.ref}: {names} point(s) to it; move or remove the alias first"
                )
            conn.execute("DELETE FROM versions WHERE name = ? AND version = ?", (name, version))
            referenced = self._referenced(conn)
            drop_blobs({found.weights_sha256, found.manifest_sha256} - referenced)

    def collect(self, collect_blobs: Callable[[set[str]], None]) -> None:
        """See :meth:`IndexStore.collect`."""
        with self._write() as conn:
            collect_blobs(self._referenced(conn))

    # -- reads --

    @staticmethod
    def _referenced(conn: sqlite3.Connection) -> set[str]:
        rows = conn.execute("SELECT weights_sha256, manifest_sha256 FROM versions").fetchall()
        return {key for row in rows for key in row}

    def referenced_blobs(self) -> set[str]:
        """See :meth:`IndexStore.referenced_blobs`."""
        with self._read() as conn:
            return self._referenced(conn)

    def get_version(self, name: str, version: int) -> ModelVersion | None:
        """See :meth:`IndexStore.get_version`."""
        with self._read() as conn:
            return self._get(conn, name, version)

    def alias_target(self, name: str, alias: str) -> int | None:
        """See :meth:`IndexStore.alias_target`."""
        with self._read() as conn:
            row = conn.execute(
                "SELECT version FROM aliases WHERE name = ? AND alias = ?", (name, alias)
            ).fetchone()
            return None if row is None else int(row[0])

    def latest_version(self, name: str) -> int | None:
        """See :meth:`IndexStore.latest_version`."""
        with self._read() as conn:
            row = conn.execute("SELECT MAX(version) FROM versions WHERE name = ?", (name,)).fetchone()
            return None if row[0] is None else int(row[0])

    def list_models(self) -> list[ModelSummary]:
        """See :meth:`IndexStore.list_models`."""
        with self._read() as conn:
            rows = conn.execute(
                "SELECT m.name, COUNT(v.version), MAX(v.version), m.updated_at FROM models m"
                " JOIN versions v ON v.name = m.name GROUP BY m.name ORDER BY m.name"
            ).fetchall()
            alias_rows = conn.execute("SELECT name, alias, version FROM aliases ORDER BY alias").fetchall()
        aliases: dict[str, dict[str, int]] = {}
        for name, alias, version in alias_rows:
            aliases.setdefault(name, {})[alias] = int(version)
        return [ModelSummary(n, int(c), int(v), aliases.get(n, {}), float(u)) for n, c, v, u in rows]

    def list_versions(self, name: str | None = None) -> list[ModelVersion]:
        """See :meth:`IndexStore.list_versions`."""
        where, params = ("WHERE name = ?", (name,)) if name is not None else ("", ())
        with self._read() as conn:
            rows = conn.execute(
                f"SELECT {_VERSION_COLS} FROM versions {where} ORDER BY name, version", params
            )
            return [self._version_from_row(conn, row) for row in rows.fetchall()]

    def check(self) -> list[str]:
        """SQLite's integrity and foreign-key checks."""
        with self._read() as conn:
            integrity = [r[0] for r in conn.execute("PRAGMA integrity_check").fetchall()]
            dangling = conn.execute("PRAGMA foreign_key_check").fetchall()
        problems = [f"index: {msg}" for msg in integrity if msg != "ok"]
        problems += [
            f"index: table {row[0]} row {row[1]} refers to a missing {row[2]} row" for row in dangling
        ]
        return problems
