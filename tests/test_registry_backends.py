"""The registry's contract on every backend: the embedded one (SQLite and a directory) and PostgreSQL plus S3
(real servers started by ``tests/backends.py``): numbering under concurrent publishing processes, publishers
killed mid-publish, alias moves, deletion and garbage collection, corruption in the store and in the local cache,
URLs and their redaction, unreachable stores, and the schema migrations."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from backends import Backend, Gate, PostgresServer, S3Server, free_port
from test_registry import fake_loader, make_artifact

from comat_core.errors import (
    ArtifactError,
    InvalidRequest,
    ModelNotFound,
    RegistryBusy,
    RegistryError,
    RegistryUnavailable,
)
from comat_core.registry import LocalBlobStore, Registry, SQLiteIndex, open_registry, redact_url
from comat_core.registry.registry import scrub_secrets

REPO = Path(__file__).resolve().parents[1]


def flipped(data: bytes) -> bytes:
    return data[:-1] + bytes([data[-1] ^ 0xFF])


@pytest.fixture
def reg(registry_backend: Backend) -> Registry:
    registry = registry_backend.open()
    registry.loader = fake_loader
    return registry


# -- URLs --


@pytest.mark.parametrize(("url", "shown"), [
    ("postgresql://comat:s3cret@db.internal:5432/registry", "postgresql://comat:***@db.internal:5432/registry"),
    ("postgres://comat@db:5432/registry", "postgres://comat@db:5432/registry"),
    ("postgresql://comat:p%40ss@db/registry", "postgresql://comat:***@db/registry"),
    ("postgresql://comat:p@ss/w#rd@db/registry", "postgresql://comat:***@db/registry"),
    ("postgresql://db/registry?sslmode=require&password=s3cret", "postgresql://db/registry?sslmode=require&password=***"),
    ("host=db dbname=registry password=s3cret", "host=db dbname=registry password=***"),
    ("s3://models/prod", "s3://models/prod"),
    ("sqlite:///srv/comat/index.sqlite", "sqlite:///srv/comat/index.sqlite"),
])
def test_redact_url(url: str, shown: str) -> None:
    assert redact_url(url) == shown
    assert "s3cret" not in redact_url(url) and "p@ss" not in redact_url(url)


def test_scrub_secrets_masks_a_password_wherever_a_message_repeats_it() -> None:
    url = "postgresql://comat:p%40ss@db/registry"
    text = f"connecting to {url} failed: password p@ss (p%40ss) refused"
    expected = "connecting to postgresql://comat:***@db/registry failed: password *** (***) refused"
    assert scrub_secrets(text, url) == expected


def test_the_default_stays_the_embedded_registry(tmp_path: Path) -> None:
    reg = open_registry(tmp_path / "home")
    assert isinstance(reg.index, SQLiteIndex) and isinstance(reg.blobs, LocalBlobStore)
    assert reg.index.path == tmp_path / "home" / "registry" / "index.sqlite"
    assert reg.blobs.root == tmp_path / "home" / "registry" / "blobs"
    assert sorted(os.listdir(tmp_path / "home")) == ["registry"]


def test_sqlite_and_file_urls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    reg = open_registry(tmp_path / "home", index=f"sqlite://{tmp_path}/i/index.sqlite", blobs=f"file://{tmp_path}/b")
    assert isinstance(reg.index, SQLiteIndex) and reg.index.path == tmp_path / "i" / "index.sqlite"
    assert isinstance(reg.blobs, LocalBlobStore) and reg.blobs.root == tmp_path / "b"
    monkeypatch.setenv("COMAT_BLOBS", f"file://{tmp_path}/env-blobs")
    from_env = open_registry(tmp_path / "home")
    assert isinstance(from_env.blobs, LocalBlobStore) and from_env.blobs.root == tmp_path / "env-blobs"
    assert isinstance(from_env.index, SQLiteIndex)
    assert from_env.index.path == tmp_path / "home" / "registry" / "index.sqlite"


def test_bad_urls_name_the_flag_or_variable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(InvalidRequest, match=r"^index: expected postgresql://") as exc:
        open_registry(tmp_path, index="mysql://comat:s3cret@db/registry")
    assert exc.value.field == "index" and "s3cret" not in str(exc.value) and "comat:***@db" in str(exc.value)
    monkeypatch.setenv("COMAT_BLOBS", "ftp://files/blobs")
    with pytest.raises(InvalidRequest, match=r"^COMAT_BLOBS: expected s3://BUCKET/PREFIX") as exc:
        open_registry(tmp_path)
    assert exc.value.field == "COMAT_BLOBS"
    with pytest.raises(InvalidRequest, match="blobs: expected s3://BUCKET/PREFIX"):
        open_registry(tmp_path, blobs="s3:///no-bucket")


def test_registry_unavailable_is_503_and_unavailable() -> None:
    from comat_wire.errors import error_named, error_with_code, row_of

    row = row_of(RegistryUnavailable("down"))
    assert (row.http, row.code, row.grpc) == (503, "registry_unavailable", "UNAVAILABLE")
    assert error_with_code("registry_unavailable") is RegistryUnavailable
    assert error_named("RegistryUnavailable") is RegistryUnavailable
    assert issubclass(RegistryUnavailable, RegistryError)


# -- the contract, on every backend --


def test_publish_alias_delete_and_gc(reg: Registry, registry_backend: Backend, tmp_path: Path) -> None:
    a, b, c = (make_artifact(tmp_path / n, seed) for n, seed in (("a", 0), ("b", 1), ("c", 2)))
    first = reg.publish(a, "m", aliases=["production"], tags={"data": "medium"}, metrics={"score": 1})
    assert (first.version, first.aliases, first.tags) == (1, ("production",), {"data": "medium"})
    assert first.metrics == {"score": 1.0, "val_loss": 1.5}
    second = reg.publish(b, "m")
    assert second.version == 2
    again = reg.publish(a, "m", aliases=["staging"], tags={"k": "v"})
    assert (again.version, again.aliases, again.tags) == (1, ("production", "staging"), {"data": "medium", "k": "v"})
    assert reg.publish(b, "copy").version == 1  # per name; the blobs are shared
    assert [(m.name, m.n_versions, m.latest_version, m.aliases) for m in reg.list_models()] == [
        ("copy", 1, 1, {}), ("m", 2, 2, {"production": 1, "staging": 1})]
    assert reg.resolve("m").version == 2
    reg.set_alias("m", "default", 1)
    assert reg.resolve("m").version == 1 and reg.remove_alias("m", "default") == 1
    assert reg.add_metrics("m:2", {"eval_return": 4770.5}).metrics == {"val_loss": 1.5, "eval_return": 4770.5}
    with pytest.raises(RegistryError, match="m@production, m@staging point"):
        reg.delete("m:1")
    with pytest.raises(ModelNotFound, match=r"model 'm' has no alias 'canary' \(aliases: production, staging\)"):
        reg.resolve("m@canary")
    reg.delete("m:2")
    assert reg.blobs.exists(reg.resolve("copy:1").weights_sha256)  # still used by copy:1
    reg.delete("copy:1")
    assert not reg.blobs.exists(second.weights_sha256) and not reg.blobs.exists(second.manifest_sha256)
    assert set(reg.blobs.list_blobs()) == {first.weights_sha256, first.manifest_sha256}  # b's went with copy:1
    assert reg.publish(c, "m").version == 3  # 2 is never reused
    orphan = reg.blobs.put_bytes(b"an orphan of an interrupted publish")
    assert reg.gc(older_than_s=3600) == [] and reg.blobs.exists(orphan)  # too young: a publish may be in flight
    assert orphan in reg.gc(older_than_s=0)
    assert set(reg.blobs.list_blobs()) == reg.index.referenced_blobs()
    assert reg.verify() == []


_STORE = textwrap.dedent(
    """
    import hashlib, json, os, sys, time
    from pathlib import Path
    from comat_core.registry import NewVersion, open_registry

    def store(reg, name, weights_path):
        \"""What Registry.publish stores after its checks: the blobs, then the version (its own loop).\"""
        weights_sha = hashlib.sha256(Path(weights_path).read_bytes()).hexdigest()
        manifest = json.dumps({"weights_sha256": weights_sha}).encode()
        new = NewVersion(name=name, weights_sha256=weights_sha, manifest_sha256=hashlib.sha256(manifest).hexdigest(),
                         weights_size=os.path.getsize(weights_path), created_at=time.time())
        reg.blobs.put_file(Path(weights_path), weights_sha)
        reg.blobs.put_bytes(manifest)
        present = lambda: reg.blobs.exists(new.weights_sha256) and reg.blobs.exists(new.manifest_sha256)
        return reg.index.record_version(new, present)[0]
    """
)
_PUBLISHER = _STORE + textwrap.dedent(
    """
    home, go, name, *files = sys.argv[1:]
    reg = open_registry(home)
    while not Path(go).exists():
        time.sleep(0.005)
    for path in files:
        print(store(reg, name, path).version)
    """
)


