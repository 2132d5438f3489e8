"""Versioned model registry: an index (SQLite, or PostgreSQL shared by replicas) plus content-addressed
safetensors and JSON blobs (a directory, or an S3 bucket with a local cache).

``open_registry()`` opens the registry the URLs ``COMAT_INDEX`` and ``COMAT_BLOBS`` name, by default the local one
under ``COMAT_HOME`` (default ``~/.comat``). References are ``name`` (the alias ``default`` if it exists, else the
newest version), ``name:3`` and ``name@production``.
"""

from comat_core.registry.backend import BlobStore, IndexStore, ModelSummary, ModelVersion, NewVersion
from comat_core.registry.cache import ModelCache
from comat_core.registry.local_blobs import LocalBlobStore
from comat_core.registry.registry import (
    Registry,
    default_home,
    open_blobs,
    open_index,
    open_registry,
    parse_manifest,
    redact_url,
)
from comat_core.registry.sqlite_index import SQLiteIndex
from comat_wire.models import DEFAULT_ALIAS, ModelRef, parse_ref, validate_name

__all__ = [
    "DEFAULT_ALIAS",
    "BlobStore",
    "IndexStore",
    "LocalBlobStore",
    "ModelCache",
    "ModelRef",
    "ModelSummary",
    "ModelVersion",
    "NewVersion",
    "Registry",
    "SQLiteIndex",
    "default_home",
    "open_blobs",
    "open_index",
    "open_registry",
    "parse_manifest",
    "parse_ref",
    "redact_url",
    "validate_name",
]
