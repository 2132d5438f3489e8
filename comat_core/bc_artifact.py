"""BC-MLP artifacts: a directory with ``bc_mlp.safetensors`` (weights and normalization) and ``bc_mlp.json``
(format, sizes, env spec, training config and metrics); nothing is unpickled."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from comat_core.config import BCConfig, EnvSpec
from comat_core.errors import ArtifactError
from comat_core.model.bc_mlp import BCMLP

FORMAT = "comat.bc_mlp/1"
WEIGHTS = "bc_mlp.safetensors"
META = "bc_mlp.json"


def save_bc_mlp(
    out_dir: str | os.PathLike[str], model: BCMLP, spec: EnvSpec, config: BCConfig, metrics: dict[str, float],
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write the weights, then the JSON (last, so a complete JSON means a complete artifact)."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()}, str(out / WEIGHTS),
              metadata={"format": FORMAT})
    meta = {"format": FORMAT, "env": spec.to_dict(), "config": config.to_dict(), "metrics": metrics, **(extra or {})}
    (out / META).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return out



def load_bc_mlp(path: str | os.PathLike[str]) -> tuple[BCMLP, EnvSpec, dict[str, Any]]:
    """The network, env spec and JSON of the BC-MLP artifact at ``path``; :class:`ArtifactError` if unreadable."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    p = Path(path)
    try:
        meta = json.loads((p / META).read_text())
        tensors = load_file(str(p / WEIGHTS))
    except (OSError, json.JSONDecodeError, SafetensorError) as exc:
        raise ArtifactError(f"{p}: not a readable BC-MLP artifact ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise ArtifactError(f"{p / META}: expected format {FORMAT!r}, got {meta.get('format')!r}")
    spec, config = EnvSpec.from_dict(meta["env"]), BCConfig.from_dict(meta["config"])
    model = BCMLP(spec.n_agents, spec.obs_dim, spec.n_actions if spec.discrete else spec.act_dim,
                  config.hidden, config.layers, config.shared)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise ArtifactError(f"{p}: weights do not fit the config ({exc})") from exc
    return model, spec, meta
