"""Small builders shared by the core-library tests: tiny configs, random windows, seeded models."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from comat_core.artifact import LoadedModel
from comat_core.config import EnvSpec, ModelConfig
from comat_core.episode import AgentState
from comat_core.model import COMAT
from comat_core.tokenizer import Tokenizer


def tiny_config(n_agents: int = 2, **overrides: Any) -> ModelConfig:
    """A model small enough to run a forward in milliseconds (1 layer, 16 wide, 2-step history, 1-step horizon)."""
    base: dict[str, Any] = dict(
        n_agents=n_agents, obs_dim=3, act_dim=2, n_bins=7, context_len=2, horizon=1,
        n_embd=16, n_layer=1, n_head=2, dropout=0.0,
    )
    base.update(overrides)
    return ModelConfig(**base)


def tiny_model(config: ModelConfig, seed: int = 0) -> COMAT:
    """A seeded model in eval mode, with its zero-initialised parameters perturbed so no path is silent."""
    torch.manual_seed(seed)
    model = COMAT(config).eval()
    with torch.no_grad():
        # pos_emb and the head bias start at zero; give them values so a test cannot pass by a zero weight.
        model.pos_emb.normal_(0.0, 0.3)
        model.head_b.normal_(0.0, 0.3)
    return model


def random_tokens(config: ModelConfig, batch: int = 2, seed: int = 0) -> torch.Tensor:
    """Valid random tokens (B, A, L): every value below the vocabulary of its column."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, config.n_bins, (batch, config.n_agents, config.block_size), generator=g)


def all_valid(config: ModelConfig, batch: int = 2) -> torch.Tensor:
    return torch.ones(batch, config.window_steps, dtype=torch.bool)


def position(config: ModelConfig, step: int, col: int) -> int:
    """Window position of column ``col`` of window step ``step``."""
    return step * config.transition_dim + col


def planner_model(
    n_agents: int = 2, discrete: bool = False, context: str = "attention", seed: int = 0, perturb: bool = False,
    **overrides: Any,
) -> LoadedModel:
    """A small seeded model with its tokenizer for planner tests (3-dim observations; 2-dim continuous actions,
    or one of 5 discrete actions). ``perturb``: give the zero-initialised parameters values (see tiny_model)."""
    spec = EnvSpec(name="test", n_agents=n_agents, obs_dim=3, act_dim=1 if discrete else 2,
                   action_kind="discrete" if discrete else "continuous", n_actions=5 if discrete else 0)
    base: dict[str, Any] = dict(n_bins=8, n_embd=16, n_layer=2, n_head=2, dropout=0.0, context_len=3, horizon=2,
                                context=context)
    base.update(overrides)
    cfg = ModelConfig.for_env(spec, **base)
    torch.manual_seed(seed)
    model = COMAT(cfg).eval()
    if perturb:
        with torch.no_grad():
            model.pos_emb.normal_(0.0, 0.3)
            model.head_b.normal_(0.0, 0.3)
    rng = np.random.default_rng(seed)
    cols = rng.normal(size=(400, n_agents, cfg.transition_dim))
    if discrete:
        cols[:, :, 3] = rng.integers(0, 5, size=(400, n_agents))
    tok = Tokenizer.fit(cols, 3, cfg.act_dim, cfg.n_bins, n_actions=5 if discrete else 0)
    return LoadedModel(model, tok, spec, {})


def agent_states(config: ModelConfig, h: int, seed: int = 0, legal: np.ndarray | None = None) -> list[AgentState]:
    """Random states of every agent with ``h`` history steps (legal[i]: agent i's action mask, if given)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(config.n_agents):
        if config.n_actions:
            acts = rng.integers(0, config.n_actions, size=h)
        else:
            acts = rng.uniform(-1, 1, size=(h, config.act_dim))
        out.append(AgentState(rng.normal(size=config.obs_dim), rng.normal(size=(h, config.obs_dim)), acts,
                              rng.normal(size=h), None if legal is None else legal[i]))
    return out


def plan_results(plans: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Every planned agent's action (as float rows) and predicted return, requests and agents in order."""
    acts = np.array([np.atleast_1d(a.action) for p in plans for a in p.agents], dtype=np.float64)
    return acts, np.array([a.predicted_return for p in plans for a in p.agents])
