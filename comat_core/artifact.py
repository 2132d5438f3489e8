"""Model artifacts: a directory with ``model.safetensors`` (weights) and ``manifest.json`` (everything else).

The manifest alone rebuilds the model: model config, tokenizer bins, env spec, the dataset's name and sha256,
the training config, metrics and library versions, plus the sha256 of the weights file. No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import safetensors.torch
import torch

from comat_core.config import EnvSpec, ModelConfig
from comat_core.data.dataset import library_versions
from comat_core.errors import ArtifactError
from comat_core.manifest import FORMAT, MANIFEST_FILE, WEIGHTS_FILE, read_manifest, validate_manifest
from comat_core.model import COMAT
from comat_core.tokenizer import Tokenizer

__all__ = [
    "FORMAT",
    "MANIFEST_FILE",
    "WEIGHTS_FILE",
    "LoadedModel",
    "load_artifact",
    "load_model_from_bytes",
    "read_manifest",
    "save_artifact",
    "validate_manifest",
]


@dataclass
class LoadedModel:
    """A model ready to plan with: eval mode, on its device, with the tokenizer and env spec it was trained on."""

    model: COMAT
    tokenizer: Tokenizer
    env_spec: EnvSpec
    manifest: dict[str, Any]

    @property
    def config(self) -> ModelConfig:
        return self.model.config


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsync and rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def weights_bytes(model: torch.nn.Module) -> bytes:
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    return safetensors.torch.save(state)


def build_manifest(
    model: COMAT,
    tokenizer: Tokenizer,
    env_spec: EnvSpec,
    weights_sha256: str,
    dataset: dict[str, Any] | None = None,
    train_config: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "model_config": model.config.to_dict(),
        "tokenizer": tokenizer.to_dict(),
        "env_spec": env_spec.to_dict(),
        "dataset": dataset or {},
        "train_config": train_config or {},
        "metrics": metrics or {},
        "versions": library_versions(),
        "weights_sha256": weights_sha256,
    }


def save_artifact(
    out_dir: str | os.PathLike[str],
    model: COMAT,
    tokenizer: Tokenizer,
    env_spec: EnvSpec,
    *,
    dataset: dict[str, Any] | None = None,
    train_config: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
) -> Path:
    """Write weights, then the manifest (the manifest last, so a complete manifest means a complete artifact)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = weights_bytes(model)
    write_atomic(out / WEIGHTS_FILE, data)
    manifest = build_manifest(
        model, tokenizer, env_spec, hashlib.sha256(data).hexdigest(), dataset, train_config, metrics
    )
    write_atomic(out / MANIFEST_FILE, json.dumps(manifest, indent=1, sort_keys=True).encode())
    return out


def load_model_from_bytes(manifest: dict[str, Any], weights: bytes, device: str = "cpu") -> LoadedModel:
    """Rebuild a model from its manifest and weights bytes; the bytes must match ``weights_sha256``."""
    validate_manifest(manifest)
    digest = hashlib.sha256(weights).hexdigest()
    if digest != manifest["weights_sha256"]:
        raise ArtifactError(
            f"weights sha256 {digest[:12]}... does not match the manifest's {manifest['weights_sha256'][:12]}..."
        )
    config = ModelConfig.from_dict(manifest["model_config"])
    try:
        state = safetensors.torch.load(weights)
    except Exception as exc:  # safetensors raises its own error types for corrupt headers
        raise ArtifactError(f"weights are not a readable safetensors file ({exc})") from exc
    model = COMAT(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ArtifactError(f"weights do not fit the manifest's model_config ({exc})") from exc
    model.to(device).eval()
    return LoadedModel(
        model=model,
        tokenizer=Tokenizer.from_dict(manifest["tokenizer"]),
        env_spec=EnvSpec.from_dict(manifest["env_spec"]),
        manifest=manifest,
    )


def load_artifact(path: str | os.PathLike[str], device: str = "cpu") -> LoadedModel:
    """Load an artifact directory written by :func:`save_artifact`."""
    p = Path(path)
    manifest = read_manifest(p)
    weights = p / WEIGHTS_FILE
    if not weights.exists():
        raise ArtifactError(f"{p}: missing {WEIGHTS_FILE}")
    return load_model_from_bytes(manifest, weights.read_bytes(), device)
