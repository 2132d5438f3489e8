"""Small builders shared by the core-library tests: tiny configs, random windows, seeded models."""

from __future__ import annotations

from typing import Any

import torch

from comat_core.config import ModelConfig
from comat_core.model import COMAT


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
