"""The context encoder (what an agent sends its neighbours), its MLP ablation, routing and the aggregator.

Shapes: B windows, A agents, T_p history steps, M = obs_dim + act_dim tokens of a step that the encoder reads,
n_adj neighbour slots, D = n_embd. ``Tc`` is the number of context steps a sender produces: T_p for the
attention encoder, 1 for the MLP ablation (which averages over steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from comat_core.config import ModelConfig
from comat_core.model.dropout import Dropout
from comat_core.model.transformer import MLP


class ContextEncoder(nn.Module):
    """T_p x n_adj learnable queries; query (t, j) cross-attends only to history step t's obs/action embeddings."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.n_embd
        self.n_head = config.n_head
        self.queries = nn.Parameter(torch.randn(config.context_len, config.n_adj, d) * 0.02)  # (T_p, n_adj, D)
        self.ln_kv = nn.LayerNorm(d)
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.proj = nn.Linear(d, d)
        self.ln_mlp = nn.LayerNorm(d)
        self.mlp = MLP(d, config.dropout)

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        """``hist`` (N, T_p, M, D) trajectory embeddings -> context embeddings (N, T_p, n_adj, D)."""
        n, t, m, d = hist.shape
        h, hd = self.n_head, d // self.n_head
        n_adj = self.queries.shape[1]
        q = self.q(self.queries).view(1, t, n_adj, h, hd).expand(n, -1, -1, -1, -1)
        q = q.reshape(n * t, n_adj, h, hd).transpose(1, 2)  # (N*T_p, H, n_adj, hd)
        k, v = self.kv(self.ln_kv(hist)).split(d, dim=-1)
        k = k.reshape(n * t, m, h, hd).transpose(1, 2)  # (N*T_p, H, M, hd)
        v = v.reshape(n * t, m, h, hd).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, k, v)  # (N*T_p, H, n_adj, hd)
        y = y.transpose(1, 2).reshape(n, t, n_adj, d)
        y = self.proj(y)
        return y + self.mlp(self.ln_mlp(y))  # (N, T_p, n_adj, D)


class MLPContextEncoder(nn.Module):
    """COMAT-MLP: a two-layer MLP on every history token embedding, averaged over the valid history."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.n_adj = config.n_adj
        self.ln = nn.LayerNorm(config.n_embd)
        self.mlp = MLP(config.n_embd, config.dropout, out=config.n_adj * config.n_embd)

    def forward(self, hist: torch.Tensor, step_valid: torch.Tensor) -> torch.Tensor:
        """``hist`` (N, T_p, M, D), ``step_valid`` (N, T_p) -> context embeddings (N, 1, n_adj, D)."""
        n, _t, m, d = hist.shape
        y = self.mlp(self.ln(hist))  # (N, T_p, M, n_adj*D)
        w = step_valid.to(y.dtype)[:, :, None, None]  # (N, T_p, 1, 1)
        denom = (w.sum(dim=(1, 2)) * m).clamp(min=1.0)  # (N, 1)
        y = (y * w).sum(dim=(1, 2)) / denom  # (N, n_adj*D)
        return y.view(n, 1, self.n_adj, d)


@dataclass(frozen=True)
class Routing:
    """Which sender slot reaches which receiver: receiver i's slot s holds sender ``agent[i, s]``'s message
    number ``slot[i, s]``; ``ok[i, s]`` is False for padding slots of agents with fewer neighbours."""

    agent: torch.Tensor  # (A, n_adj) long
    slot: torch.Tensor  # (A, n_adj) long
    ok: torch.Tensor  # (A, n_adj) bool

    @classmethod
    def from_neighbours(cls, neighbours: tuple[tuple[int, ...], ...]) -> Routing:
        n_agents = len(neighbours)
        n_adj = max((len(n) for n in neighbours), default=0)
        agent = torch.zeros(n_agents, n_adj, dtype=torch.long)
        slot = torch.zeros(n_agents, n_adj, dtype=torch.long)
        ok = torch.zeros(n_agents, n_adj, dtype=torch.bool)
        for i, nbrs in enumerate(neighbours):
            for s, j in enumerate(nbrs):
                agent[i, s] = j
                slot[i, s] = neighbours[j].index(i)
                ok[i, s] = True
        return cls(agent, slot, ok)


def route_context(messages: torch.Tensor, valid: torch.Tensor, routing: Routing) -> tuple[torch.Tensor, torch.Tensor]:
    """Deliver every sender's messages to its neighbours.

    ``messages`` (B, A, Tc, n_adj, D) and ``valid`` (B, A, Tc) -> received context (B, A, n_adj*Tc, D) and its
    validity (B, A, n_adj*Tc).
    """
    b, a, tc, n_adj, d = messages.shape
    agent = routing.agent.to(messages.device)
    slot = routing.slot.to(messages.device)
    m = messages.permute(1, 3, 0, 2, 4)  # (A, n_adj, B, Tc, D)
    recv = m[agent, slot]  # (A, n_adj, B, Tc, D)
    recv = recv.permute(2, 0, 1, 3, 4).reshape(b, a, n_adj * tc, d)
    ok = valid[:, agent] & routing.ok.to(valid.device)[None, :, :, None]  # (B, A, n_adj, Tc)
    return recv, ok.reshape(b, a, n_adj * tc)


@dataclass
class ContextKV:
    """The aggregator's keys/values of received context, computed once per plan: (N, H, K, hd) each."""

    k: torch.Tensor
    v: torch.Tensor
    ok: torch.Tensor  # (N, K)

    def select(self, index: torch.Tensor) -> ContextKV:
        return ContextKV(self.k.index_select(0, index), self.v.index_select(0, index), self.ok.index_select(0, index))


