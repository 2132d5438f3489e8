"""The model registry: publish artifacts as immutable numbered versions, resolve references, load models.

Storage goes through an :class:`~comat_core.registry.backend.IndexStore` and a
:class:`~comat_core.registry.backend.BlobStore`; :func:`open_registry` builds them from URLs (``COMAT_INDEX``,
``COMAT_BLOBS``), by default the embedded SQLite file plus a blob directory under ``COMAT_HOME``. Weights are
safetensors and metadata is JSON: nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, unquote, urlencode, urlsplit

from comat_core.errors import (
    ArtifactError,
    ComatError,
    InvalidRequest,
    ModelNotFound,
    RegistryBusy,
    RegistryError,
    RegistryUnavailable,
)
from comat_core.manifest import MANIFEST_FILE, WEIGHTS_FILE, check_values, parse_manifest
from comat_core.registry.backend import (
    BlobsMissing,
    BlobStore,
    IndexStore,
    ModelSummary,
    ModelVersion,
    NewVersion,
)
from comat_core.registry.cache import ModelCache
from comat_core.registry.local_blobs import LocalBlobStore, sha256_file
from comat_core.registry.sqlite_index import SQLiteIndex
from comat_wire.models import MAX_VERSION, ModelRef, parse_ref, shown, target_version, validate_name

Loader = Callable[[dict[str, Any], bytes, str], Any]
"""Builds a loaded model from a verified manifest, the weights' bytes and a device name."""


def default_home() -> Path:
    """``COMAT_HOME`` if set, else ``~/.comat``."""
    env = os.environ.get("COMAT_HOME")
    return Path(env).expanduser() if env else Path.home() / ".comat"


INDEX_ENV = "COMAT_INDEX"
"""The environment variable :func:`open_registry` reads the index's URL from."""
BLOBS_ENV = "COMAT_BLOBS"
"""The environment variable :func:`open_registry` reads the blob store's URL from."""
BLOB_CACHE_ENV = "COMAT_BLOB_CACHE_BYTES"
"""The environment variable that caps the local cache of a remote blob store, in bytes (0: no cache)."""
DEFAULT_BLOB_CACHE_BYTES = 4 * 2**30

_SECRET_PARAMS = frozenset({"password", "passwd", "pwd", "secret", "token", "sslpassword", "access_key",
                            "secret_key", "secret_access_key", "session_token", "aws_secret_access_key"})


def _split_userinfo(url: str) -> tuple[str, str, str] | None:
    """``(scheme://, userinfo, rest)`` of a URL that has userinfo, else None.

    The userinfo ends at the last ``@`` before the query, so that a password holding an unescaped ``@``, ``/`` or
    ``#`` is still masked whole (and at the first ``@`` when a ``:`` precedes it but the ``@`` follows a ``?``);
    redacting too much is harmless, too little is not."""
    scheme, sep, rest = url.partition("://")
    if not sep or "@" not in rest:
        return None
    before_query = rest.split("?", 1)[0]
    if "@" in before_query:
        at = before_query.rindex("@")
    elif ":" in rest[: rest.index("@")]:
        at = rest.index("@")
    else:
        return None
    userinfo = rest[:at]
    if ":" not in userinfo and "@" not in re.split(r"[/?#]", rest, maxsplit=1)[0]:
        return None  # an "@" in the path, and no password anywhere
    return scheme + sep, userinfo, rest[at + 1 :]


def redact_url(url: str) -> str:
    """``url`` with any password masked, fit for logs, metrics, errors and reprs:
    ``postgresql://user:***@host:5432/db``; secret query parameters (``?password=...``) become ``***`` too, and
    a libpq keyword string (``host=h password=p``) keeps its keywords with the password masked."""
    url = str(url)
    if "://" not in url:
        return re.sub(r"(?i)\b(password|sslpassword)\s*=\s*('(?:[^'\\]|\\.)*'|\S+)", r"\1=***", url)
    parts = _split_userinfo(url)
    if parts is not None:
        head, userinfo, rest = parts
        user, colon, _ = userinfo.partition(":")
        url = f"{head}{user}{':***' if colon else ''}@{rest}"
    base, question, query = url.partition("?")
    if not question:
        return url
    query, hash_mark, fragment = query.partition("#")
    pairs = [(k, "***" if k.lower() in _SECRET_PARAMS else v) for k, v in parse_qsl(query, keep_blank_values=True)]
    return f"{base}?{urlencode(pairs, safe='*:/')}{hash_mark}{fragment}"


