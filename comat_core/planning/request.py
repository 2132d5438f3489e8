"""What a plan request holds per agent, its validation, and its encoding into planner rows."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from comat_core.artifact import LoadedModel
from comat_core.config import ModelConfig
from comat_core.episode import AgentState
from comat_core.errors import InvalidRequest


@dataclass
class Rows:
    """Planner rows: one per (request, agent), requests in order, agents in order within each."""

    prefix: torch.Tensor  # (G, T_p*C + obs_dim) int64
    step_valid: torch.Tensor  # (G, window_steps) bool
    agent: torch.Tensor  # (G,) int64
    legal: torch.Tensor | None  # (G, V) bool
    n_agents: int


_F32_MAX = float(np.finfo(np.float32).max)


class CheckedAgents(tuple[AgentState, ...]):
    """One request's agents as :func:`validate_agents` checked them against a model: the right count, shapes,
    dtypes, ranges and masks. Encoding them for that model (:func:`encode_rows`, the planner) trusts them as
    they are; for any other model they are checked again. Only :func:`validate_agents` makes one."""

    config: ModelConfig

    def __new__(cls, agents: Iterable[AgentState], config: ModelConfig) -> CheckedAgents:
        self = super().__new__(cls, agents)
        self.config = config
        return self


def _array(value: object, field: str, shape: tuple[int, ...], dtype: type = np.float32) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.dtype == dtype and value.shape == shape:
        # already what the planner takes (in-process callers, every step): only finiteness is left to check,
        # and a finite float32 lies within float32's range
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise InvalidRequest(f"{field}: values must be finite (got NaN or infinity)", field)
        return value
    wide = np.float64 if dtype is np.float32 else dtype  # read JSON's doubles whole, then check the range
    try:
        arr: np.ndarray = np.asarray(value, dtype=wide)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InvalidRequest(f"{field}: not a numeric array ({exc})", field) from exc
    if arr.shape != shape:
        raise InvalidRequest(f"{field}: expected shape {list(shape)}, got {list(arr.shape)}", field)
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise InvalidRequest(f"{field}: values must be finite (got NaN or infinity)", field)
        if dtype is np.float32:
            check_float32_range(arr, field)
    return arr.astype(dtype, copy=False)


def check_float32_range(values: np.ndarray, field: str) -> None:
    """Refuse finite numbers that float32 cannot hold (JSON's doubles would otherwise become infinities)."""
    if values.size and np.abs(values).max() > _F32_MAX:
        raise InvalidRequest(f"{field}: values must lie within float32 range (|x| <= {_F32_MAX:.4g})", field)


def _steps(history: object) -> int:
    """How many steps a history holds (-1 for a scalar); ragged nested lists count their rows."""
    if isinstance(history, list | tuple):
        return len(history)
    shape = np.shape(history)  # type: ignore[call-overload]
    return int(shape[0]) if len(shape) >= 1 else -1


def validate_agents(loaded: LoadedModel, agents: Sequence[AgentState]) -> CheckedAgents:
    """Check every agent's arrays against the model's env spec; raise :class:`InvalidRequest` naming the field.

    Returns the agents with their arrays converted to the right dtypes, as :class:`CheckedAgents` (agents already
    checked against this model come back as they are).
    """
    cfg, spec, obs_dim = loaded.config, loaded.env_spec, loaded.obs_dim  # obs_dim: a full observation's length
    if isinstance(agents, CheckedAgents) and agents.config is cfg:
        return agents
    if len(agents) != cfg.n_agents:
        raise InvalidRequest(f"agents: the model plans for {cfg.n_agents} agents, got {len(agents)}", "agents")
    out = []
    for i, st in enumerate(agents):
        f = f"agents[{i}]"
        obs = _array(st.observation, f"{f}.observation", (obs_dim,))
        h = _steps(st.history_observations)
        if not 0 <= h <= cfg.context_len:
            raise InvalidRequest(
                f"{f}.history: at most {cfg.context_len} steps (the model's context_len), got {h}", f"{f}.history"
            )
        if h == 0 and np.size(st.history_observations) == 0:  # no rows: their width says nothing
            hobs = np.zeros((0, obs_dim), np.float32)
        else:
            hobs = _array(st.history_observations, f"{f}.history.observations", (h, obs_dim))
        hrew = _array(st.history_rewards, f"{f}.history.rewards", (h,))
        if spec.discrete:
            hact = _array(st.history_actions, f"{f}.history.actions", (h,), np.float64)
            if h and (np.any(hact != np.rint(hact)) or hact.min() < 0 or hact.max() >= cfg.n_actions):
                raise InvalidRequest(
                    f"{f}.history.actions: discrete actions are integers in [0, {cfg.n_actions})",
                    f"{f}.history.actions",
                )
            hact = hact.astype(np.int64)
        else:
            hact = _array(st.history_actions, f"{f}.history.actions", (h, cfg.act_dim))
        legal = None
        if st.legal is not None:
            if not spec.discrete:
                raise InvalidRequest(f"{f}.legal: legal-action masks are for discrete actions only", f"{f}.legal")
            legal = _array(st.legal, f"{f}.legal", (cfg.n_actions,), bool)
            if not legal.any():
                raise InvalidRequest(f"{f}.legal: every action is masked; at least one must be legal", f"{f}.legal")
        out.append(AgentState(obs, hobs, hact, hrew, legal))
    return CheckedAgents(out, cfg)


def encode_rows(loaded: LoadedModel, requests: Sequence[Sequence[AgentState]], horizon: int) -> Rows:
    """Tokenize requests into planner rows (history left-padded to T_p and masked), validating those that are
    not :class:`CheckedAgents` of this model yet."""
    cfg = loaded.config
    if horizon > cfg.horizon:
        raise InvalidRequest(
            f"planner.horizon: at most the model's horizon {cfg.horizon}, got {horizon}", "planner.horizon"
        )
    if not requests:
        raise InvalidRequest("requests: nothing to plan", "requests")
    tok = loaded.tokenizer
    tp, c, a = cfg.context_len, cfg.transition_dim, cfg.n_agents  # c: tokens per step
    # (R, T_p+1, A, full columns): history steps, then the current step; the tokenizer drops constant columns
    cols = np.zeros((len(requests), tp + 1, a, tok.transition_dim))
    valid = np.zeros((len(requests), a, cfg.window_steps), bool)
    legal = np.ones((len(requests), a, cfg.vocab_size), bool) if loaded.env_spec.discrete else None
    for r, agents in enumerate(requests):
        for i, st in enumerate(validate_agents(loaded, agents)):
            h = st.history_observations.shape[0]
            acts = st.history_actions.reshape(h, cfg.act_dim)
            cols[r, tp - h : tp, i] = np.concatenate(
                [st.history_observations, acts, st.history_rewards[:, None], np.zeros((h, 1))], axis=1
            )
            cols[r, tp, i, : tok.obs_dim] = st.observation
            valid[r, i, tp - h :] = True
            if legal is not None:
                legal[r, i, cfg.n_actions :] = False
                if st.legal is not None:
                    legal[r, i, : cfg.n_actions] = st.legal
    if tok.drops:
        loaded.note_off_constant(int(tok.off_constant(cols[:, tp, :, : tok.obs_dim]).sum()))
    tokens = tok.encode(cols)  # (R, T_p+1, A, C)
    hist = tokens[:, :tp].transpose(0, 2, 1, 3).reshape(len(requests) * a, tp * c)
    current = tokens[:, tp, :, : cfg.obs_dim].reshape(len(requests) * a, cfg.obs_dim)
    prefix = np.concatenate([hist, current], axis=1)
    return Rows(
        prefix=torch.as_tensor(prefix),
        step_valid=torch.as_tensor(valid.reshape(len(requests) * a, -1)),
        agent=torch.arange(a).repeat(len(requests)),
        legal=torch.as_tensor(legal.reshape(len(requests) * a, -1)) if legal is not None else None,
        n_agents=a,
    )