class ContextAggregator(nn.Module):
    """Per token: attention with the token as query over itself plus the received context embeddings."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.n_embd
        self.n_head = config.n_head
        self.ln = nn.LayerNorm(d)
        self.ln_ctx = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.kv_ctx = nn.Linear(d, 2 * d)
        self.proj = nn.Linear(d, d)
        self.drop = Dropout(config.dropout, inplace=True)

    def prepare(self, ctx: torch.Tensor, ok: torch.Tensor) -> ContextKV:
        """``ctx`` (N, K, D), ``ok`` (N, K) -> the context's keys and values, reusable for every token."""
        n, k_len, d = ctx.shape
        h = self.n_head
        k, v = self.kv_ctx(self.ln_ctx(ctx)).split(d, dim=-1)
        k = k.view(n, k_len, h, d // h).transpose(1, 2)  # (N, H, K, hd)
        v = v.view(n, k_len, h, d // h).transpose(1, 2)
        return ContextKV(k, v, ok)

    def forward(self, x: torch.Tensor, ctx: ContextKV) -> torch.Tensor:
        """``x`` (N, T, D) trajectory embeddings -> aggregated embeddings (N, T, D).

        ``ctx`` has one row per row of ``x``, or one per group of N / G consecutive rows that share it (the
        planner's beams of one agent): those are attended as one product per group, not one per row.
        """
        n, t, d = x.shape
        h, hd = self.n_head, d // self.n_head
        q, k_self, v_self = (z.view(n, t, h, hd).transpose(1, 2) for z in self.qkv(self.ln(x)).split(d, dim=-1))
        scale = 1.0 / math.sqrt(hd)
        s_self = (q * k_self).sum(-1, keepdim=True) * scale  # (N, H, T, 1)
        g = ctx.k.shape[0]
        b = n // g
        qg = q.reshape(g, b, h, t, hd).transpose(1, 2).reshape(g, h, b * t, hd)  # (G, H, B*T, hd)
        s_ctx = torch.matmul(qg, ctx.k.transpose(-1, -2).to(q.dtype)) * scale  # (G, H, B*T, K)
        s_ctx = s_ctx.masked_fill(~ctx.ok[:, None, None, :], float("-inf"))
        s_ctx = s_ctx.view(g, h, b, t, -1).transpose(1, 2).reshape(n, h, t, -1)  # (N, H, T, K)
        w = torch.softmax(torch.cat([s_self, s_ctx], dim=-1), dim=-1)  # (N, H, T, 1+K)
        w_ctx = w[..., 1:].reshape(g, b, h, t, -1).transpose(1, 2).reshape(g, h, b * t, -1)  # (G, H, B*T, K)
        y_ctx = torch.matmul(w_ctx, ctx.v.to(q.dtype)).view(g, h, b, t, hd).transpose(1, 2)  # (G, B, H, T, hd)
        y = w[..., :1] * v_self + y_ctx.reshape(n, h, t, hd)  # (N, H, T, hd)
        y = y.transpose(1, 2).reshape(n, t, d)
        return x + self.drop(self.proj(y))