def weights_file(path: Path, seed: int, size: int = 4096) -> Path:
    """Bytes standing in for weights: the index and the blob store never look inside."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(hashlib.sha256(str(seed).encode()).digest() * (size // 32))
    return path


def test_concurrent_publishers_number_without_gaps(registry_backend: Backend, tmp_path: Path) -> None:
    go = tmp_path / "go"
    shared = weights_file(tmp_path / "shared", 999)
    procs = []
    for p in range(3):
        files = [str(weights_file(tmp_path / f"p{p}-{i}", 10 * p + i)) for i in range(4)] + [str(shared)]
        cmd = [sys.executable, "-c", _PUBLISHER, str(registry_backend.home), str(go), "m", *files]
        procs.append(subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    go.touch()
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in outs]
    reg = registry_backend.open()
    versions = reg.index.list_versions("m")
    assert [v.version for v in versions] == list(range(1, 14))  # 12 distinct + the shared one once
    assert len({v.weights_sha256 for v in versions}) == 13
    assert len({int(out.split()[-1]) for out, _ in outs}) == 1  # every publisher of the shared content got one version
    assert reg.index.check() == [] and reg.index.referenced_blobs() <= set(reg.blobs.list_blobs())


_CRASHER = _STORE + textwrap.dedent(
    """
    import signal, socket
    import comat_core.registry.local_blobs as lb
    home, weights, point = sys.argv[1:]
    reg = open_registry(home)
    size = os.path.getsize(weights)

    def die(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)

    if point == "mid-upload" and type(reg.blobs).__name__ == "LocalBlobStore":
        lb._CHUNK = 4096
        real_open = open

        class Dying:
            def __init__(self, fh):
                self.fh, self.n = fh, 0
            def read(self, n=-1):
                self.n += 1
                if self.n > 3:  # a few chunks are in the temporary file
                    die()
                return self.fh.read(n)
            def __enter__(self):
                return self
            def __exit__(self, *exc):
                return self.fh.__exit__(*exc)

        def dying_open(path, mode="r", *a, **k):
            fh = real_open(path, mode, *a, **k)
            return Dying(fh) if mode == "rb" else fh

        lb.open = dying_open
    elif point == "mid-upload":  # the S3 PUT: die once half the weights are on the wire
        real_sendall, sent = socket.socket.sendall, [0]
        def sendall(sock, data, *args):
            sent[0] += len(data)
            if sent[0] > size // 2:
                die()
            return real_sendall(sock, data, *args)
        socket.socket.sendall = sendall
    elif point == "after-blobs":  # the blobs are durable, the version not yet recorded
        reg.index.record_version = die
    elif point == "before-commit":  # the version row is written inside the transaction, not committed
        cls = type(reg.index)
        real_insert = cls._insert
        def insert_then_die(conn, new):
            real_insert(conn, new)
            die()
        cls._insert = staticmethod(insert_then_die)
    store(reg, "m", weights)
    """
)


@pytest.mark.parametrize("point", ["mid-upload", "after-blobs", "before-commit"])
def test_killed_publisher_leaves_no_visible_version(registry_backend: Backend, tmp_path: Path, point: str) -> None:
    reg = registry_backend.open()
    reg.publish(make_artifact(tmp_path / "first", 0), "m")
    weights = weights_file(tmp_path / "second", 1, size=4 << 20)  # a few MB: the kill falls mid-transfer
    proc = subprocess.run([sys.executable, "-c", _CRASHER, str(registry_backend.home), str(weights), point],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    assert reg.verify() == []
    assert [v.version for v in reg.versions("m")] == [1] and reg.resolve("m").version == 1
    reg.gc(older_than_s=0)
    assert set(reg.blobs.list_blobs()) == reg.index.referenced_blobs()
    assert registry_backend.stored_keys() == reg.index.referenced_blobs()  # no partial write left either
    assert reg.publish(make_artifact(tmp_path / "third", 2), "m").version == 2  # the killed publish took no number
    assert reg.verify() == []


_MOVER = ("import sys; from comat_core.registry import open_registry; "
          "open_registry(sys.argv[1]).set_alias('m', 'prod', 2)")


def test_alias_moves_are_seen_at_once_and_resolutions_cached_until_then(
    reg: Registry, registry_backend: Backend, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for seed in range(2):
        reg.publish(make_artifact(tmp_path / f"a{seed}", seed), "m", aliases=["prod"] if seed == 0 else ())
    reads: list[int] = []
    real = reg.index.get_version
    monkeypatch.setattr(reg.index, "get_version", lambda name, v: (reads.append(v), real(name, v))[1])
    assert [reg.resolve("m@prod").version for _ in range(5)] == [1] * 5 and reads == [1]
    other = subprocess.run([sys.executable, "-c", _MOVER, str(registry_backend.home)], capture_output=True,
                           text=True, cwd=REPO, timeout=60)
    assert other.returncode == 0, other.stderr
    assert reg.resolve("m@prod").version == 2 and reads == [1, 2]
    assert reg.set_alias("m", "prod", 1).version == 1
    weights = {v.version: v.weights_sha256 for v in reg.versions("m")}
    seen: list[tuple[int, str]] = []
    errors: list[BaseException] = []
    stop = threading.Event()

    def reader() -> None:
        while not stop.is_set():
            try:
                found = reg.resolve("m@prod")
                seen.append((found.version, reg.manifest(found.ref)["weights_sha256"]))
            except BaseException as exc:  # any failure is the test's failure
                errors.append(exc)

    readers = [threading.Thread(target=reader) for _ in range(2)]
    for t in readers:
        t.start()
    for i in range(30):
        reg.set_alias("m", "prod", 1 + i % 2)
    stop.set()
    for t in readers:
        t.join()
    assert not errors and seen and all(weights[v] == sha for v, sha in seen)


def test_verify_finds_a_corrupt_stored_blob(
    reg: Registry, registry_backend: Backend, tmp_path: Path
) -> None:
    found = reg.publish(make_artifact(tmp_path / "a"), "m")
    registry_backend.write_stored(found.weights_sha256, flipped(registry_backend.read_stored(found.weights_sha256)))
    problems = reg.verify()
    assert any(f"weights blob {found.weights_sha256} is corrupt" in p for p in problems), problems
    if registry_backend.s3 is not None:  # a replica whose cache has no copy fetches the corrupt object, and refuses it
        reg = Registry(reg.index, registry_backend.open(tmp_path / "other-replica").blobs, loader=fake_loader)
    with pytest.raises(ArtifactError, match=f"weights blob {found.weights_sha256} is corrupt"):
        reg.load("m")


@pytest.mark.parametrize("registry_backend", ["postgres+s3"], indirect=True)
def test_the_local_cache_serves_loads_and_refetches_a_corrupt_copy(registry_backend: Backend, tmp_path: Path) -> None:
    reg = registry_backend.open()
    found = reg.publish(make_artifact(tmp_path / "a"), "m")
    replica = tmp_path / "replica"

    def fresh() -> Registry:  # a replica's registry with an empty in-memory cache
        r = registry_backend.open(replica)
        r.loader = fake_loader
        return r

    first = fresh()
    assert first.load("m")["weights"] == (tmp_path / "a" / "model.safetensors").read_bytes()
    cached = replica / "blob-cache" / found.weights_sha256
    assert cached.is_file() and (replica / "blob-cache" / found.manifest_sha256).is_file()

    offline = fresh()  # a load after the first reads no object from the store
    offline.blobs.client = None  # type: ignore[attr-defined]
    assert offline.load("m")["weights"] == cached.read_bytes()

    cached.write_bytes(flipped(cached.read_bytes()))  # a copy that rotted on the replica's disk
    assert fresh().load("m")["weights"] == (tmp_path / "a" / "model.safetensors").read_bytes()
    assert hashlib.sha256(cached.read_bytes()).hexdigest() == found.weights_sha256  # fetched and replaced
    assert fresh().verify() == []


def test_the_blob_cache_is_bounded_and_least_recently_used_goes_first(tmp_path: Path) -> None:
    from comat_core.registry.s3_blobs import BlobCache

    cache = BlobCache(tmp_path / "cache", max_bytes=250)
    blobs = {n: bytes([n]) * 100 for n in range(4)}
    keys = {n: hashlib.sha256(data).hexdigest() for n, data in blobs.items()}
    for n in (0, 1):
        cache.put(keys[n], blobs[n])
        os.utime(cache.path(keys[n]), (1000.0 + n, 1000.0 + n))
    assert cache.get(keys[0]) == blobs[0]  # a hit: 0 is now the most recently used
    cache.put(keys[2], blobs[2])
    assert cache.get(keys[1]) is None and cache.get(keys[0]) == blobs[0] and cache.get(keys[2]) == blobs[2]
    assert cache.size() <= 250
    cache.put(keys[3], b"not the bytes of this key")  # re-hashed as written: nothing kept
    assert cache.get(keys[3]) is None
    cache.put(hashlib.sha256(b"x" * 300).hexdigest(), b"x" * 300)  # larger than the whole cache
    assert cache.size() <= 250 and not [n for n in os.listdir(cache.root) if n.startswith(".")]


@pytest.mark.parametrize("registry_backend", ["postgres+s3"], indirect=True)
def test_cli_with_index_and_blobs_flags(
    registry_backend: Backend, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from comat_core import cli

    monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", ("comat_core.cli.registry",))
    monkeypatch.delenv("COMAT_INDEX")
    monkeypatch.delenv("COMAT_BLOBS")
    flags = ["--index", str(registry_backend.index_url), "--blobs", str(registry_backend.blobs_url)]
    art = make_artifact(tmp_path / "art")
    assert cli.main(["registry", "publish", str(art), "--name", "m", "--alias", "prod", *flags]) == 0
    assert cli.main(["registry", "verify", *flags]) == 0
    out = capsys.readouterr().out
    assert "published m:1" in out and "registry OK: 1 version(s)" in out
    assert not (tmp_path / "home" / "registry").exists()  # nothing went to the embedded registry


# -- unreachable stores --


def test_an_unreachable_index_is_registry_unavailable(tmp_path: Path) -> None:
    url = f"postgresql://comat:s3cret-pw@127.0.0.1:{free_port()}/registry"
    started = time.monotonic()
    with pytest.raises(RegistryUnavailable, match=r"index postgresql://comat:\*\*\*@127\.0\.0\.1:\d+/registry cannot "
                       "be reached") as exc:
        open_registry(tmp_path, index=url)
    assert time.monotonic() - started < 5
    assert "s3cret-pw" not in str(exc.value) and exc.value.__cause__ is None


def test_refused_credentials_are_registry_unavailable_without_the_password(
    postgres_server: PostgresServer, tmp_path: Path
) -> None:
    url = postgres_server.url().replace(postgres_server.password, "wrong-pw-4711")
    with pytest.raises(RegistryUnavailable, match="password authentication failed") as exc:
        open_registry(tmp_path, index=url)
    assert "wrong-pw-4711" not in str(exc.value) and postgres_server.password not in str(exc.value)


def test_an_unreachable_blob_store_is_registry_unavailable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")
    for name, value in (("AWS_ACCESS_KEY_ID", "k"), ("AWS_SECRET_ACCESS_KEY", "s3cret-key"),
                        ("AWS_DEFAULT_REGION", "us-east-1"), ("AWS_CONFIG_FILE", os.devnull),
                        ("AWS_SHARED_CREDENTIALS_FILE", os.devnull)):
        monkeypatch.setenv(name, value)
    started = time.monotonic()
    with pytest.raises(RegistryUnavailable, match="the blob store s3://models/prod cannot be reached") as exc:
        open_registry(tmp_path, blobs="s3://models/prod")
    assert time.monotonic() - started < 9 and "s3cret-key" not in str(exc.value)


def test_a_missing_bucket_is_named(s3_env: S3Server, tmp_path: Path) -> None:
    with pytest.raises(RegistryError, match="there is no bucket 'no-such-bucket'"):
        open_registry(tmp_path, blobs="s3://no-such-bucket/prefix")


@pytest.fixture
def proxy(postgres_server: PostgresServer) -> Iterator[Gate]:
    p = Gate(("127.0.0.1", postgres_server.port))
    try:
        yield p
    finally:
        p.stop()


def test_an_index_that_goes_away_is_registry_unavailable(postgres_server: PostgresServer, proxy: Gate) -> None:
    from comat_core.registry.postgres_index import PostgresIndex

    url = postgres_server.create_database().replace(f":{postgres_server.port}/", f":{proxy.port}/")
    index = PostgresIndex(url, pool_timeout_s=2, connect_timeout_s=2)
    assert index.list_models() == [] and repr(index) == f"PostgresIndex({redact_url(url)!r})"
    proxy.stop()
    started = time.monotonic()
    for _ in range(2):  # the connection in hand fails, then no new one can be had
        with pytest.raises(RegistryUnavailable, match="cannot be reached") as exc:
            index.list_models()
        assert postgres_server.password not in str(exc.value) and "comat:***@" in str(exc.value)
    assert time.monotonic() - started < 8
    index.close()


def test_a_busy_pool_is_busy_not_unreachable_and_keeps_the_connections_in_use(
    postgres_server: PostgresServer, tmp_path: Path
) -> None:
    """More calls at once than the pool's connections: the one left waiting is told the index is busy (503,
    retry), and the connections the others hold are not closed under them, as they are for an index that is gone."""
    from comat_core.registry.postgres_index import PostgresIndex

    index = PostgresIndex(postgres_server.create_database(), max_connections=1, pool_timeout_s=0.5)
    reg = Registry(index, LocalBlobStore(tmp_path / "blobs"), loader=fake_loader)
    reg.publish(make_artifact(tmp_path / "a", seed=1), "m")
    with index._conn() as held:  # the pool's one connection, in use by another call
        for ask in (lambda: reg.resolve("m"), lambda: index.list_models()):
            with pytest.raises(RegistryBusy, match="all 1 connections of this process stayed busy") as exc:
                ask()
            assert isinstance(exc.value, RegistryUnavailable)  # reported as 503 / UNAVAILABLE
        assert reg.reachable()["index"] is not None
        assert held.execute("SELECT count(*) FROM versions").fetchone() == (1,)  # still open
    assert reg.resolve("m").version == 1 and reg.reachable() == {"index": None, "blobs": None}
    index.close()


def test_the_cli_reports_an_unreachable_index_without_the_password(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from comat_core import cli

    monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", ("comat_core.cli.registry",))
    url = f"postgresql://comat:s3cret-pw@127.0.0.1:{free_port()}/registry"
    assert cli.main(["registry", "list", "--index", url]) == 2
    err = capsys.readouterr().err
    assert err.startswith("comat: error: the registry index postgresql://comat:***@127.0.0.1:") and "s3cret" not in err


# -- migrations --


def test_migrations_apply_once_even_when_replicas_start_together(postgres_server: PostgresServer) -> None:
    import psycopg

    from comat_core.registry.postgres_index import PostgresIndex, migrations

    url = postgres_server.create_database()
    opened: list[PostgresIndex] = []
    errors: list[BaseException] = []

    def start() -> None:
        try:
            opened.append(PostgresIndex(url))
        except BaseException as exc:  # any failure is the test's failure
            errors.append(exc)

    threads = [threading.Thread(target=start) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    names = [m.name for m in migrations()]
    assert sorted((i.migrated for i in opened), key=len) == [[], [], [], names]
    with psycopg.connect(url) as conn:
        rows = conn.execute("SELECT version, name FROM schema_migrations ORDER BY version").fetchall()
    assert rows == [(m.number, m.name) for m in migrations()]
    assert PostgresIndex(url).migrated == [] and opened[0].check() == []
    for index in opened:
        index.close()


def test_an_edited_or_newer_schema_is_refused(postgres_server: PostgresServer) -> None:
    import psycopg

    from comat_core.registry.postgres_index import PostgresIndex

    url = postgres_server.create_database()
    PostgresIndex(url).close()
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("UPDATE schema_migrations SET sha256 = 'edited' WHERE version = 1")
    with pytest.raises(RegistryError, match="applied migrations must never be edited"):
        PostgresIndex(url)
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("UPDATE schema_migrations SET sha256 = %s WHERE version = 1",
                     (hashlib.sha256((REPO / "comat_core/registry/migrations/postgres/0001_initial.sql")
                                     .read_bytes()).hexdigest(),))
        conn.execute("INSERT INTO schema_migrations (version, name, sha256) VALUES (999, '0999_future.sql', 'x')")
    with pytest.raises(RegistryError, match="newer than this version of comat knows"):
        PostgresIndex(url)


def test_migration_files_ship_with_the_package() -> None:
    """Every migration is a file the package data of pyproject.toml names (so a wheel holds it)."""
    import tomllib

    from comat_core.registry.postgres_index import migrations

    data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    package = REPO / "comat_core" / "registry" / "migrations"
    shipped = {p.relative_to(package) for glob in data["comat_core.registry.migrations"] for p in package.glob(glob)}
    assert {Path("postgres") / m.name for m in migrations()} <= shipped and migrations()


# -- where the registry is opened --


def test_serve_settings_take_index_and_blobs_and_never_show_the_password(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.main import load_settings

    url = "postgresql://comat:s3cret-pw@db:5432/registry"
    settings = load_settings(["--index", url, "--blobs", "s3://models/prod"])
    assert (settings.index, settings.blobs) == (url, "s3://models/prod")
    dumped = json.dumps(settings.model_dump(mode="json"))  # what the startup log writes
    assert "s3cret-pw" not in dumped and "postgresql://comat:***@db:5432/registry" in dumped
    assert "s3cret-pw" not in repr(settings) and "s3cret-pw" not in str(settings)
    monkeypatch.setenv("COMAT_INDEX", url)
    assert load_settings([]).index == url


def test_eval_and_train_take_index_and_blobs() -> None:
    from comat_core.cli import build_parser
    from comat_eval.evaluate import build_parser as eval_parser

    args = eval_parser().parse_args(["--local", "--index", "sqlite:///x/index.sqlite", "--blobs", "s3://b/p"])
    assert (args.transport, args.index, args.blobs) == ("local", "sqlite:///x/index.sqlite", "s3://b/p")
    train = build_parser().parse_args(["train", "--dataset", "d.h5", "--out", "o", "--publish", "m",
                                       "--index", "postgresql://u@h/db", "--blobs", "s3://b/p"])
    assert (train.index, train.blobs) == ("postgresql://u@h/db", "s3://b/p")
