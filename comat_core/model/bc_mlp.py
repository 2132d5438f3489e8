"""BC-MLP, the sanity baseline every offline RL library reports beside its sequence models: the network.

Each agent has its own MLP from its current local observation (standardized with the training split's mean and
standard deviation, held in buffers) to its action, or, with ``shared``, one MLP for all agents fed each
agent's observation and a one-hot of its index. Its training is :mod:`comat_core.training.bc_mlp`, its files
:mod:`comat_core.bc_artifact`, and :class:`comat_core.planning.bc_policy.BCPolicy` plays it as a planner.
"""

from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn


class BCMLP(nn.Module):
    """One MLP per agent (or one for all with ``shared``), run for all agents at once: observations
    (B, A, obs_dim) -> (B, A, out)."""

    def __init__(self, n_agents: int, obs_dim: int, out_dim: int, hidden: int, layers: int,
                 shared: bool = False) -> None:
        super().__init__()
        self.n_agents, self.shared = n_agents, shared
        sizes = [obs_dim + (n_agents if shared else 0)] + [hidden] * layers + [out_dim]
        nets = 1 if shared else n_agents
        self.weights = nn.ParameterList(
            nn.Parameter(torch.randn(nets, i, o) * math.sqrt(2.0 / i)) for i, o in itertools.pairwise(sizes)
        )
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(nets, o)) for o in sizes[1:])
        self.obs_mean: torch.Tensor
        self.obs_std: torch.Tensor
        self.register_buffer("obs_mean", torch.zeros(n_agents, obs_dim))
        self.register_buffer("obs_std", torch.ones(n_agents, obs_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs - self.obs_mean) / self.obs_std
        a = self.n_agents
        if self.shared:  # the agent's index, one-hot, beside its observation
            x = torch.cat([x, torch.eye(a, dtype=x.dtype, device=x.device).expand(x.shape[0], a, a)], dim=-1)
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.einsum("bai,aio->bao", x, w.expand(a, -1, -1)) + b
            if k < len(self.weights) - 1:
                x = F.relu(x)
        return x
