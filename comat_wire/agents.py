"""One agent's view at plan time as every transport carries it, its own history, and the messages agents exchange."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

SEED_LIMIT = 2**62
"""Seeds are integers in ``[0, SEED_LIMIT)``."""


def step_seed(seed: int, t: int) -> int:
    """The seed of step ``t`` of an episode whose session seed is ``seed``.

    A pure function of both, so an episode planned step by step over per-agent streams draws the same actions
    as one planned with joint requests seeded ``step_seed(seed, t)``. The result is in ``[0, 2**62)``.
    """
    return (seed * 1_000_003 + t) % SEED_LIMIT


@dataclass
class AgentState:
    """One agent's view at plan time: its current observation and its own last h <= T_p steps."""

    observation: np.ndarray
    """(obs_dim,) float."""
    history_observations: np.ndarray
    """(h, obs_dim) float, oldest first."""
    history_actions: np.ndarray
    """(h, act_dim) float, or (h,) int for discrete actions."""
    history_rewards: np.ndarray
    """(h,) float, the team reward after each history step."""
    legal: np.ndarray | None = None
    """(n_actions,) bool for discrete actions: which actions may be taken now."""

    @classmethod
    def start(
        cls, observation: np.ndarray, legal: np.ndarray | None = None, discrete: bool = False, act_dim: int = 1
    ) -> AgentState:
        """An episode's first step: no history yet."""
        obs = np.asarray(observation, dtype=np.float32)
        acts = np.zeros((0,), np.int64) if discrete else np.zeros((0, act_dim), np.float32)
        return cls(obs, np.zeros((0, obs.shape[-1]), np.float32), acts, np.zeros((0,), np.float32), legal)


class AgentHistory:
    """One agent's own last ``context_len`` (observation, action, reward) steps, oldest first."""

    def __init__(self, context_len: int) -> None:
        self.steps: deque[tuple[np.ndarray, np.ndarray, float]] = deque(maxlen=context_len)

    def clear(self) -> None:
        self.steps.clear()

    def push(self, observation: np.ndarray, action: np.ndarray, reward: float) -> None:
        self.steps.append((np.asarray(observation), np.asarray(action), float(reward)))

    def state(self, observation: np.ndarray, act_shape: tuple[int, ...], legal: np.ndarray | None) -> AgentState:
        """The window ending at ``observation``; ``act_shape`` is one action's: ``(act_dim,)``, or ``()`` for a
        discrete index."""
        h = len(self.steps)
        observation = np.asarray(observation, np.float32)
        obs = np.array([s[0] for s in self.steps]).reshape(h, observation.shape[0])
        acts = np.array([s[1] for s in self.steps]).reshape((h, *act_shape))
        rews = np.array([s[2] for s in self.steps], dtype=np.float32)
        return AgentState(observation, obs.astype(np.float32), acts, rews, legal)


@dataclass
class Message:
    """The context message agent ``sender`` sends its neighbour ``receiver`` for one step (COMAT's m^{j->i}).

    Computed by the sender from its own last h <= T_p steps alone; ``context`` is (Tc, D) float32 (Tc: the
    context encoder's queries per step, T_p for COMAT's attention encoder, 1 for COMAT-MLP; D: n_embd) and
    ``valid`` (Tc,) bool marks the entries that came from real history steps (none at an episode's start).
    """

    sender: int
    receiver: int
    context: np.ndarray
    valid: np.ndarray


def message_shape(model_config: dict[str, object]) -> tuple[int, int] | None:
    """(Tc, D) of the messages a model's agents exchange, from its ``model_config`` (None: no context, MAT)."""
    context = model_config.get("context", "attention")
    neighbours = model_config.get("neighbours") or ()
    if context == "none" or (neighbours and not any(neighbours)):  # type: ignore[arg-type]
        return None
    tc = 1 if context == "mlp" else int(model_config["context_len"])  # type: ignore[call-overload]
    return tc, int(model_config["n_embd"])  # type: ignore[call-overload]
