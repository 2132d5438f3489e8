"""What an agent stream says and gets back, and the check of one step against the session's pinned model.

Pure data and validation for :mod:`service.grpc.sessions`: a bad step raises
:class:`~comat_core.errors.InvalidRequest` naming the field (``step.observation``, ``step.t``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from comat_core.artifact import LoadedModel
from comat_core.errors import InvalidRequest
from comat_core.registry import ModelVersion
from comat_wire.models import ModelShape


@dataclass(frozen=True)
class OpenSpec:
    """An agent stream's opening message."""

    session_id: str
    model: str
    agent: int
    n_agents: int
    planner: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None


@dataclass
class StepInput:
    """One agent's step t as received (checked against the model by :func:`check_step`)."""

    t: int
    observation: np.ndarray
    """(obs_dim,) float."""
    reward: float | None = None
    """Team reward after step t - 1; None at t = 0."""
    legal: np.ndarray | None = None
    """(n_actions,) bool, discrete models only."""
    action_taken: np.ndarray | int | None = None
    """The action executed at t - 1 when it was not the planned one: (act_dim,) float or a discrete index."""


@dataclass
class StepOutput:
    """The answer to one step."""

    t: int
    agent: int
    action: np.ndarray | int
    predicted_return: float
    model: str
    version: int
    timings: dict[str, float]
    """The planning service's timings (seconds, and batch_size)."""
    wait_s: float
    """Time spent waiting for the neighbours' previous step."""


@dataclass(frozen=True)
class SessionModel:
    """The parts of a pinned model version a session needs: its shape, and whose steps each agent's plan reads."""

    name: str
    version: int
    shape: ModelShape
    neighbours: tuple[tuple[int, ...], ...]

    @property
    def ref(self) -> str:
        return f"{self.name}:{self.version}"

    @classmethod
    def of(cls, version: ModelVersion, loaded: LoadedModel) -> SessionModel:
        return cls(version.name, version.version, loaded.shape, tuple(tuple(n) for n in loaded.config.neighbours))


def _vector(value: np.ndarray, field_name: str, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float32).reshape(-1)
    if arr.shape != (size,):
        raise InvalidRequest(f"{field_name}: expected shape [{size}], got {list(np.shape(value))}", field_name)
    if not np.isfinite(arr).all():
        raise InvalidRequest(f"{field_name}: values must be finite (got NaN or infinity)", field_name)
    return arr


def _legal(legal: np.ndarray | None, shape: ModelShape) -> np.ndarray | None:
    if legal is None or np.size(legal) == 0:
        return None
    if not shape.discrete:
        raise InvalidRequest("step.legal: legal-action masks are for discrete actions only", "step.legal")
    mask = np.asarray(legal, dtype=bool).reshape(-1)
    if mask.shape != (shape.n_actions,):
        raise InvalidRequest(f"step.legal: expected shape [{shape.n_actions}], got {list(mask.shape)}", "step.legal")
    if not mask.any():
        raise InvalidRequest("step.legal: every action is masked; at least one must be legal", "step.legal")
    return mask


def _action_taken(value: np.ndarray | int | None, shape: ModelShape) -> np.ndarray | int | None:
    if value is None:
        return None
    if shape.discrete:
        if not isinstance(value, int | np.integer) or not 0 <= int(value) < shape.n_actions:
            raise InvalidRequest(
                f"step.discrete_action_taken: a discrete action index in [0, {shape.n_actions}), got {value!r}",
                "step.discrete_action_taken",
            )
        return int(value)
    if isinstance(value, int | np.integer):
        raise InvalidRequest(
            "step.discrete_action_taken: the model's actions are continuous (use action_taken)",
            "step.discrete_action_taken",
        )
    return _vector(value, "step.action_taken", shape.act_dim)


def check_step(step: StepInput, model: SessionModel, expected_t: int) -> StepInput:
    """Validate one step against the pinned model and the stream's position; raise InvalidRequest naming the field.

    Returns the step with normalised arrays (float32 observation, bool mask, typed action).
    """
    if step.t != expected_t:
        raise InvalidRequest(
            f"step.t: expected {expected_t} (steps are numbered 0, 1, 2, ... in order), got {step.t}", "step.t"
        )
    obs = _vector(step.observation, "step.observation", model.shape.obs_dim)
    if step.t == 0 and step.reward is not None:
        raise InvalidRequest("step.reward: there is no reward before the first step (t=0)", "step.reward")
    if step.t > 0 and step.reward is None:
        raise InvalidRequest("step.reward: the team reward after the previous step is required for t > 0",
                             "step.reward")
    if step.reward is not None and not np.isfinite(step.reward):
        raise InvalidRequest(f"step.reward: must be finite, got {step.reward}", "step.reward")
    if step.t == 0 and step.action_taken is not None:
        field_name = "step.discrete_action_taken" if model.shape.discrete else "step.action_taken"
        raise InvalidRequest(f"{field_name}: there is no previous action at t=0", field_name)
    reward = None if step.reward is None else float(step.reward)
    return StepInput(step.t, obs, reward, _legal(step.legal, model.shape),
                     _action_taken(step.action_taken, model.shape))
