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

from comat_core.errors import RegistryError
from comat_core.registry._rows import SQLIndex, model_summary, model_version, no_alias, no_version
from comat_core.registry.backend import ModelSummary, ModelVersion, NewVersion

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


class SQLiteIndex(SQLIndex):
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
        name, version, *_, tags, metrics = row
        return model_version(row, self._aliases_of(conn, name, version), json.loads(tags), json.loads(metrics))

    def _get(self, conn: sqlite3.Connection, name: str, version: int) -> ModelVersion | None:
        row = conn.execute(
            f"SELECT {_VERSION_COLS} FROM versions WHERE name = ? AND version = ?", (name, version)
        ).fetchone()
        return None if row is None else self._version_from_row(conn, row)

    # -- writes (the transactions are :class:`SQLIndex`'s) --

    def _content_version(self, conn: sqlite3.Connection, new: NewVersion) -> int | None:
        row = conn.execute(
            "SELECT version FROM versions WHERE name = ? AND weights_sha256 = ? AND manifest_sha256 = ?"
            " ORDER BY version LIMIT 1",
            (new.name, new.weights_sha256, new.manifest_sha256),
        ).fetchone()
        return None if row is None else int(row[0])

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
            raise no_version(name, version)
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
            raise no_version(name, version)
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

    def remove_alias(self, name: str, alias: str) -> int:
        """See :meth:`IndexStore.remove_alias`."""
        with self._write() as conn:
            row = conn.execute(
                "SELECT version FROM aliases WHERE name = ? AND alias = ?", (name, alias)
            ).fetchone()
            if row is None:
                raise no_alias(name, alias)
            conn.execute("DELETE FROM aliases WHERE name = ? AND alias = ?", (name, alias))
            return int(row[0])

    @staticmethod
    def _delete_row(conn: sqlite3.Connection, name: str, version: int) -> None:
        conn.execute("DELETE FROM versions WHERE name = ? AND version = ?", (name, version))

    def collect(self, collect_blobs: Callable[[set[str]], None]) -> None:
        """See :meth:`IndexStore.collect`."""
        with self._write() as conn:
            collect_blobs(self._referenced(conn))

    # -- reads --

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
        return [model_summary(n, c, v, u, aliases.get(n, {})) for n, c, v, u in rows]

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
