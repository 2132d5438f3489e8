"""Model artifacts: a directory with ``model.safetensors`` (weights) and ``manifest.json`` (everything else).

The manifest alone rebuilds the model: model config, tokenizer bins, env spec, the dataset's name and sha256,
the training config, metrics and library versions, plus the sha256 of the weights file. No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import safetensors.torch
import torch

from comat_core.config import EnvSpec, ModelConfig
from comat_core.data.dataset import library_versions
from comat_core.errors import ArtifactError
from comat_core.manifest import (
    FORMAT,
    MANIFEST_FILE,
    MAX_PARAMETERS,
    WEIGHTS_FILE,
    read_manifest,
    validate_manifest,
)
from comat_core.model import COMAT
from comat_core.tokenizer import Tokenizer
from comat_wire.models import ModelShape

__all__ = [
    "FORMAT",
    "MANIFEST_FILE",
    "MAX_PARAMETERS",
    "WEIGHTS_FILE",
    "LoadedModel",
    "load_artifact",
    "load_model_from_bytes",
    "read_manifest",
    "save_artifact",
    "validate_manifest",
]

log = logging.getLogger(__name__)


@dataclass
class LoadedModel:
    """A model ready to plan with: eval mode, on its device, with the tokenizer and env spec it was trained on.

    ``config`` is the network's: its ``obs_dim`` counts the observation *tokens*, fewer than an observation's
    values when the tokenizer drops constant columns; :attr:`obs_dim` is the length of the observations that
    requests carry.
    """

    model: COMAT
    tokenizer: Tokenizer
    env_spec: EnvSpec
    manifest: dict[str, Any]
    off_constant: int = field(default=0, compare=False)
    """Agent observations planned so far whose dropped (constant) columns held other values than the constants:
    planned as if they held them, the model having never seen those columns vary (:meth:`note_off_constant`)."""
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False, compare=False)

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @property
    def obs_dim(self) -> int:
        """Length of an observation vector in a request (the model may tokenize fewer of its columns)."""
        return self.tokenizer.obs_dim

    @property
    def shape(self) -> ModelShape:
        """The shapes a client builds its requests with."""
        return ModelShape.from_config({**self.config.to_dict(), "obs_dim": self.obs_dim}, self.env_spec.to_dict())

    def note_off_constant(self, n: int) -> None:
        """Count ``n`` agent observations whose dropped columns differed from their constants; the first time, log
        a warning naming the columns (they are ignored, not rejected)."""
        if n <= 0:
            return
        with self._lock:
            first = self.off_constant == 0
            self.off_constant += n
        if first:
            cols = self.tokenizer.dropped_columns
            log.warning(
                "%s: an observation differs from the training data's constant in dropped column(s) %s%s; the model "
                "never saw those columns vary and plans as if they held the constants (counted in off_constant)",
                self.env_spec.name, cols[:8].tolist(), "..." if len(cols) > 8 else "",
            )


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


def check_finite(tensors: Iterable[tuple[str, torch.Tensor]]) -> None:
    """Raise :class:`ArtifactError` naming the first tensor that holds a NaN or an infinity."""
    for name, tensor in tensors:
        finite = torch.isfinite(tensor)
        if not bool(finite.all()):
            n_nan = int(torch.isnan(tensor).sum())
            raise ArtifactError(
                f"the weights are not finite: tensor {name!r} holds {n_nan:,} NaN and "
                f"{int((~finite).sum()) - n_nan:,} infinite value(s) of {tensor.numel():,}"
            )


def _tokenizer(manifest: dict[str, Any]) -> Tokenizer:
    try:
        return Tokenizer.from_dict(manifest["tokenizer"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"invalid tokenizer ({exc})") from exc


def _check_tokenizer(tok: Tokenizer, config: ModelConfig) -> None:
    """The tokenizer makes the tokens the model reads: every agent, and the model's tokens per step (the kept
    observation columns, the action, reward and value)."""
    if tok.edges.shape[:2] != (config.n_agents, config.transition_dim):
        kept = f" ({tok.n_obs_tokens} of {tok.obs_dim} observation columns kept)" if tok.drops else ""
        raise ArtifactError(f"the tokenizer has {list(tok.edges.shape[:2])} (agents, columns){kept}, the model "
                            f"{[config.n_agents, config.transition_dim]}")
    if tok.act_dim != config.act_dim or tok.n_actions != (config.n_actions or 0):
        raise ArtifactError(f"the tokenizer's actions (act_dim {tok.act_dim}, n_actions {tok.n_actions}) are not the "
                            f"model's (act_dim {config.act_dim}, n_actions {config.n_actions or 0})")


def check_artifact(manifest: dict[str, Any], weights_path: str | os.PathLike[str]) -> None:
    """Check that an artifact can load: raise :class:`ArtifactError` naming why.

    The manifest is valid (:func:`~comat_core.manifest.validate_manifest`: finite, and a model of at most
    :data:`MAX_PARAMETERS`, counted before anything is built) and its env spec agrees with its model config;
    the weights parse as safetensors and hold exactly the tensors, shapes and a float dtype that the config
    implies, every value finite (each tensor read once, one at a time); the tokenizer covers every agent and
    column. The expected shapes come from the model built on torch's ``meta`` device, which allocates nothing.
    """
    validate_manifest(manifest)
    config = ModelConfig.from_dict(manifest["model_config"])
    spec = EnvSpec.from_dict(manifest["env_spec"])
    tok = _tokenizer(manifest)
    wrong = [f"{key} {mine} (env_spec) vs {theirs} (model_config)" for key, mine, theirs in (
        ("n_agents", spec.n_agents, config.n_agents), ("act_dim", spec.act_dim, config.act_dim),
        ("n_actions", spec.n_actions if spec.discrete else 0, config.n_actions or 0),
    ) if mine != theirs]
    if spec.obs_dim != tok.obs_dim:
        wrong.append(f"obs_dim {spec.obs_dim} (env_spec) vs {tok.obs_dim} (tokenizer)")
    if wrong:
        raise ArtifactError(f"the env spec disagrees with the model: {'; '.join(wrong)}")
    with torch.device("meta"):  # validate_manifest bounded the parameter count: this shape-only build is cheap
        expected = {k: tuple(v.shape) for k, v in COMAT(config).state_dict().items()}
    try:
        with safetensors.safe_open(str(weights_path), framework="pt") as f:
            got = {k: (tuple(f.get_slice(k).get_shape()), f.get_slice(k).get_dtype()) for k in f.keys()}  # noqa: SIM118
    except Exception as exc:  # safetensors raises its own error types for corrupt or truncated files
        raise ArtifactError(f"the weights are not a readable safetensors file ({exc})") from exc
    missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
    shapes = [f"{k}: {list(got[k][0])} where the config needs {list(expected[k])}"
              for k in sorted(set(expected) & set(got)) if got[k][0] != expected[k]]
    dtypes = sorted({d for _, d in got.values()} - {"F32", "BF16", "F16"})
    problems = ([f"missing {missing[:3]}"] if missing else []) + ([f"unexpected {extra[:3]}"] if extra else []) \
        + shapes[:3] + ([f"dtypes {dtypes} (expected floats)"] if dtypes else [])
    if problems:
        raise ArtifactError(f"the weights do not fit the model_config: {'; '.join(problems)}")
    _check_tokenizer(tok, config)
    try:
        with safetensors.safe_open(str(weights_path), framework="pt") as f:
            check_finite((k, f.get_tensor(k)) for k in f.keys())  # noqa: SIM118
    except ArtifactError:
        raise
    except Exception as exc:  # a header that lies about its data's extent
        raise ArtifactError(f"the weights are not a readable safetensors file ({exc})") from exc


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
    check_finite(state.items())  # also what a registry written before publish checked them holds
    model = COMAT(config)  # validate_manifest bounded its parameter count
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ArtifactError(f"weights do not fit the manifest's model_config ({exc})") from exc
    tokenizer = _tokenizer(manifest)
    _check_tokenizer(tokenizer, config)
    env_spec = EnvSpec.from_dict(manifest["env_spec"])
    if env_spec.obs_dim != tokenizer.obs_dim:
        raise ArtifactError(f"the env spec's obs_dim {env_spec.obs_dim} is not the tokenizer's {tokenizer.obs_dim}")
    model.to(device).eval()
    return LoadedModel(model=model, tokenizer=tokenizer, env_spec=env_spec, manifest=manifest)


def load_artifact(path: str | os.PathLike[str], device: str = "cpu") -> LoadedModel:
    """Load an artifact directory written by :func:`save_artifact`."""
    p = Path(path)
    manifest = read_manifest(p)
    weights = p / WEIGHTS_FILE
    if not weights.exists():
        raise ArtifactError(f"{p}: missing {WEIGHTS_FILE}")
    return load_model_from_bytes(manifest, weights.read_bytes(), device)
