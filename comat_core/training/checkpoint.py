"""Resumable training checkpoints: safetensors for tensors (weights, optimizer moments, RNG), JSON for the rest."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import safetensors.torch
import torch

from comat_core.artifact import write_atomic
from comat_core.config import ModelConfig, TrainConfig
from comat_core.errors import ArtifactError

_RESUMABLE_KEYS = ("batch_size", "seed", "rtg_discount", "value_target", "val_fraction", "ema_decay")


def save_checkpoint(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    step: int,
    history: list[dict[str, Any]],
    train_config: TrainConfig | None = None,
    ema: torch.nn.Module | None = None,
) -> None:
    """Write model, optimizer and RNG state for ``step`` (and the weights' moving average, if kept); the JSON is
    written last and marks completeness."""
    path.mkdir(parents=True, exist_ok=True)
    if ema is not None:
        write_atomic(path / "ema.safetensors", safetensors.torch.save(
            {k: v.detach().cpu().contiguous() for k, v in ema.state_dict().items()}))
    opt = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {"rng.torch": torch.get_rng_state()}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, state in opt["state"].items():
        for key, value in state.items():
            if torch.is_tensor(value):
                tensors[f"opt.{idx}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[key] = value
    write_atomic(
        path / "model.safetensors",
        safetensors.torch.save({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}),
    )
    write_atomic(path / "optimizer.safetensors", safetensors.torch.save(tensors))
    meta = {
        "step": step,
        "history": history,
        "param_groups": opt["param_groups"],
        "scalars": scalars,
        "model_config": model_config_dict(model),
        "train_config": train_config.to_dict() if train_config else None,
    }
    write_atomic(path / "state.json", json.dumps(meta).encode())


def load_checkpoint(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    model_config: ModelConfig,
    train_config: TrainConfig,
    ema: torch.nn.Module | None = None,
) -> tuple[int, list[dict[str, Any]]]:
    """Restore a checkpoint into ``model``, ``optimizer`` and ``ema``; returns ``(step, history)``."""
    state_file = path / "state.json"
    if not state_file.exists():
        raise ArtifactError(f"{path}: incomplete checkpoint (no state.json); delete it to start afresh")
    meta = json.loads(state_file.read_text())
    if meta["model_config"] != model_config.to_dict():
        raise ArtifactError(f"{path}: checkpoint was made with a different model config; use another --out")
    saved_train = meta.get("train_config") or {}
    changed = [k for k in _RESUMABLE_KEYS if k in saved_train and saved_train[k] != getattr(train_config, k)]
    if changed:
        raise ArtifactError(f"{path}: checkpoint was made with different {changed}; use another --out")
    device = next(model.parameters()).device
    model.load_state_dict(safetensors.torch.load_file(str(path / "model.safetensors"), device=str(device)))
    if ema is not None:
        source = path / ("ema.safetensors" if (path / "ema.safetensors").exists() else "model.safetensors")
        ema.load_state_dict(safetensors.torch.load_file(str(source), device=str(device)))
    tensors = safetensors.torch.load_file(str(path / "optimizer.safetensors"))
    torch.set_rng_state(tensors.pop("rng.torch"))
    opt_state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        _, idx, key = name.split(".", 2)
        opt_state.setdefault(int(idx), {})[key] = value.to(device) if key != "step" else value
    for idx, extra in meta["scalars"].items():
        opt_state.setdefault(int(idx), {}).update(extra)
    optimizer.load_state_dict({"state": opt_state, "param_groups": meta["param_groups"]})
    return int(meta["step"]), list(meta["history"])


def checkpoint_exists(path: str | os.PathLike[str]) -> bool:
    return (Path(path) / "state.json").exists()


def model_config_dict(model: torch.nn.Module) -> dict[str, Any]:
    config: ModelConfig = model.config  # type: ignore[assignment]
    return config.to_dict()
