"""Content-addressed blobs in an S3 bucket, ``s3://<bucket>/<prefix>/<sha256>``, with a bounded, verified local
cache on each replica.

**Client.** boto3: the AWS SDK itself, maintained by AWS, on every S3-compatible server (SeaweedFS, MinIO, Ceph,
R2, GCS's interoperability mode), and it reads the usual environment (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``, profiles, instance roles) exactly as the AWS command line does,
so a deployment configures the registry as it configures any other S3 tool. Its calls are blocking, as every
other store call of the registry is.

**Writes.** A blob is one ``PutObject`` of the whole file: S3 makes an object visible only once its upload is
complete, so a publisher killed mid-upload leaves nothing under the key, and there is no temporary object to
sweep. Each upload carries the blob's sha256 (``ChecksumSHA256``): the server refuses bytes that do not match it,
and keeps it, so a later publish of the same content skips the upload when the stored checksum is the key.
:meth:`S3BlobStore.sweep_partial` aborts multipart uploads left under the prefix (this store starts none; another
tool may have). One ``PutObject`` carries at most 5 GiB, far above any COMAT checkpoint.

**Local cache.** ``read`` serves a blob from ``<cache_dir>/<sha256>`` when it is there and still hashes to its
name; otherwise it downloads the object, and keeps a copy when the bytes hash to the key (written to a temporary
file, re-hashed, renamed into place, so a cached file is complete or absent). A cached file that no longer hashes
to its name is dropped and fetched again. The cache holds at most ``cache_max_bytes``; every hit touches the
file's modification time, and the least recently used files are evicted first. After the first load of a version
on a replica, loading it again reads no object from the store. ``exists``, ``list_blobs``, ``delete`` and
:meth:`S3BlobStore.read_stored` (what ``Registry.verify`` checks) always ask the store itself.

**Errors.** A store that cannot be reached (no server on the endpoint, timeouts, 5xx answers after the client's
retries) raises :class:`~comat_core.errors.RegistryUnavailable`; a missing bucket, refused credentials or a refused
upload raise :class:`~comat_core.errors.RegistryError` naming the bucket and prefix. No message shows a secret.
"""

from __future__ import annotations

import base64
import hashlib
import logging
import os
import tempfile
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import boto3
import botocore.exceptions
from botocore.config import Config

from comat_core.errors import ArtifactError, RegistryError, RegistryUnavailable
from comat_core.registry.backend import BlobStore
from comat_core.registry.local_blobs import _is_key, sha256_file

log = logging.getLogger("comat.registry")

_CHUNK = 1 << 20
_TMP_PREFIX = ".tmp-"
_MISSING = ("404", "NoSuchKey", "NotFound")


class _NotFound(Exception):
    """No object under the key asked for."""


def s3_client(endpoint_url: str | None = None) -> Any:
    """A boto3 S3 client configured from the environment; ``AWS_ENDPOINT_URL_S3`` or ``AWS_ENDPOINT_URL`` name a
    server other than AWS's (then addressed by path, ``endpoint/bucket/key``, which every compatible server
    understands). Bounded timeouts and retries, so an unreachable store fails in seconds."""
    endpoint = endpoint_url or os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None
    config = Config(
        connect_timeout=5,
        read_timeout=60,
        retries={"max_attempts": 3, "mode": "standard"},
        s3={"addressing_style": "path" if endpoint else "auto"},
        request_checksum_calculation="when_required",
        response_checksum_validation="when_required",
    )
    session = boto3.session.Session()
    region = session.region_name or "us-east-1"
    return session.client("s3", endpoint_url=endpoint, region_name=region, config=config)