def _secrets_of(url: str) -> set[str]:
    """The passwords and secret parameters a URL (or libpq keyword string) holds, as written and unescaped."""
    found: set[str] = set()
    if "://" not in url:
        found |= {m[1].strip("'") for m in re.finditer(r"(?i)\bpassword\s*=\s*('[^']*'|\S+)", url)}
    parts = _split_userinfo(url)
    if parts is not None and ":" in parts[1]:
        found.add(parts[1].partition(":")[2])
    if "?" in url:
        query = url.partition("?")[2].partition("#")[0]
        found |= {v for k, v in parse_qsl(query) if k.lower() in _SECRET_PARAMS}
    return {variant for secret in found if secret for variant in (secret, unquote(secret))}


def scrub_secrets(text: str, *urls: str) -> str:
    """``text`` (an error message from a driver, say) with every password of ``urls`` replaced by ``***`` and
    each URL itself redacted."""
    for url in urls:
        text = text.replace(url, redact_url(url))
        for secret in sorted(_secrets_of(url), key=len, reverse=True):
            text = text.replace(secret, "***")
    return text


def _chosen(value: str | None, env: str) -> tuple[str | None, str]:
    """The URL given (a flag or an argument), else the environment's; with where it came from, for errors."""
    if value is not None and str(value).strip():
        return str(value).strip(), env.lower().removeprefix("comat_")
    from_env = os.environ.get(env, "").strip()
    return (from_env or None), env


def _path_of(url: str, field: str) -> Path:
    parsed = urlsplit(url)
    if parsed.netloc not in ("", "localhost") or not parsed.path:
        raise InvalidRequest(f"{field}: expected {parsed.scheme}:///absolute/path, got {redact_url(url)!r}", field)
    return Path(unquote(parsed.path))


def open_index(url: str | None, home: Path, field: str = INDEX_ENV, timeout_s: float | None = None) -> IndexStore:
    """The index a URL names: ``postgresql://user:password@host:port/db`` (``postgres://`` too) or
    ``sqlite:///path/index.sqlite``; None: ``<home>/registry/index.sqlite``. ``timeout_s`` bounds how long a
    call waits to connect to a database index (and for a free connection) before ``RegistryUnavailable``
    (default: :class:`~comat_core.registry.postgres_index.PostgresIndex`'s)."""
    if url is None:
        return SQLiteIndex(home / "registry" / "index.sqlite")
    scheme = urlsplit(url).scheme.lower() if "://" in url else ""
    if scheme in ("postgresql", "postgres"):
        from comat_core.registry.postgres_index import PostgresIndex  # psycopg: only for this index

        if timeout_s is None:
            return PostgresIndex(url)
        return PostgresIndex(url, connect_timeout_s=timeout_s, pool_timeout_s=timeout_s)
    if scheme == "sqlite":
        return SQLiteIndex(_path_of(url, field))
    raise InvalidRequest(
        f"{field}: expected postgresql://USER:PASSWORD@HOST:PORT/DB or sqlite:///PATH, got {redact_url(url)!r}", field
    )


def open_blobs(url: str | None, home: Path, field: str = BLOBS_ENV) -> BlobStore:
    """The blob store a URL names: ``s3://bucket/prefix`` (endpoint and credentials from the usual AWS variables,
    with a local cache in ``<home>/blob-cache`` capped by ``COMAT_BLOB_CACHE_BYTES``) or ``file:///path``; None:
    ``<home>/registry/blobs``."""
    if url is None:
        return LocalBlobStore(home / "registry" / "blobs")
    scheme = urlsplit(url).scheme.lower() if "://" in url else ""
    if scheme == "s3":
        from comat_core.registry.s3_blobs import S3BlobStore  # boto3: only for this store

        parsed = urlsplit(url)
        if not parsed.netloc or "@" in parsed.netloc or parsed.query:
            raise InvalidRequest(f"{field}: expected s3://BUCKET/PREFIX, got {redact_url(url)!r}", field)
        raw = os.environ.get(BLOB_CACHE_ENV, "").strip()
        try:
            cache_bytes = int(raw) if raw else DEFAULT_BLOB_CACHE_BYTES
        except ValueError:
            raise InvalidRequest(f"{BLOB_CACHE_ENV}: expected a number of bytes, got {raw!r}", BLOB_CACHE_ENV) from None
        if cache_bytes < 0:
            raise InvalidRequest(f"{BLOB_CACHE_ENV}: expected 0 or more bytes, got {cache_bytes}", BLOB_CACHE_ENV)
        return S3BlobStore(parsed.netloc, parsed.path.strip("/"), cache_dir=home / "blob-cache",
                           cache_max_bytes=cache_bytes)
    if scheme == "file":
        return LocalBlobStore(_path_of(url, field))
    raise InvalidRequest(f"{field}: expected s3://BUCKET/PREFIX or file:///PATH, got {redact_url(url)!r}", field)


