"""The paper's objective over a flattened window (eq. 4/5): which tokens are loss targets, and each token kind's
weight. The model's loss reads them; the training windows (:mod:`comat_core.training.windows`) are cut to fit."""

from __future__ import annotations

import torch

from comat_core.config import ModelConfig


def loss_mask(config: ModelConfig) -> torch.Tensor:
    """Which tokens of a flattened window are loss targets (eq. 4), bool (block_size,)."""
    steps = torch.arange(config.window_steps)[:, None]  # (S, 1)
    cols = torch.arange(config.transition_dim)[None, :]  # (1, C)
    t_s = config.context_len
    is_obs = cols < config.obs_dim
    obs_target = is_obs & (steps > t_s)
    rest_target = ~is_obs & (steps >= t_s)
    return (obs_target | rest_target).reshape(-1)


def column_weights(config: ModelConfig, action: float = 1.0, reward: float = 1.0, value: float = 1.0) -> torch.Tensor:
    """Per-token loss weights over a flattened window (block_size,): observation 1, the others as given."""
    w = torch.ones(config.transition_dim)
    w[config.obs_dim : config.obs_dim + config.act_dim] = action
    w[-2] = reward
    w[-1] = value
    return w.repeat(config.window_steps)
