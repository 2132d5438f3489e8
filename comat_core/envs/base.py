"""The one small multi-agent interface every adapter implements.

Observations are stacked in agent order, ``(n_agents, obs_dim)``; actions are ``(n_agents, act_dim)`` floats
for continuous tasks or ``(n_agents,)`` integers for discrete ones; the team shares one scalar reward.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, NamedTuple

import numpy as np

from comat_core.config import EnvSpec
from comat_core.errors import ComatError


class Step(NamedTuple):
    """What :meth:`MultiAgentEnv.step` returns."""

    observations: np.ndarray
    """(n_agents, obs_dim) float32, each agent's observation after the step."""
    reward: float
    """The team's shared reward."""
    terminated: bool
    truncated: bool
    info: dict[str, Any]


class MultiAgentEnv(ABC):
    """A cooperative multi-agent task with a shared reward."""

    spec: EnvSpec
    episode_limit: int
    """Most steps in one episode."""

    @abstractmethod
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; returns the observations (n_agents, obs_dim) float32."""

    @abstractmethod
    def step(self, actions: Any) -> Step:
        """Apply one action per agent (an array or a list in agent order)."""

    def legal_actions(self) -> np.ndarray | None:
        """(n_agents, n_actions) bool mask of the actions each agent may take now; None if continuous."""
        return None

    def state(self) -> np.ndarray | None:
        """The global state, if the task has one (float32 (state_dim,))."""
        return None

    def close(self) -> None:  # noqa: B027 (optional hook, most adapters have nothing to release)
        """Release the simulator."""

    def __enter__(self) -> MultiAgentEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def check_actions(self, actions: Any) -> np.ndarray:
        """Turn ``actions`` into the array this task expects, or raise ComatError quoting the shape it got."""
        spec = self.spec
        if spec.discrete:
            arr = np.asarray(actions)
            if arr.shape != (spec.n_agents,) or arr.dtype.kind not in "iu":
                raise ComatError(
                    f"{spec.name}: expected {spec.n_agents} integer actions, got shape {arr.shape}, dtype {arr.dtype}"
                )
            if arr.min() < 0 or arr.max() >= spec.n_actions:
                raise ComatError(f"{spec.name}: actions must lie in 0..{spec.n_actions - 1}, got {arr.tolist()}")
            return arr.astype(np.int64)
        arr = np.asarray(actions, dtype=np.float64)
        if arr.shape != (spec.n_agents, spec.act_dim):
            raise ComatError(
                f"{spec.name}: expected actions of shape ({spec.n_agents}, {spec.act_dim}), got {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ComatError(f"{spec.name}: actions must be finite, got {arr.tolist()}")
        return arr
