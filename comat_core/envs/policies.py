"""Behaviour policies: a small numpy MLP forward over shipped safetensors weights and JSON statistics.

A policy file pair ``<name>.safetensors`` + ``<name>.json`` holds an MLP trained on the *single-agent* MuJoCo
task (stable-baselines3 PPO, see :mod:`comat_lab.behaviour.train_mujoco`). The JSON records the architecture,
the observation normalization (VecNormalize's running mean and variance, exported as plain numbers) and how
the policy was trained and how well it did. Nothing is unpickled: weights come from safetensors, statistics
from JSON, and the forward pass is our own.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from comat_core.errors import ComatError

FORMAT = "comat.behaviour_policy/1"
_ACTIVATIONS = ("relu", "tanh")


def policies_dir() -> Path:
    """The folder of policies shipped with the package."""
    return Path(str(resources.files("comat_core") / "assets" / "policies"))


@dataclass
class MLPPolicy:
    """A Gaussian MLP policy over normalized single-agent observations.

    ``layers`` are (weight (out, in), bias (out,)) pairs in torch's Linear layout; the last pair produces the
    action mean. ``log_std`` (act_dim,) is the state-independent log standard deviation of PPO's Gaussian.
    """

    layers: list[tuple[np.ndarray, np.ndarray]]
    log_std: np.ndarray
    obs_mean: np.ndarray
    obs_var: np.ndarray
    clip_obs: float = 10.0
    epsilon: float = 1e-8
    activation: str = "relu"
    action_low: float = -1.0
    action_high: float = 1.0
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.activation not in _ACTIVATIONS:
            raise ComatError(f"policy activation must be one of {_ACTIVATIONS}, got {self.activation!r}")
        if not self.layers:
            raise ComatError("a policy needs at least one layer")
        # float32 weights, as saved: the forward is then the same before and after a save/load round trip
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in self.layers]
        self.log_std = np.asarray(self.log_std, np.float32)
        for i, (w, b) in enumerate(self.layers):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ComatError(f"policy layer {i}: weight {w.shape} and bias {b.shape} do not fit")
            if i and w.shape[1] != self.layers[i - 1][0].shape[0]:
                raise ComatError(f"policy layer {i}: input {w.shape[1]} != previous output")
        if self.obs_mean.shape != (self.obs_dim,) or self.obs_var.shape != (self.obs_dim,):
            raise ComatError(
                f"policy normalization: expected obs_mean/obs_var of shape ({self.obs_dim},), "
                f"got {self.obs_mean.shape} and {self.obs_var.shape}"
            )
        if self.log_std.shape != (self.act_dim,):
            raise ComatError(f"policy log_std: expected shape ({self.act_dim},), got {self.log_std.shape}")

    @property
    def obs_dim(self) -> int:
        return int(self.layers[0][0].shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.layers[-1][0].shape[0])

    def mean_action(self, obs: np.ndarray) -> np.ndarray:
        """The Gaussian's mean for raw observations ``obs`` (..., obs_dim), before clipping to the bounds."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != self.obs_dim:
            raise ComatError(f"policy expects observations of size {self.obs_dim}, got shape {obs.shape}")
        x = (obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon)
        x = np.clip(x, -self.clip_obs, self.clip_obs).astype(np.float32)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0) if self.activation == "relu" else np.tanh(x)
        return x

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """An action (..., act_dim) in the bounds: the mean if ``rng`` is None, else a Gaussian sample."""
        mean = self.mean_action(obs)
        if rng is not None:
            mean = mean + np.exp(self.log_std) * rng.standard_normal(mean.shape).astype(np.float32)
        return np.clip(mean, self.action_low, self.action_high).astype(np.float32)

    # ------------------------------------------------------------------ files
    def save(self, stem: str | os.PathLike[str]) -> tuple[Path, Path]:
        """Write ``<stem>.safetensors`` and ``<stem>.json``; returns both paths."""
        from safetensors.numpy import save_file

        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        tensors = {"log_std": np.ascontiguousarray(self.log_std, dtype=np.float32)}
        for i, (w, b) in enumerate(self.layers):
            tensors[f"layers.{i}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
            tensors[f"layers.{i}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
        weights, meta_path = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
        save_file(tensors, str(weights), metadata={"format": FORMAT})
        meta = {
            "format": FORMAT,
            "n_layers": len(self.layers),
            "activation": self.activation,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "obs_mean": [float(v) for v in self.obs_mean],
            "obs_var": [float(v) for v in self.obs_var],
            "clip_obs": self.clip_obs,
            "epsilon": self.epsilon,
            "action_low": self.action_low,
            "action_high": self.action_high,
            "info": self.info,
        }
        meta_path.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
        return weights, meta_path

    @classmethod
    def load(cls, stem: str | os.PathLike[str]) -> MLPPolicy:
        """Read ``<stem>.safetensors`` + ``<stem>.json``; raise ComatError naming what is wrong."""
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        stem = Path(stem)
        weights, meta_path = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
        for path in (weights, meta_path):
            if not path.exists():
                raise ComatError(f"behaviour policy file {path} does not exist")
        try:
            meta = json.loads(meta_path.read_text())
            tensors = load_file(str(weights))
        except (json.JSONDecodeError, SafetensorError, OSError) as exc:
            raise ComatError(f"behaviour policy {stem}: unreadable file ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ComatError(f"{meta_path}: expected format {FORMAT!r}")
        try:
            layers = [
                (tensors[f"layers.{i}.weight"], tensors[f"layers.{i}.bias"]) for i in range(int(meta["n_layers"]))
            ]
            return cls(
                layers=layers,
                log_std=tensors["log_std"],
                obs_mean=np.asarray(meta["obs_mean"], dtype=np.float64),
                obs_var=np.asarray(meta["obs_var"], dtype=np.float64),
                clip_obs=float(meta["clip_obs"]),
                epsilon=float(meta["epsilon"]),
                activation=str(meta["activation"]),
                action_low=float(meta["action_low"]),
                action_high=float(meta["action_high"]),
                info=dict(meta.get("info", {})),
            )
        except KeyError as exc:
            raise ComatError(f"behaviour policy {stem}: missing entry {exc}") from exc


def shipped_policies() -> list[str]:
    """Names (``<env>-<quality>``) of the policies shipped with the package."""
    folder = policies_dir()
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.safetensors") if _is_policy(p.with_suffix(".json")))


def _is_policy(meta: Path) -> bool:
    """Whether ``meta`` is a behaviour policy's JSON (the folder also holds the SMAX teams, another format)."""
    try:
        return bool(json.loads(meta.read_text()).get("format") == FORMAT)
    except (OSError, ValueError):
        return False


def load_shipped_policy(name: str) -> MLPPolicy:
    """Load the shipped policy ``name`` (for example ``2-halfcheetah-medium``)."""
    available = shipped_policies()
    if name not in available:
        raise ComatError(f"no shipped behaviour policy {name!r}; available: {available}")
    return MLPPolicy.load(policies_dir() / name)
