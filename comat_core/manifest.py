"""The artifact manifest: file names, format tag and validation, without torch.

Kept apart from :mod:`comat_core.artifact` so that the registry can publish, resolve and verify artifacts
without importing torch; only loading a model needs it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from comat_core.config import EnvSpec, ModelConfig
from comat_core.errors import ArtifactError

WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"
FORMAT = "comat.artifact/1"
REQUIRED_KEYS = ("format", "model_config", "tokenizer", "env_spec", "weights_sha256")


def validate_manifest(manifest: Any, source: str = "manifest") -> dict[str, Any]:
    """Check a manifest's format, required keys, configs and weights hash; raise :class:`ArtifactError`."""
    if not isinstance(manifest, dict):
        raise ArtifactError(f"{source}: manifest must be a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != FORMAT:
        raise ArtifactError(
            f"{source}: unknown format {manifest.get('format')!r} (an unknown artifact format; "
            f"this version reads {FORMAT!r})"
        )
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise ArtifactError(f"{source}: manifest is missing key(s) {missing}")
    try:
        ModelConfig.from_dict(manifest["model_config"])
        EnvSpec.from_dict(manifest["env_spec"])
    except (TypeError, ValueError) as exc:
        raise ArtifactError(f"{source}: invalid model_config or env_spec ({exc})") from None
    sha = manifest["weights_sha256"]
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise ArtifactError(f"{source}: manifest field 'weights_sha256' must be 64 lowercase hex digits, got {sha!r}")
    return manifest


def parse_manifest(data: bytes, source: str) -> dict[str, Any]:
    """Decode manifest bytes and validate them."""
    try:
        manifest = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{source}: manifest is not valid JSON ({exc})") from None
    return validate_manifest(manifest, source)


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate the manifest of an artifact directory (or a manifest file)."""
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST_FILE
    if not p.exists():
        raise ArtifactError(f"{p}: no manifest; an artifact directory holds {WEIGHTS_FILE} and {MANIFEST_FILE}")
    return parse_manifest(p.read_bytes(), str(p))