class BlobCache:
    """A directory of verified blob copies named by their sha256, at most ``max_bytes`` in all (LRU by mtime).

    Shared safely by the threads and processes of one replica: files appear by rename, and a file that vanishes
    under a reader (evicted by another process) is a miss.
    """

    def __init__(self, root: Path, max_bytes: int) -> None:
        self.root = Path(root)
        self.max_bytes = max_bytes
        self.root.mkdir(parents=True, exist_ok=True)
        self._sweep_tmp(older_than_s=3600.0)

    def _sweep_tmp(self, older_than_s: float) -> None:
        cutoff = time.time() - older_than_s
        for entry in os.scandir(self.root):
            try:
                if entry.name.startswith(_TMP_PREFIX) and entry.stat().st_mtime <= cutoff:
                    Path(entry.path).unlink(missing_ok=True)
            except FileNotFoundError:
                pass

    def path(self, key: str) -> Path:
        """Where the copy of ``key`` lives (it may not exist)."""
        return self.root / key

    def get(self, key: str) -> bytes | None:
        """The cached bytes of ``key`` if present and intact (a hit marks it recently used), else None; a corrupt
        copy is removed."""
        target = self.path(key)
        try:
            data = target.read_bytes()
        except FileNotFoundError:
            return None
        if hashlib.sha256(data).hexdigest() != key:
            log.warning("dropping a corrupt cached blob", extra={"blob": key, "cache": str(self.root)})
            target.unlink(missing_ok=True)
            return None
        with suppress(FileNotFoundError):
            os.utime(target)
        return data

    def put(self, key: str, data: bytes) -> None:
        """Keep a copy of ``data`` under ``key`` if it hashes to it and fits, then evict down to the cap."""
        if self.max_bytes <= 0 or len(data) > self.max_bytes:
            return
        fd, tmp_name = tempfile.mkstemp(prefix=_TMP_PREFIX, dir=self.root)
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(data)
            self._commit(Path(tmp_name), key)
        finally:
            Path(tmp_name).unlink(missing_ok=True)

    def put_file(self, key: str, path: Path) -> None:
        """Keep a copy of the file ``path`` under ``key`` if it hashes to it and fits."""
        if self.max_bytes <= 0 or path.stat().st_size > self.max_bytes:
            return
        fd, tmp_name = tempfile.mkstemp(prefix=_TMP_PREFIX, dir=self.root)
        try:
            with os.fdopen(fd, "wb") as out, open(path, "rb") as src:
                while chunk := src.read(_CHUNK):
                    out.write(chunk)
            self._commit(Path(tmp_name), key)
        finally:
            Path(tmp_name).unlink(missing_ok=True)

    def _commit(self, tmp: Path, key: str) -> None:
        if sha256_file(tmp)[0] != key:  # re-hashed as written: a bad disk or a changed source keeps nothing
            return
        os.replace(tmp, self.path(key))
        self.evict(keep=key)

    def discard(self, keys: Iterable[str]) -> None:
        """Remove the copies of ``keys``."""
        for key in keys:
            self.path(key).unlink(missing_ok=True)

    def evict(self, keep: str | None = None) -> list[str]:
        """Remove least recently used copies until the cache holds at most ``max_bytes``; return their keys."""
        entries = []
        for entry in os.scandir(self.root):
            if not _is_key(entry.name):
                continue
            try:
                stat = entry.stat()
            except FileNotFoundError:
                continue
            entries.append((stat.st_mtime, entry.name, stat.st_size))
        total = sum(size for _, _, size in entries)
        removed = []
        for _, key, size in sorted(entries):
            if total <= self.max_bytes:
                break
            if key == keep:
                continue
            self.path(key).unlink(missing_ok=True)
            total -= size
            removed.append(key)
        return removed

    def size(self) -> int:
        """Bytes held now."""
        total = 0
        for entry in os.scandir(self.root):
            if _is_key(entry.name):
                with suppress(FileNotFoundError):
                    total += entry.stat().st_size
        return total


