"""Per-agent quantile discretization (the Trajectory Transformer's scheme, with bins fitted per agent).

Every agent's step is ``transition_dim = obs_dim + act_dim + 2`` columns: observation, action, reward,
reward-to-go. Each continuous column of each agent gets its own ``n_bins`` quantile bins, so agents with
different observation ranges are each covered evenly. A discrete action keeps its own vocabulary: its token is
the action index.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

FORMAT = "comat.tokenizer/1"


@dataclass
class Tokenizer:
    """Quantile bin edges per agent and column, shape (n_agents, transition_dim, n_bins + 1)."""

    edges: np.ndarray
    obs_dim: int
    act_dim: int
    n_actions: int = 0

    def __post_init__(self) -> None:
        self.edges = np.asarray(self.edges, dtype=np.float64)
        if self.edges.ndim != 3 or self.edges.shape[1] != self.transition_dim or self.edges.shape[2] < 2:
            raise ValueError(
                f"edges: expected shape (n_agents, {self.transition_dim}, n_bins + 1), got {self.edges.shape}"
            )
        if np.any(np.diff(self.edges, axis=-1) < 0):
            raise ValueError("edges: bin edges must be non-decreasing along the last axis")
        self._centers = (self.edges[..., :-1] + self.edges[..., 1:]) / 2  # (A, C, n_bins)

    @property
    def n_agents(self) -> int:
        return int(self.edges.shape[0])

    @property
    def n_bins(self) -> int:
        return int(self.edges.shape[2] - 1)

    @property
    def transition_dim(self) -> int:
        return self.obs_dim + self.act_dim + 2

    @property
    def discrete(self) -> bool:
        return self.n_actions > 0

    @property
    def action_cols(self) -> slice:
        return slice(self.obs_dim, self.obs_dim + self.act_dim)

    @property
    def centers(self) -> np.ndarray:
        """Bin centres, shape (n_agents, transition_dim, n_bins): the value a token decodes to."""
        return self._centers

    @classmethod
    def fit(cls, columns: np.ndarray, obs_dim: int, act_dim: int, n_bins: int = 100, n_actions: int = 0) -> Tokenizer:
        """Fit bins to ``columns`` of shape (N, n_agents, transition_dim), float.

        For a discrete action the action column is ignored (its tokens are the action indices).
        """
        if columns.ndim != 3 or columns.shape[2] != obs_dim + act_dim + 2:
            raise ValueError(f"columns: expected shape (N, n_agents, {obs_dim + act_dim + 2}), got {columns.shape}")
        if n_bins < 2:
            raise ValueError(f"n_bins must be >= 2, got {n_bins}")
        qs = np.linspace(0.0, 1.0, n_bins + 1)
        edges = np.quantile(columns.astype(np.float64), qs, axis=0)  # (n_bins + 1, A, C)
        edges = np.moveaxis(edges, 0, -1)  # (A, C, n_bins + 1)
        if n_actions:
            edges[:, obs_dim : obs_dim + act_dim] = np.arange(n_bins + 1, dtype=np.float64) - 0.5
        return cls(edges=np.ascontiguousarray(edges), obs_dim=obs_dim, act_dim=act_dim, n_actions=n_actions)

    def encode(self, columns: np.ndarray) -> np.ndarray:
        """Map (..., n_agents, transition_dim) values to int64 tokens in [0, n_bins).

        Values outside the fitted range go to the first or last bin; discrete actions pass through.
        """
        columns = np.asarray(columns)
        if columns.shape[-2:] != (self.n_agents, self.transition_dim):
            raise ValueError(
                f"columns: expected shape (..., {self.n_agents}, {self.transition_dim}), got {columns.shape}"
            )
        out = np.empty(columns.shape, dtype=np.int64)
        for a in range(self.n_agents):
            for c in range(self.transition_dim):
                out[..., a, c] = np.searchsorted(self.edges[a, c, 1:-1], columns[..., a, c], side="right")
        if self.discrete:
            acts = np.rint(columns[..., self.action_cols]).astype(np.int64)
            if acts.size and (acts.min() < 0 or acts.max() >= self.n_actions):
                raise ValueError(f"discrete actions must lie in [0, {self.n_actions}), got {acts.min()}..{acts.max()}")
            out[..., self.action_cols] = acts
        return out

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """Map (..., n_agents, transition_dim) tokens back to values (bin centres; discrete actions as is)."""
        tokens = np.asarray(tokens, dtype=np.int64)
        if tokens.shape[-2:] != (self.n_agents, self.transition_dim):
            raise ValueError(
                f"tokens: expected shape (..., {self.n_agents}, {self.transition_dim}), got {tokens.shape}"
            )
        clipped = np.clip(tokens, 0, self.n_bins - 1)
        agent = np.arange(self.n_agents)[:, None]
        col = np.arange(self.transition_dim)[None, :]
        out = self._centers[agent, col, clipped]
        if self.discrete:
            out[..., self.action_cols] = tokens[..., self.action_cols]
        return out

    def centers_tensor(self, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.as_tensor(self._centers, dtype=dtype, device=device)

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "n_actions": self.n_actions,
            "n_bins": self.n_bins,
            "edges": self.edges.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Tokenizer:
        if data.get("format") != FORMAT:
            raise ValueError(f"tokenizer: unknown format {data.get('format')!r}, expected {FORMAT!r}")
        edges = np.asarray(data["edges"], dtype=np.float64)
        if edges.shape[-1] != int(data["n_bins"]) + 1:
            raise ValueError(f"tokenizer: n_bins {data['n_bins']} does not match edges of shape {edges.shape}")
        return cls(
            edges=edges,
            obs_dim=int(data["obs_dim"]),
            act_dim=int(data["act_dim"]),
            n_actions=int(data.get("n_actions", 0)),
        )


def dataset_columns(observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, rtg: np.ndarray) -> np.ndarray:
    """Stack a dataset's arrays into (N, n_agents, transition_dim) float columns."""
    n, a = observations.shape[:2]
    acts = actions[..., None] if actions.ndim == 2 else actions
    rew = np.broadcast_to(rewards[:, None, None], (n, a, 1))
    val = np.broadcast_to(rtg[:, None, None], (n, a, 1))
    return np.concatenate([observations, acts.astype(np.float64), rew, val], axis=-1)
