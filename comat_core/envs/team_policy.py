"""A trained SMAX team: one categorical network shared by every agent, shipped as safetensors weights + JSON.

The file pair ``<map>-team.safetensors`` + ``<map>-team.json`` holds the actor of a MAPPO run
(:mod:`comat_lab.behaviour.train_smax`): every agent feeds its own observation through the same network and picks
among its legal actions. The network is an MLP, or (a recurrent actor) layers, a GRU cell whose hidden state each
agent carries from step to step of a battle, and more layers. The JSON records the architecture, the map, how
the team was trained and how often it won. Nothing is unpickled and the forward is our own numpy, so a dataset
built from the team needs no JAX beyond SMAX itself.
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
RECURRENT_FORMAT = "comat.team_policy/2"
"""Written for a recurrent team, so that a reader that only knows MLP teams refuses it instead of misreading it."""
FORMATS = (FORMAT, RECURRENT_FORMAT)
GRU_TENSORS = ("w_ih", "w_hh", "b_ih", "b_hh")


def gru_cell(xp: Any, x: Any, h: Any, w_ih: Any, w_hh: Any, b_ih: Any, b_hh: Any) -> Any:
    """One step of torch.nn.GRUCell (weights (3h, in) and (3h, h), gates r, z, n) in the array module ``xp``:
    numpy for the shipped forward, jax.numpy for training and the jitted dataset build, so all three compute
    the same function."""
    i_r, i_z, i_n = xp.split(x @ w_ih.T + b_ih, 3, axis=-1)
    h_r, h_z, h_n = xp.split(h @ w_hh.T + b_hh, 3, axis=-1)
    r = 0.5 * (1.0 + xp.tanh(0.5 * (i_r + h_r)))  # sigmoid
    z = 0.5 * (1.0 + xp.tanh(0.5 * (i_z + h_z)))
    return (1.0 - z) * xp.tanh(i_n + r * h_n) + z * h


@dataclass
class TeamPolicy:
    """A parameter-shared categorical policy: ``layers`` are (weight (out, in), bias (out,)) pairs in torch's
    Linear layout, ReLU between them; the last pair gives each agent's action logits.

    A recurrent team also has ``gru``: (w_ih (3h, in), w_hh (3h, h), b_ih (3h,), b_hh (3h,)), torch.nn.GRUCell's
    layout (gates r, z, n), applied after the first ``gru_after`` layers (and their ReLU); the layers after it
    read its hidden state. Its forward needs the agents' hidden states: :meth:`initial_state` at the start of a
    battle, then :meth:`step` or :meth:`act_step`, which return the next ones.
    """

    layers: list[tuple[np.ndarray, np.ndarray]]
    info: dict[str, Any] = field(default_factory=dict)
    gru: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    gru_after: int = 1

    def __post_init__(self) -> None:
        if not self.layers:
            raise ComatError("a team policy needs at least one layer")
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in self.layers]
        if self.gru is not None:
            self.gru = tuple(np.asarray(x, np.float32) for x in self.gru)  # type: ignore[assignment]
            if not 1 <= self.gru_after < len(self.layers):
                raise ComatError(f"team policy: the GRU must sit between layers, got gru_after={self.gru_after} "
                                 f"with {len(self.layers)} layers")
        widths = self._widths()
        for i, (w, b) in enumerate(self.layers):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ComatError(f"team policy layer {i}: weight {w.shape} and bias {b.shape} do not fit")
            if i and w.shape[1] != widths[i]:
                raise ComatError(f"team policy layer {i} takes {w.shape[1]} inputs, the layer before gives "
                                 f"{widths[i]}")

    def _widths(self) -> list[int]:
        """The width each layer's input should have (checking the GRU's own shapes on the way)."""
        widths = [self.obs_dim] + [int(w.shape[0]) for w, _ in self.layers[:-1]]
        if self.gru is not None:
            w_ih, w_hh, b_ih, b_hh = self.gru
            h = self.hidden_size
            n_in = widths[self.gru_after]
            if w_ih.shape != (3 * h, n_in) or w_hh.shape != (3 * h, h) or b_ih.shape != (3 * h,) \
                    or b_hh.shape != (3 * h,):
                raise ComatError(f"team policy GRU: expected w_ih (3h, {n_in}), w_hh (3h, h), biases (3h,); got "
                                 f"{w_ih.shape}, {w_hh.shape}, {b_ih.shape}, {b_hh.shape}")
            widths[self.gru_after] = h
        return widths

    @property
    def recurrent(self) -> bool:
        return self.gru is not None

    @property
    def hidden_size(self) -> int:
        """Width of the GRU's hidden state (0 for an MLP team)."""
        return int(self.gru[1].shape[1]) if self.gru is not None else 0

    def initial_state(self, n_agents: int) -> np.ndarray:
        """The agents' hidden states at the start of a battle: zeros, (n_agents, hidden_size)."""
        return np.zeros((n_agents, self.hidden_size), np.float32)

    @property
    def obs_dim(self) -> int:
        return int(self.layers[0][0].shape[1])

    @property
    def n_actions(self) -> int:
        return int(self.layers[-1][0].shape[0])

    def step(self, obs: np.ndarray, legal: np.ndarray, state: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """(n_agents, n_actions) logits, illegal actions at -inf, and the agents' next hidden states (``state``
        None: a battle's first step)."""
        x = np.asarray(obs, np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ComatError(f"team policy: observations must be (n_agents, {self.obs_dim}), got {x.shape}")
        h = self.initial_state(len(x)) if state is None else np.asarray(state, np.float32)
        if h.shape != (len(x), self.hidden_size):
            raise ComatError(f"team policy: state must be ({len(x)}, {self.hidden_size}), got {h.shape}")
        for i, (w, b) in enumerate(self.layers):
            if self.gru is not None and i == self.gru_after:
                h = x = gru_cell(np, x, h, *self.gru)
            x = x @ w.T + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        legal = np.asarray(legal, bool)
        if legal.shape != x.shape or not legal.any(axis=1).all():
            raise ComatError(f"team policy: legal must be ({x.shape[0]}, {self.n_actions}) with a legal action "
                             "for every agent")
        return np.where(legal, x, -np.inf), h.astype(np.float32)

    def logits(self, obs: np.ndarray, legal: np.ndarray) -> np.ndarray:
        """(n_agents, n_actions) logits, illegal actions at -inf, of a team with no memory."""
        if self.recurrent:
            raise ComatError("a recurrent team policy needs its hidden state: call step() or act_step()")
        return self.step(obs, legal)[0]

    def act(self, obs: np.ndarray, legal: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> np.ndarray:
        """One legal action per agent of a team with no memory: sampled from the softmax, or its argmax when
        ``greedy``."""
        return self._choose(self.logits(obs, legal), rng, greedy)

    def act_step(self, obs: np.ndarray, legal: np.ndarray, rng: np.random.Generator, state: np.ndarray | None,
                 greedy: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """One legal action per agent and the agents' next hidden states (``state`` None at a battle's start)."""
        logits, state = self.step(obs, legal, state)
        return self._choose(logits, rng, greedy), state

    def _choose(self, logits: np.ndarray, rng: np.random.Generator, greedy: bool) -> np.ndarray:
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
        header: dict[str, Any] = {"format": FORMAT, "n_layers": len(self.layers), "activation": "relu"}
        if self.gru is not None:
            tensors.update({f"gru.{k}": np.ascontiguousarray(x, np.float32)
                            for k, x in zip(GRU_TENSORS, self.gru, strict=True)})
            header.update(format=RECURRENT_FORMAT, gru={"after_layer": self.gru_after, "hidden": self.hidden_size,
                                                        "cell": "torch.nn.GRUCell"})
        weights, meta = base.with_suffix(".safetensors"), base.with_suffix(".json")
        save_file(tensors, str(weights))
        meta.write_text(json.dumps({**header, "info": self.info}, indent=2) + "\n")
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
        if meta.get("format") not in FORMATS:
            raise ComatError(f"{meta_path}: format {meta.get('format')!r}, expected one of {FORMATS}")
        tensors = load_file(str(weights_path))
        n = int(meta["n_layers"])
        recurrent = meta["format"] == RECURRENT_FORMAT
        try:
            layers = [(tensors[f"layers.{i}.weight"], tensors[f"layers.{i}.bias"]) for i in range(n)]
            gru = tuple(tensors[f"gru.{k}"] for k in GRU_TENSORS) if recurrent else None
        except KeyError as exc:
            raise ComatError(f"{weights_path}: missing tensor {exc}") from exc
        after = int(meta["gru"]["after_layer"]) if recurrent else 1
        return cls(layers, dict(meta.get("info", {})), gru=gru, gru_after=after)  # type: ignore[arg-type]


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