def open_registry(
    home: str | Path | None = None, cache_size: int = 8, *, index: str | None = None, blobs: str | None = None,
    index_timeout_s: float | None = None,
) -> Registry:
    """The registry whose index and blob store the URLs ``index`` and ``blobs`` name (each defaulting to the
    environment's ``COMAT_INDEX`` and ``COMAT_BLOBS``), created on first use.

    With neither given nor set, the local registry under ``home`` (default :func:`default_home`): the index is
    ``<home>/registry/index.sqlite`` and the blobs live in ``<home>/registry/blobs/<sha256>``. A shared index
    is ``postgresql://user:password@host:port/db`` and shared blobs ``s3://bucket/prefix``
    (:func:`open_index`, :func:`open_blobs`); a store that cannot be reached raises
    :class:`~comat_core.errors.RegistryUnavailable`, at the latest after ``index_timeout_s`` for a database
    index (:func:`open_index`).
    """
    root = Path(home).expanduser() if home is not None else default_home()
    index_url, index_field = _chosen(index, INDEX_ENV)
    blobs_url, blobs_field = _chosen(blobs, BLOBS_ENV)
    if index_url is None and blobs_url is None:
        root = root / "registry"
        return Registry(SQLiteIndex(root / "index.sqlite"), LocalBlobStore(root / "blobs"), cache_size=cache_size)
    return Registry(open_index(index_url, root, index_field, index_timeout_s), open_blobs(blobs_url, root, blobs_field),
                    cache_size=cache_size)


def _artifact_loader(manifest: dict[str, Any], weights: bytes, device: str) -> Any:
    from comat_core.artifact import load_model_from_bytes  # imported late: torch is only needed to load

    return load_model_from_bytes(manifest, weights, device=device)


def _check_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for key, value in metrics.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise InvalidRequest(
                f"metric {key!r} must be a finite number, got {value!r}", field=f"metrics.{key}"
            )
        out[str(key)] = float(value)
    return out


def _check_tags(tags: Mapping[str, Any]) -> dict[str, str]:
    for key, value in tags.items():
        validate_name(key, "tag key")
        if not isinstance(value, str):
            raise InvalidRequest(f"tag {key!r} must be a string, got {value!r}", field=f"tags.{key}")
    return dict(tags)