class S3BlobStore(BlobStore):
    """Blobs as objects ``<prefix>/<sha256>`` of one bucket, read through a local :class:`BlobCache`.

    ``cache_dir`` None or ``cache_max_bytes`` 0: no cache, every read downloads. ``client``: a boto3 S3 client
    (default :func:`s3_client`). The bucket must exist; it is checked here, once.
    """

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        *,
        cache_dir: Path | None = None,
        cache_max_bytes: int = 4 * 2**30,
        client: Any = None,
    ) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.shown = f"s3://{bucket}/{self.prefix}" if self.prefix else f"s3://{bucket}"
        self.client = client if client is not None else s3_client()
        self.cache = BlobCache(cache_dir, cache_max_bytes) if cache_dir is not None and cache_max_bytes > 0 else None
        with self._errors("open"):
            self.client.head_bucket(Bucket=bucket)

    def __repr__(self) -> str:
        return f"S3BlobStore({self.shown!r})"

    def object_key(self, key: str) -> str:
        """The object key of blob ``key``."""
        if not _is_key(key):
            raise ArtifactError(f"not a blob key (64 lowercase hex digits): {key!r}")
        return f"{self.prefix}/{key}" if self.prefix else key

    @contextmanager
    def _errors(self, what: str, missing_ok: bool = False) -> Iterator[None]:
        """Report the client's failures as comat's errors; with ``missing_ok``, a missing object raises
        :class:`_NotFound` for the caller to handle."""
        try:
            yield
        except (botocore.exceptions.EndpointConnectionError, botocore.exceptions.ConnectionClosedError,
                botocore.exceptions.ConnectTimeoutError, botocore.exceptions.ReadTimeoutError) as exc:
            raise RegistryUnavailable(f"the blob store {self.shown} cannot be reached ({what}): {exc}") from None
        except botocore.exceptions.NoCredentialsError:
            raise RegistryError(
                f"the blob store {self.shown} ({what}): no S3 credentials; set AWS_ACCESS_KEY_ID and "
                "AWS_SECRET_ACCESS_KEY (or an AWS profile)"
            ) from None
        except botocore.exceptions.ClientError as exc:
            error = exc.response.get("Error", {})
            code = str(error.get("Code", "?"))
            status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0)
            message = error.get("Message") or code
            if missing_ok and (status == 404 or code in _MISSING):
                raise _NotFound(code) from None
            if status >= 500 or code in ("SlowDown", "ServiceUnavailable", "InternalError"):
                raise RegistryUnavailable(
                    f"the blob store {self.shown} cannot serve ({what}): {code} {message}"
                ) from None
            if what == "open" and (status == 404 or code == "NoSuchBucket"):
                raise RegistryError(
                    f"the blob store {self.shown}: there is no bucket {self.bucket!r} (create it first)"
                ) from None
            raise RegistryError(f"the blob store {self.shown} refused {what}: {code} {message}") from None
        except botocore.exceptions.BotoCoreError as exc:
            raise RegistryUnavailable(f"the blob store {self.shown} ({what}): {exc}") from None

    # -- writes --

    def _stored_checksum(self, key: str) -> str | None:
        """The sha256 the store keeps for blob ``key`` (hex), or None when it has no such object or checksum."""
        try:
            with self._errors(f"head {key}", missing_ok=True):
                head = self.client.head_object(Bucket=self.bucket, Key=self.object_key(key), ChecksumMode="ENABLED")
        except _NotFound:
            return None
        checksum = head.get("ChecksumSHA256")
        if not checksum or "-" in checksum:  # a multipart object's checksum is of its parts, not of its bytes
            return None
        try:
            return base64.b64decode(checksum).hex()
        except ValueError:
            return None

    def _upload(self, key: str, body: Any) -> None:
        checksum = base64.b64encode(bytes.fromhex(key)).decode()
        with self._errors(f"upload of {key}"):
            self.client.put_object(Bucket=self.bucket, Key=self.object_key(key), Body=body, ChecksumSHA256=checksum)

    def put_file(self, path: Path, sha256: str | None = None) -> tuple[str, int]:
        """Upload a file as one object; skipped when the store already keeps this sha256 for its key. A
        ``sha256`` the caller gives is not recomputed here: the server refuses an upload whose bytes differ."""
        key, size = (sha256, path.stat().st_size) if sha256 is not None and _is_key(sha256) else sha256_file(path)
        if self._stored_checksum(key) != key:
            with open(path, "rb") as body:  # the server checks the bytes it gets against the checksum
                self._upload(key, body)
        if self.cache is not None:
            self.cache.put_file(key, path)
        return key, size

    def put_bytes(self, data: bytes) -> str:
        """Upload ``data`` as one object; skipped when the store already keeps this sha256 for its key."""
        key = hashlib.sha256(data).hexdigest()
        if self._stored_checksum(key) != key:
            self._upload(key, data)
        if self.cache is not None:
            self.cache.put(key, data)
        return key

    # -- reads --

    def read_stored(self, key: str) -> bytes:
        """The object's bytes, from the store itself (never the cache)."""
        try:
            with self._errors(f"read of {key}", missing_ok=True):
                response = self.client.get_object(Bucket=self.bucket, Key=self.object_key(key))
                return bytes(response["Body"].read())
        except _NotFound:
            raise ArtifactError(f"blob {key} is missing from {self.shown}") from None

    def read(self, key: str) -> bytes:
        """The blob's bytes: the cached copy when intact, else downloaded (and cached when they hash to ``key``)."""
        if self.cache is not None:
            self.object_key(key)  # refuse a malformed key before it names a file
            cached = self.cache.get(key)
            if cached is not None:
                return cached
        data = self.read_stored(key)
        if self.cache is not None and hashlib.sha256(data).hexdigest() == key:
            self.cache.put(key, data)
        return data

    def exists(self, key: str) -> bool:
        """Whether the store holds an object under the blob's key."""
        try:
            with self._errors(f"head {key}", missing_ok=True):
                self.client.head_object(Bucket=self.bucket, Key=self.object_key(key))
        except _NotFound:
            return False
        return True

    def delete(self, keys: Iterable[str]) -> None:
        """Delete objects (1000 per request); missing ones are ignored. The local copies go too."""
        keys = list(keys)
        names = [self.object_key(k) for k in keys]
        for start in range(0, len(names), 1000):
            batch = [{"Key": name} for name in names[start : start + 1000]]
            with self._errors("delete"):
                answer = self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True})
            failed = [e for e in answer.get("Errors", []) if e.get("Code") not in _MISSING]
            if failed:
                raise RegistryError(
                    f"the blob store {self.shown} refused to delete {len(failed)} object(s): "
                    f"{failed[0].get('Key')}: {failed[0].get('Code')} {failed[0].get('Message', '')}"
                )
        if self.cache is not None:
            self.cache.discard(keys)

    def list_blobs(self) -> dict[str, float]:
        """Every blob object under the prefix with its last modification time; other objects are skipped."""
        start = f"{self.prefix}/" if self.prefix else ""
        out: dict[str, float] = {}
        with self._errors("list"):
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=start):
                for obj in page.get("Contents", []):
                    name = obj["Key"][len(start) :]
                    if _is_key(name):
                        out[name] = obj["LastModified"].timestamp()
        return out

    def sweep_partial(self, older_than_s: float) -> list[str]:
        """Abort multipart uploads under the prefix started more than ``older_than_s`` seconds ago; return their
        object keys. (A single-object put is never partial: there is nothing else to sweep.)"""
        start = f"{self.prefix}/" if self.prefix else ""
        cutoff = time.time() - older_than_s
        removed = []
        with self._errors("sweep"):
            for page in self.client.get_paginator("list_multipart_uploads").paginate(Bucket=self.bucket, Prefix=start):
                for upload in page.get("Uploads", []) or []:
                    if upload["Initiated"].timestamp() <= cutoff:
                        self.client.abort_multipart_upload(
                            Bucket=self.bucket, Key=upload["Key"], UploadId=upload["UploadId"]
                        )
                        removed.append(upload["Key"])
        return removed
