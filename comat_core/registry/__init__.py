"""Versioned model registry: an SQLite index plus content-addressed safetensors and JSON blobs.

``open_registry()`` opens the local registry under ``COMAT_HOME`` (default ``~/.comat``). References are
``name`` (the alias ``default`` if it exists, else the newest version), ``name:3`` and ``name@production``.
"""

from comat_core.registry.backend import BlobStore, IndexStore, ModelSummary, ModelVersion, NewVersion
from comat_core.registry.cache import ModelCache
from comat_core.registry.local_blobs import LocalBlobStore
from comat_core.registry.registry import Registry, default_home, open_registry, parse_manifest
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
    "open_registry",
    "parse_manifest",
    "parse_ref",
    "validate_name",
]