class Registry:
    """Versioned models by name, with aliases, tags, metrics and a loaded-model cache."""

    def __init__(
        self, index: IndexStore, blobs: BlobStore, loader: Loader | None = None, cache_size: int = 8
    ) -> None:
        self.index = index
        self.blobs = blobs
        self.loader: Loader = loader or _artifact_loader
        self.cache: ModelCache[Any] = ModelCache(cache_size)
        self._resolved = threading.local()  # per thread: {ref: version} while the index's generation holds

    # -- publishing --

    def publish(
        self,
        artifact_dir: str | Path,
        name: str,
        aliases: Iterable[str] = (),
        tags: Mapping[str, str] | None = None,
        metrics: Mapping[str, float] | None = None,
    ) -> ModelVersion:
        """Publish an artifact directory as the next version of ``name``.

        The blobs are written durably first, then the version and its ``aliases`` are recorded in one
        transaction. Re-publishing content identical to an existing version of ``name`` returns that version
        (with the given aliases, tags and metrics applied) instead of creating a new one. The version's
        metrics start as the manifest's ``metrics`` and are overridden by ``metrics``.

        Refused (nothing stored) unless the artifact can load: every number of the manifest finite, not only
        those the model reads, and every weight finite (:func:`~comat_core.artifact.check_artifact`).
        """
        validate_name(name)
        alias_list = tuple(validate_name(a, "alias") for a in aliases)
        weights_path, manifest_path = self._artifact_files(Path(artifact_dir))
        manifest_bytes = manifest_path.read_bytes()
        manifest = parse_manifest(manifest_bytes, str(manifest_path))
        check_values(manifest, source=str(manifest_path))  # what the registry stores and serves is finite JSON
        weights_sha, weights_size = sha256_file(weights_path)
        if weights_sha != manifest["weights_sha256"]:
            raise ArtifactError(
                f"{weights_path}: the weights hash to {weights_sha} "
                f"but the manifest says {manifest['weights_sha256']}"
            )
        from comat_core.artifact import check_artifact  # torch; only publishing and verify need it

        check_artifact(manifest, weights_path)  # an artifact that cannot load is never stored
        manifest_metrics = {
            k: v for k, v in (manifest.get("metrics") or {}).items() if isinstance(v, int | float)
        }
        new = NewVersion(
            name=name,
            weights_sha256=weights_sha,
            manifest_sha256=hashlib.sha256(manifest_bytes).hexdigest(),
            weights_size=weights_size,
            created_at=time.time(),
            aliases=alias_list,
            tags=_check_tags(tags or {}),
            metrics=_check_metrics({**manifest_metrics, **(metrics or {})}),
        )
        return self._record(new, weights_path, manifest_bytes)

    def _record(self, new: NewVersion, weights_path: Path, manifest_bytes: bytes) -> ModelVersion:
        def present() -> bool:
            return self.blobs.exists(new.weights_sha256) and self.blobs.exists(new.manifest_sha256)

        for _ in range(
            3
        ):  # a garbage collection may remove an orphaned identical blob between put and record
            self.blobs.put_file(weights_path, new.weights_sha256)
            self.blobs.put_bytes(manifest_bytes)
            try:
                return self.index.record_version(new, present)[0]
            except BlobsMissing:
                continue
        raise RegistryError(f"could not publish {new.name}: its blobs kept disappearing (concurrent gc?)")

    @staticmethod
    def _artifact_files(artifact_dir: Path) -> tuple[Path, Path]:
        if not artifact_dir.is_dir():
            raise ArtifactError(f"{artifact_dir}: not an artifact directory")
        weights, manifest = artifact_dir / WEIGHTS_FILE, artifact_dir / MANIFEST_FILE
        missing = [p.name for p in (weights, manifest) if not p.is_file()]
        if missing:
            raise ArtifactError(f"{artifact_dir}: missing {', '.join(missing)}")
        return weights, manifest

    # -- resolving --

    def resolve(self, ref: str | ModelRef) -> ModelVersion:
        """The version a reference names; ``ModelNotFound`` names what is missing.

        A bare name resolves through the alias ``default`` when it exists, else to the newest version. Answers
        are cached per reference until anything is committed to the index (an alias moved, a version published
        or deleted, here or by another process), so serving a plan costs one ``generation`` check, and a call
        that starts after a commit (an alias moved by any replica) answers what was committed.

        An unreachable index raises ``RegistryUnavailable`` and drops this process's connections to it
        (``IndexStore.close``), so the first call after it is back connects afresh; a busy one
        (``RegistryBusy``: every connection in use by this process's other calls) keeps them.
        """
        try:
            return self._resolve_cached(ref)
        except RegistryBusy:
            raise
        except RegistryUnavailable:
            self.index.close()
            raise

    def reachable(self) -> dict[str, str | None]:
        """Whether the index and the blob store answer now, for readiness probes: ``{"index": None, "blobs":
        None}`` when both do, else the message of the error each raised (its URL redacted)."""
        out: dict[str, str | None] = {}
        for name, store in (("index", self.index), ("blobs", self.blobs)):
            try:
                store.ping()
                out[name] = None
            except ComatError as exc:
                if name == "index" and isinstance(exc, RegistryUnavailable) and not isinstance(exc, RegistryBusy):
                    self.index.close()
                out[name] = str(exc) or type(exc).__name__
        return out

    def _resolve_cached(self, ref: str | ModelRef) -> ModelVersion:
        generation = self.index.generation()
        if generation is None:
            return self._resolve(parse_ref(ref))
        local = self._resolved
        if getattr(local, "generation", None) != generation:
            local.generation, local.refs = generation, {}
        key = ref if isinstance(ref, str) else str(ref)
        found: ModelVersion | None = local.refs.get(key)
        if found is None:
            found = local.refs[key] = self._resolve(parse_ref(ref))
        return found

    def _resolve(self, parsed: ModelRef) -> ModelVersion:
        for _ in range(3):  # an alias may move and its old target be deleted between the two reads
            version = self._target(parsed)
            found = self.index.get_version(parsed.name, version)
            if found is not None:
                return found
            if parsed.version is not None:
                break
        raise ModelNotFound(self._missing_version(parsed.name, version))

    def _target(self, ref: ModelRef) -> int:
        """The version number ``ref`` names by the rule of :func:`~comat_wire.models.target_version`, over the index."""
        target = target_version(ref, lambda alias: self.index.alias_target(ref.name, alias),
                                lambda: self.index.latest_version(ref.name))
        if target is not None:
            return target
        if ref.alias is not None:
            known = self._summary(ref.name).aliases
            hint = f" (aliases: {', '.join(sorted(known))})" if known else " (it has no aliases)"
            raise ModelNotFound(f"model {ref.name!r} has no alias {ref.alias!r}{hint}")
        raise ModelNotFound(f"no model named {ref.name!r}")

    def _summary(self, name: str) -> ModelSummary:
        for summary in self.index.list_models():
            if summary.name == name:
                return summary
        raise ModelNotFound(f"no model named {name!r}")

    def _missing_version(self, name: str, version: int) -> str:
        versions = [v.version for v in self.index.list_versions(name)]
        if not versions:
            return f"no model named {name!r}"
        listed = ", ".join(map(str, versions[-10:]))
        return f"model {name!r} has no version {version} (versions: {listed})"

    def list_models(self) -> list[ModelSummary]:
        """Every model with at least one version, by name."""
        return self.index.list_models()

    def versions(self, name: str) -> list[ModelVersion]:
        """The versions of ``name``, oldest first; ``ModelNotFound`` when it has none."""
        found = self.index.list_versions(validate_name(name))
        if not found:
            raise ModelNotFound(f"no model named {name!r}")
        return found

    # -- annotating --

    def set_alias(self, name: str, alias: str, version: int) -> ModelVersion:
        """Point ``name@alias`` at ``version`` atomically (creating the alias if needed)."""
        validate_name(name)
        validate_name(alias, "alias")
        if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= MAX_VERSION:
            raise InvalidRequest(f"version: an integer from 1 to {MAX_VERSION}, got {shown(version)}", "version")
        if self.index.get_version(name, version) is None:
            raise ModelNotFound(self._missing_version(name, version))
        self.index.set_alias(name, alias, version)
        return self.resolve(ModelRef(name, version=version))

    def remove_alias(self, name: str, alias: str) -> int:
        """Remove ``name@alias``; return the version it pointed to."""
        return self.index.remove_alias(validate_name(name), validate_name(alias, "alias"))

    def tag(self, ref: str | ModelRef, key: str, value: str) -> ModelVersion:
        """Set tag ``key`` to ``value`` on the version ``ref`` names."""
        found = self.resolve(ref)
        return self.index.update_annotations(found.name, found.version, _check_tags({key: value}), {})

    def add_metrics(self, ref: str | ModelRef, metrics: Mapping[str, float]) -> ModelVersion:
        """Merge ``metrics`` (for example evaluation returns) into the version ``ref`` names."""
        found = self.resolve(ref)
        return self.index.update_annotations(found.name, found.version, {}, _check_metrics(metrics))

    def delete(self, ref: str | ModelRef) -> None:
        """Delete an exact version ``name:N``; refused while an alias points to it.

        Blobs no other version uses are removed with it; the number is never reused.
        """
        parsed = parse_ref(ref)
        if parsed.version is None:
            raise RegistryError(f"delete needs an exact version NAME:VERSION, got {str(parsed)!r}")
        self.index.delete_version(parsed.name, parsed.version, self.blobs.delete)

    # -- reading and loading --

    def _read_verified(self, key: str, what: str, owner: str) -> bytes:
        data = self.blobs.read(key)
        actual = hashlib.sha256(data).hexdigest()
        if actual != key:
            raise ArtifactError(
                f"{owner}: the {what} blob {key} is corrupt (its bytes hash to {actual}); "
                "restore it from a copy of the artifact or delete this version"
            )
        return data

    def manifest(self, ref: str | ModelRef) -> dict[str, Any]:
        """The verified JSON manifest of the version ``ref`` names."""
        found = self.resolve(ref)
        data = self._read_verified(found.manifest_sha256, "manifest", found.ref)
        return parse_manifest(data, found.ref)

    def read_artifact(self, ref: str | ModelRef) -> tuple[ModelVersion, dict[str, Any], bytes]:
        """The version, its manifest and its weights' bytes, every hash verified."""
        found = self.resolve(ref)
        return (found, *self._read_version(found))

    def _read_version(self, found: ModelVersion) -> tuple[dict[str, Any], bytes]:
        manifest = parse_manifest(
            self._read_verified(found.manifest_sha256, "manifest", found.ref), found.ref
        )
        weights = self._read_verified(found.weights_sha256, "weights", found.ref)
        if manifest["weights_sha256"] != found.weights_sha256:
            raise ArtifactError(
                f"{found.ref}: manifest names weights {manifest['weights_sha256']}, "
                f"the index {found.weights_sha256}"
            )
        return manifest, weights

    def export(self, ref: str | ModelRef, dest: str | Path) -> Path:
        """Write the version back out as an artifact directory ``dest`` (created; must not hold one)."""
        found = self.resolve(ref)
        _, weights = self._read_version(found)
        out = Path(dest)
        out.mkdir(parents=True, exist_ok=True)
        if (out / WEIGHTS_FILE).exists() or (out / MANIFEST_FILE).exists():
            raise RegistryError(f"{out} already holds an artifact")
        (out / WEIGHTS_FILE).write_bytes(weights)
        (out / MANIFEST_FILE).write_bytes(self._read_verified(found.manifest_sha256, "manifest", found.ref))
        return out

    def load(self, ref: str | ModelRef, device: str = "cpu") -> Any:
        """The loaded model (``comat_core.artifact.LoadedModel``) for ``ref``, through the cache.

        The first load of some content on a device reads and verifies both blobs; later loads of any version
        with the same content are served from memory.
        """
        found = self.resolve(ref)

        def build() -> Any:
            manifest, weights = self._read_version(found)
            return self.loader(manifest, weights, device)

        return self.cache.get((found.content_key, device), build)

    # -- maintenance --

    def verify(self) -> list[str]:
        """Re-hash every blob a version uses, check that each version can load (its weights' header against its
        config and every weight finite, :func:`~comat_core.artifact.check_artifact`) and check the index; return
        the problems (empty when healthy).

        Leftovers of interrupted publishes (temporary files, unreferenced blobs) are not problems: they are
        invisible to readers and :meth:`gc` removes them.
        """
        problems = self.index.check()
        checked: dict[str, str | None] = {}
        for mv in self.index.list_versions():
            for key, what in ((mv.weights_sha256, "weights"), (mv.manifest_sha256, "manifest")):
                if key not in checked:
                    checked[key] = self._blob_problem(key, what)
                if checked[key] is not None:
                    problems.append(f"{mv.ref}: {checked[key]}")
            if checked[mv.manifest_sha256] is None:
                problems += self._manifest_problems(mv, weights_ok=checked[mv.weights_sha256] is None)
        return problems

    def _stored(self, key: str) -> bytes:
        """A blob's bytes as the store itself holds them: a store with a local cache is asked past it
        (``BlobStore.read_stored``), so ``verify`` checks what every replica would fetch."""
        return self.blobs.read_stored(key)

    def _blob_problem(self, key: str, what: str) -> str | None:
        if not self.blobs.exists(key):
            return f"{what} blob {key} is missing"
        actual = hashlib.sha256(self._stored(key)).hexdigest()
        return None if actual == key else f"{what} blob {key} is corrupt (its bytes hash to {actual})"

    def _manifest_problems(self, mv: ModelVersion, weights_ok: bool) -> list[str]:
        try:
            manifest = parse_manifest(self._stored(mv.manifest_sha256), mv.ref)
        except ArtifactError as exc:
            return [str(exc)]
        if manifest["weights_sha256"] != mv.weights_sha256:
            return [
                f"{mv.ref}: manifest names weights {manifest['weights_sha256']}, "
                    f"the index {mv.weights_sha256}"
            ]
        if not weights_ok:  # already reported
            return []
        import tempfile

        from comat_core.artifact import check_artifact

        with tempfile.TemporaryDirectory() as tmp:  # the blob store may not be files: check a copy
            weights = Path(tmp) / WEIGHTS_FILE
            weights.write_bytes(self._stored(mv.weights_sha256))
            try:
                check_artifact(manifest, weights)
            except ArtifactError as exc:
                return [f"{mv.ref}: cannot load: {exc}"]
        return []

    def gc(self, older_than_s: float = 3600.0) -> list[str]:
        """Remove unreferenced blobs and partial writes older than ``older_than_s``; return their names.

        The age limit keeps the blobs of a publish that is in flight (written, not yet recorded).
        """
        removed = self.blobs.sweep_partial(older_than_s)
        cutoff = time.time() - older_than_s

        def collect(referenced: set[str]) -> None:
            stale = [
                k for k, mtime in self.blobs.list_blobs().items() if k not in referenced and mtime <= cutoff
            ]
            self.blobs.delete(stale)
            removed.extend(stale)

        self.index.collect(collect)
        return removed
