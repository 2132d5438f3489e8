"""The artifact manifest: file names, format tag and validation, without torch.

Kept apart from :mod:`comat_core.artifact` so that the registry can publish, resolve and verify artifacts
without importing torch; only loading a model needs it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from comat_core.config import EnvSpec, ModelConfig
from comat_core.errors import ArtifactError

WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"
FORMAT = "comat.artifact/1"
REQUIRED_KEYS = ("format", "model_config", "tokenizer", "env_spec", "weights_sha256")
MODEL_SECTIONS = ("model_config", "tokenizer", "env_spec", "train_config")
"""The sections whose numbers feed the model: every one must be finite wherever the manifest is read."""
MAX_DEPTH = 32
"""Deepest nesting a manifest may have; a real one nests 4 levels (``tokenizer.edges`` is a list of lists of
lists), and a deeper one is refused before anything walks it."""
MAX_PARAMETERS = 100_000_000
"""Largest model an artifact may hold (400 MB of fp32 weights): bounds what a load may allocate."""
MAX_AGENTS = 1024
"""Most agents a model may have (requests address agents 0..1023); checked before a config is built, since
building one makes the default adjacency, an entry per agent."""


def check_values(
    value: Any, path: str = "", source: str = "manifest", *, finite: bool = True, depth: int = 0
) -> None:
    """Raise :class:`ArtifactError` naming the path (``tokenizer.edges[0][3][5]``) of the first container nested
    deeper than :data:`MAX_DEPTH` levels or, with ``finite``, of the first NaN or infinite number.

    ``value`` is at ``path`` ("" for a whole manifest), ``depth`` levels below the manifest's top. Iterative, so
    no nesting can exhaust the interpreter's stack.
    """
    stack: list[tuple[Any, str, int]] = [(value, path, depth)]
    while stack:
        item, where, level = stack.pop()
        if isinstance(item, float):
            if finite and not math.isfinite(item):
                raise ArtifactError(f"{source}: {where or 'manifest'}: must be finite, got {item!r}")
            continue
        if isinstance(item, dict):
            children = [(child, f"{where}.{key}" if where else str(key)) for key, child in item.items()]
        elif isinstance(item, list | tuple):
            children = [(child, f"{where}[{i}]") for i, child in enumerate(item)]
        else:
            continue
        if children and level >= MAX_DEPTH:
            raise ArtifactError(f"{source}: {where or 'manifest'}: nested deeper than {MAX_DEPTH} levels")
        stack.extend((child, name, level + 1) for child, name in reversed(children))


def _linear(n_in: int, n_out: int) -> int:
    return n_in * n_out + n_out


def _mlp(d: int, out: int) -> int:
    return _linear(d, 4 * d) + _linear(4 * d, out or d)


def parameter_count(config: ModelConfig) -> int:
    """The number of weights ``COMAT(config)`` holds (its state dict), computed without building any tensor."""
    c, v, d = config.transition_dim, config.vocab_size, config.n_embd
    norm = 2 * d
    block = 2 * norm + _linear(d, 3 * d) + _linear(d, d) + _mlp(d, d)
    total = config.n_agents * c * v * d + config.block_size * d + config.n_layer * block + norm
    if config.context == "attention":
        total += config.context_len * config.n_adj * d + 2 * norm + _linear(d, d) + _linear(d, 2 * d) \
            + _linear(d, d) + _mlp(d, d)
    elif config.context == "mlp":
        total += norm + _mlp(d, config.n_adj * d)
    if config.context != "none" and config.n_adj > 0:  # the context aggregator
        total += 2 * norm + _linear(d, 3 * d) + _linear(d, 2 * d) + _linear(d, d)
    return total + norm + _linear(d, d) + c * d * v + c * v  # decoder and heads


def _check_agents(manifest: dict[str, Any], source: str) -> None:
    for section in ("model_config", "env_spec"):
        n_agents = manifest[section].get("n_agents") if isinstance(manifest[section], dict) else None
        if isinstance(n_agents, int) and not isinstance(n_agents, bool) and n_agents > MAX_AGENTS:
            raise ArtifactError(f"{source}: {section}.n_agents: at most {MAX_AGENTS}, got {n_agents:,}")


def validate_manifest(manifest: Any, source: str = "manifest") -> dict[str, Any]:
    """Check a manifest's format, required keys, configs and weights hash; raise :class:`ArtifactError`.

    The manifest nests at most :data:`MAX_DEPTH` levels, the numbers of its :data:`MODEL_SECTIONS` are finite,
    and its model has at most :data:`MAX_AGENTS` agents and :data:`MAX_PARAMETERS` parameters (counted, not
    built).
    """
    if not isinstance(manifest, dict):
        raise ArtifactError(f"{source}: manifest must be a JSON object, got {type(manifest).__name__}")
    for key, value in manifest.items():
        check_values(value, str(key), source, finite=key in MODEL_SECTIONS, depth=1)
    if manifest.get("format") != FORMAT:
        raise ArtifactError(
            f"{source}: unknown format {manifest.get('format')!r} (an unknown artifact format; "
            f"this version reads {FORMAT!r})"
        )
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise ArtifactError(f"{source}: manifest is missing key(s) {missing}")
    _check_agents(manifest, source)
    try:
        config = ModelConfig.from_dict(manifest["model_config"])
        EnvSpec.from_dict(manifest["env_spec"])
    except (TypeError, ValueError) as exc:
        raise ArtifactError(f"{source}: invalid model_config or env_spec ({exc})") from None
    n_params = parameter_count(config)
    if n_params > MAX_PARAMETERS:
        raise ArtifactError(f"{source}: the model_config asks for {n_params:,} parameters, at most {MAX_PARAMETERS:,}")
    sha = manifest["weights_sha256"]
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise ArtifactError(f"{source}: manifest field 'weights_sha256' must be 64 lowercase hex digits, got {sha!r}")
    return manifest


def parse_manifest(data: bytes, source: str) -> dict[str, Any]:
    """Decode manifest bytes and validate them (every manifest read from a file or a blob comes through here)."""
    try:
        manifest = json.loads(data.decode("utf-8"))
    except RecursionError:
        raise ArtifactError(f"{source}: manifest is nested too deeply to read (at most {MAX_DEPTH} levels)") from None
    except ValueError as exc:  # bad UTF-8, bad JSON, an integer too long to convert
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
