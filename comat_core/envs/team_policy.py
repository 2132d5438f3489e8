"""A trained SMAX team: one categorical MLP shared by every agent, shipped as safetensors weights + JSON.

The file pair ``<map>-team.safetensors`` + ``<map>-team.json`` holds the actor of a MAPPO run
(:mod:`comat_lab.behaviour.train_smax`): every agent feeds its own observation through the same network and picks
among its legal actions. The JSON records the architecture, the map, how the team was trained and how often
it won. Nothing is unpickled and the forward is our own numpy, so a dataset built from the team needs no JAX
beyond SMAX itself.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comat_core.envs.policies import policies_dir
from comat_core.errors import ComatError

FORMAT = "comat.team_policy/1"


@dataclass
class TeamPolicy:
    """A parameter-shared categorical policy: ``layers`` are (weight (out, in), bias (out,)) pairs in torch's
    Linear layout, ReLU between them; the last pair gives each agent's action logits."""

    layers: list[tuple[np.ndarray, np.ndarray]]
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.layers:
            raise ComatError("a team policy needs at least one layer")
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in self.layers]
        for i, (w, b) in enumerate(self.layers):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ComatError(f"team policy layer {i}: weight {w.shape} and bias {b.shape} do not fit")
            if i and w.shape[1] != self.layers[i - 1][0].shape[0]:
                raise ComatError(f"team policy layer {i} takes {w.shape[1]} inputs, the layer before gives "
                                 f"{self.layers[i - 1][0].shape[0]}")

    @property
    def obs_dim(self) -> int:
        return int(self.layers[0][0].shape[1])

    @property
    def n_actions(self) -> int:
        return int(self.layers[-1][0].shape[0])

    def logits(self, obs: np.ndarray, legal: np.ndarray) -> np.ndarray:
        """(n_agents, n_actions) logits, illegal actions at -inf."""
        x = np.asarray(obs, np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ComatError(f"team policy: observations must be (n_agents, {self.obs_dim}), got {x.shape}")
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        legal = np.asarray(legal, bool)
        if legal.shape != x.shape or not legal.any(axis=1).all():
            raise ComatError(f"team policy: legal must be ({x.shape[0]}, {self.n_actions}) with a legal action "
                             "for every agent")
        return np.where(legal, x, -np.inf)

    def act(self, obs: np.ndarray, legal: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> np.ndarray:
        """One legal action per agent: sampled from the softmax, or its argmax when ``greedy``."""
        logits = self.logits(obs, legal)
        if greedy:
            return np.asarray(logits.argmax(axis=1), np.int64)
        z = logits - logits.max(axis=1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(axis=1, keepdims=True)
        u = rng.random((len(p), 1))
        return np.minimum((p.cumsum(axis=1) < u).sum(axis=1), self.n_actions - 1).astype(np.int64)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> tuple[Path, Path]:
        """Write ``path.safetensors`` and ``path.json``; returns both paths."""
        from safetensors.numpy import save_file

        base = Path(path)
        base.parent.mkdir(parents=True, exist_ok=True)
        tensors: dict[str, np.ndarray] = {}
        for i, (w, b) in enumerate(self.layers):
            # safetensors.numpy writes an array's buffer as if it were C-ordered: a transposed view would be
            # stored scrambled, so every tensor is made contiguous first.
            tensors[f"layers.{i}.weight"] = np.ascontiguousarray(w, np.float32)
            tensors[f"layers.{i}.bias"] = np.ascontiguousarray(b, np.float32)
        weights, meta = base.with_suffix(".safetensors"), base.with_suffix(".json")
        save_file(tensors, str(weights))
        meta.write_text(json.dumps({"format": FORMAT, "n_layers": len(self.layers), "activation": "relu",
                                    "info": self.info}, indent=2) + "\n")
        return weights, meta

    @classmethod
    def load(cls, path: str | Path) -> TeamPolicy:
        """Read a team written by :meth:`save` (``path`` with or without a suffix)."""
        from safetensors.numpy import load_file

        base = Path(path)
        meta_path, weights_path = base.with_suffix(".json"), base.with_suffix(".safetensors")
        if not meta_path.exists() or not weights_path.exists():
            raise ComatError(f"no team policy at {base} (needs {meta_path.name} and {weights_path.name})")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != FORMAT:
            raise ComatError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        tensors = load_file(str(weights_path))
        n = int(meta["n_layers"])
        try:
            layers = [(tensors[f"layers.{i}.weight"], tensors[f"layers.{i}.bias"]) for i in range(n)]
        except KeyError as exc:
            raise ComatError(f"{weights_path}: missing tensor {exc}") from exc
        return cls(layers, dict(meta.get("info", {})))


def team_path(map_name: str, level: str = "team") -> Path:
    """Where the shipped team for ``map_name`` lives (``level``: ``team`` for the final one, or a checkpoint's
    name such as ``medium`` / ``poor``)."""
    return policies_dir() / f"{map_name}-{level}"


def load_team(map_name: str, level: str = "team") -> TeamPolicy:
    path = team_path(map_name, level)
    if not path.with_suffix(".json").exists():
        raise ComatError(f"no trained SMAX team shipped for {map_name} ({level}); train one with "
                         f"python -m comat_lab.behaviour.train_smax --map {map_name}")
    return TeamPolicy.load(path)
