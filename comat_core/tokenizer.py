"""Per-agent quantile discretization (the Trajectory Transformer's scheme, with bins fitted per agent).

Every agent's step is ``transition_dim = obs_dim + act_dim + 2`` columns: observation, action, reward,
reward-to-go. Each continuous column of each agent gets its own ``n_bins`` quantile bins, so agents with
different observation ranges are each covered evenly. A discrete action keeps its own vocabulary: its token is
the action index.

Observation columns that never vary over a dataset (unit-type one-hots on a map of one unit type, padding,
features that are always zero) carry nothing, so the tokenizer may drop them from the token sequence
(:func:`constant_obs_columns`, ``Tokenizer.fit(..., drop=...)``). A column is dropped only where it is constant
for every agent, each agent with its own constant, so every agent has the same number of tokens per step:
``token_dim = n_obs_tokens + act_dim + 2``. Encoding takes full columns and drops them; decoding restores them
with their constants, so everything outside the model still carries full observations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

FORMAT = "comat.tokenizer/1"
"""A tokenizer that tokenizes every observation column (and every one written before columns could be dropped)."""
FORMAT_DROPPED = "comat.tokenizer/2"
"""A tokenizer that drops constant observation columns: ``obs_kept`` and ``obs_constants`` say which and how."""


@dataclass
class Tokenizer:
    """Quantile bin edges per agent and token column, shape (n_agents, token_dim, n_bins + 1).

    ``obs_dim`` is the length of an observation (what datasets and requests carry); ``obs_kept`` the observation
    columns that become tokens, ascending (None: all of them); ``obs_constants`` (n_agents, obs_dim - n_kept) the
    value each agent's dropped columns hold, in ascending column order.
    """

    edges: np.ndarray
    obs_dim: int
    act_dim: int
    n_actions: int = 0
    obs_kept: np.ndarray | None = None
    obs_constants: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.edges = np.asarray(self.edges, dtype=np.float64)
        if self.obs_kept is not None:
            self._check_kept()
        if self.edges.ndim != 3 or self.edges.shape[1] != self.token_dim or self.edges.shape[2] < 2:
            raise ValueError(
                f"edges: expected shape (n_agents, {self.token_dim}, n_bins + 1), got {self.edges.shape}"
            )
        if np.any(np.diff(self.edges, axis=-1) < 0):
            raise ValueError("edges: bin edges must be non-decreasing along the last axis")
        self._centers = (self.edges[..., :-1] + self.edges[..., 1:]) / 2  # (A, token_dim, n_bins)
        if self.obs_kept is not None:
            n_dropped = self.obs_dim - len(self.obs_kept)
            consts = np.asarray(self.obs_constants if self.obs_constants is not None else (), dtype=np.float64)
            if consts.shape != (self.n_agents, n_dropped):
                raise ValueError(f"obs_constants: expected shape ({self.n_agents}, {n_dropped}) (agents, dropped "
                                 f"columns), got {consts.shape}")
            if not np.isfinite(consts).all():
                raise ValueError("obs_constants: values must be finite")
            self.obs_constants = consts
            self._dropped = np.setdiff1d(np.arange(self.obs_dim), self.obs_kept)
            # the data columns that become tokens: the kept observation columns, then actions, reward, value
            self._token_cols = np.concatenate([self.obs_kept, np.arange(self.obs_dim, self.transition_dim)])
        elif self.obs_constants is not None:
            raise ValueError("obs_constants: given without obs_kept")

    def _check_kept(self) -> None:
        kept = np.asarray(self.obs_kept)
        if kept.ndim != 1 or (kept.size and kept.dtype.kind not in "iu"):
            raise ValueError(f"obs_kept: expected a list of integer column indices, got {kept.dtype} {kept.shape}")
        kept = kept.astype(np.int64)
        if kept.size < 1:
            raise ValueError("obs_kept: at least one observation column must be kept")
        if kept.min() < 0 or kept.max() >= self.obs_dim or np.any(np.diff(kept) <= 0):
            raise ValueError(f"obs_kept: column indices must be ascending, distinct and in 0..{self.obs_dim - 1}")
        self.obs_kept = kept

    @property
    def n_agents(self) -> int:
        return int(self.edges.shape[0])

    @property
    def n_bins(self) -> int:
        return int(self.edges.shape[2] - 1)

    @property
    def transition_dim(self) -> int:
        """Columns of one agent's step in the data: observation, action, reward, reward-to-go."""
        return self.obs_dim + self.act_dim + 2

    @property
    def drops(self) -> bool:
        """Whether any observation column is dropped from the tokens."""
        return self.obs_kept is not None and len(self.obs_kept) < self.obs_dim

    @property
    def n_obs_tokens(self) -> int:
        """Observation tokens of one agent's step: the kept columns (the model's ``obs_dim``)."""
        return self.obs_dim if self.obs_kept is None else len(self.obs_kept)

    @property
    def token_dim(self) -> int:
        """Tokens of one agent's step (the model's ``transition_dim``)."""
        return self.n_obs_tokens + self.act_dim + 2

    @property
    def kept_columns(self) -> np.ndarray:
        """The observation columns that become tokens, ascending."""
        return np.arange(self.obs_dim) if self.obs_kept is None else self.obs_kept

    @property
    def dropped_columns(self) -> np.ndarray:
        """The observation columns dropped as constant, ascending (empty when none is)."""
        return np.zeros(0, np.int64) if self.obs_kept is None else self._dropped

    @property
    def discrete(self) -> bool:
        return self.n_actions > 0

    @property
    def action_cols(self) -> slice:
        """Where the action lies among a step's tokens."""
        return slice(self.n_obs_tokens, self.n_obs_tokens + self.act_dim)

    @property
    def centers(self) -> np.ndarray:
        """Bin centres, shape (n_agents, token_dim, n_bins): the value a token decodes to."""
        return self._centers

    @classmethod
    def fit(cls, columns: np.ndarray, obs_dim: int, act_dim: int, n_bins: int = 100, n_actions: int = 0,
            drop: bool | np.ndarray = False) -> Tokenizer:
        """Fit bins to ``columns`` of shape (N, n_agents, transition_dim), float.

        For a discrete action the action column is ignored (its tokens are the action indices). ``drop``: the
        observation columns to leave out of the tokens, a boolean mask (obs_dim,) of columns that are constant
        in ``columns`` for every agent (:func:`constant_obs_columns` finds them, perhaps over more rows than
        the bins are fitted to), or True to drop every such column of ``columns``; False keeps every column.
        """
        if columns.ndim != 3 or columns.shape[2] != obs_dim + act_dim + 2:
            raise ValueError(f"columns: expected shape (N, n_agents, {obs_dim + act_dim + 2}), got {columns.shape}")
        if n_bins < 2:
            raise ValueError(f"n_bins must be >= 2, got {n_bins}")
        kept: np.ndarray | None = None
        constants: np.ndarray | None = None
        if drop is not False:
            constant = constant_obs_columns(columns[..., :obs_dim])
            mask = constant if drop is True else np.asarray(drop)
            if mask.shape != (obs_dim,) or mask.dtype != bool:
                raise ValueError(f"drop: expected a boolean mask of shape ({obs_dim},), got {mask.dtype} {mask.shape}")
            varies = np.flatnonzero(mask & ~constant)
            if varies.size:
                raise ValueError(f"drop: observation column(s) {varies[:8].tolist()} vary in the fitted columns; "
                                 "only constant columns can be dropped")
            if not mask.any():  # nothing to drop: the plain tokenizer (and its format)
                return cls.fit(columns, obs_dim, act_dim, n_bins, n_actions)
            kept = np.flatnonzero(~mask)
            if kept.size == 0:  # the model needs one observation token: keep the first column
                kept = np.zeros(1, np.int64)
            dropped = np.setdiff1d(np.arange(obs_dim), kept)
            constants = columns[0][:, dropped].astype(np.float64)
            columns = np.concatenate([columns[..., kept], columns[..., obs_dim:]], axis=-1)
        n_obs = obs_dim if kept is None else len(kept)
        qs = np.linspace(0.0, 1.0, n_bins + 1)
        edges = np.quantile(columns.astype(np.float64), qs, axis=0)  # (n_bins + 1, A, C)
        edges = np.moveaxis(edges, 0, -1)  # (A, C, n_bins + 1)
        if n_actions:
            edges[:, n_obs : n_obs + act_dim] = np.arange(n_bins + 1, dtype=np.float64) - 0.5
        return cls(edges=np.ascontiguousarray(edges), obs_dim=obs_dim, act_dim=act_dim, n_actions=n_actions,
                   obs_kept=kept, obs_constants=constants)

    def select(self, columns: np.ndarray) -> np.ndarray:
        """(..., n_agents, transition_dim) full columns -> (..., n_agents, token_dim), the dropped ones left out
        (the same array when none is dropped)."""
        columns = np.asarray(columns)
        if columns.shape[-2:] != (self.n_agents, self.transition_dim):
            raise ValueError(
                f"columns: expected shape (..., {self.n_agents}, {self.transition_dim}), got {columns.shape}"
            )
        return columns[..., self._token_cols] if self.obs_kept is not None else columns

    def off_constant(self, observations: np.ndarray) -> np.ndarray:
        """(..., n_agents, obs_dim) observations -> (..., n_agents) bool: where a dropped column differs from its
        constant (the model never saw it vary, so the value is ignored)."""
        observations = np.asarray(observations)
        if not self.drops or self.obs_constants is None:
            return np.zeros(observations.shape[:-1], dtype=bool)
        return np.any(observations[..., self._dropped] != self.obs_constants, axis=-1)

    def encode(self, columns: np.ndarray) -> np.ndarray:
        """Map (..., n_agents, transition_dim) values to int64 tokens (..., n_agents, token_dim) in [0, n_bins).

        Values outside the fitted range go to the first or last bin; discrete actions pass through; dropped
        observation columns are left out, whatever they hold.
        """
        columns = self.select(columns)
        out = np.empty(columns.shape, dtype=np.int64)
        for a in range(self.n_agents):
            for c in range(self.token_dim):
                out[..., a, c] = np.searchsorted(self.edges[a, c, 1:-1], columns[..., a, c], side="right")
        if self.discrete:
            acts = np.rint(columns[..., self.action_cols]).astype(np.int64)
            if acts.size and (acts.min() < 0 or acts.max() >= self.n_actions):
                raise ValueError(f"discrete actions must lie in [0, {self.n_actions}), got {acts.min()}..{acts.max()}")
            out[..., self.action_cols] = acts
        return out

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """Map (..., n_agents, token_dim) tokens back to (..., n_agents, transition_dim) values: bin centres,
        discrete actions as is, dropped observation columns their constants."""
        tokens = np.asarray(tokens, dtype=np.int64)
        if tokens.shape[-2:] != (self.n_agents, self.token_dim):
            raise ValueError(
                f"tokens: expected shape (..., {self.n_agents}, {self.token_dim}), got {tokens.shape}"
            )
        clipped = np.clip(tokens, 0, self.n_bins - 1)
        agent = np.arange(self.n_agents)[:, None]
        col = np.arange(self.token_dim)[None, :]
        out = self._centers[agent, col, clipped]
        if self.discrete:
            out[..., self.action_cols] = tokens[..., self.action_cols]
        if self.obs_kept is None:
            return out
        full = np.empty((*out.shape[:-1], self.transition_dim), dtype=np.float64)
        full[..., self._token_cols] = out
        full[..., self._dropped] = self.obs_constants
        return full

    def centers_tensor(self, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.as_tensor(self._centers, dtype=dtype, device=device)

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "format": FORMAT,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "n_actions": self.n_actions,
            "n_bins": self.n_bins,
            "edges": self.edges.tolist(),
        }
        if self.obs_kept is not None and self.obs_constants is not None:
            out["format"] = FORMAT_DROPPED
            out["obs_kept"] = self.obs_kept.tolist()
            out["obs_constants"] = self.obs_constants.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Tokenizer:
        fmt = data.get("format")
        if fmt not in (FORMAT, FORMAT_DROPPED):
            raise ValueError(f"tokenizer: unknown format {fmt!r}, expected {FORMAT!r} or {FORMAT_DROPPED!r}")
        edges = np.asarray(data["edges"], dtype=np.float64)
        if edges.shape[-1] != int(data["n_bins"]) + 1:
            raise ValueError(f"tokenizer: n_bins {data['n_bins']} does not match edges of shape {edges.shape}")
        kept = constants = None
        if fmt == FORMAT_DROPPED:
            for key in ("obs_kept", "obs_constants"):
                if key not in data:
                    raise ValueError(f"tokenizer: format {FORMAT_DROPPED!r} needs {key!r}")
            kept = np.asarray(data["obs_kept"])
            constants = np.asarray(data["obs_constants"], dtype=np.float64)
        return cls(
            edges=edges,
            obs_dim=int(data["obs_dim"]),
            act_dim=int(data["act_dim"]),
            n_actions=int(data.get("n_actions", 0)),
            obs_kept=kept,
            obs_constants=constants,
        )


def constant_obs_columns(observations: np.ndarray) -> np.ndarray:
    """(N, n_agents, obs_dim) observations -> (obs_dim,) bool: the columns whose every value is the same within
    each agent's rows (agents may hold different constants), which a tokenizer may drop losslessly."""
    observations = np.asarray(observations)
    if observations.ndim != 3 or observations.shape[0] == 0:
        raise ValueError(f"observations: expected shape (N >= 1, n_agents, obs_dim), got {observations.shape}")
    return np.all(observations == observations[:1], axis=(0, 1))


def dataset_columns(observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, rtg: np.ndarray) -> np.ndarray:
    """Stack a dataset's arrays into (N, n_agents, transition_dim) float columns."""
    n, a = observations.shape[:2]
    acts = actions[..., None] if actions.ndim == 2 else actions
    rew = np.broadcast_to(rewards[:, None, None], (n, a, 1))
    val = np.broadcast_to(rtg[:, None, None], (n, a, 1))
    return np.concatenate([observations, acts.astype(np.float64), rew, val], axis=-1)
