"""Token-by-token forward passes for the beam search.

Rows are grouped: group g is one agent of one request, and its beams are the rows ``g*B .. g*B + B - 1``.
``CachedStepper`` encodes each group's prefix (history + current observation) once and keeps only the
generated tokens' keys/values per beam; attention merges the two parts in one softmax, so the prefix is never
copied per beam. ``NaiveStepper`` recomputes the whole sequence for every token, as the original Trajectory
Transformer did; it is the reference the tests and the benchmark compare with.
"""

from __future__ import annotations

import math
from typing import cast

import torch

from comat_core.model import COMAT, ContextKV, KVCache
from comat_core.model.transformer import Block


class CachedStepper:
    def __init__(
        self,
        model: COMAT,
        prefix: torch.Tensor,
        agent: torch.Tensor,
        step_valid: torch.Tensor,
        encoded: tuple[torch.Tensor, KVCache],
        ctx: ContextKV | None,
        rows: int,
        max_new: int,
    ) -> None:
        cfg = model.config
        dtype = model.pos_emb.dtype
        self.model, self.ctx_groups = model, ctx
        self.groups, self.t0 = prefix.shape
        emb, cache = encoded  # model.prefix over the whole prefix, computed once by the planner
        self.pk = cache.k  # per layer (G, H, T0, hd)
        self.pv = cache.v
        self.p_bias = torch.zeros(self.groups, 1, 1, self.t0, device=prefix.device, dtype=dtype)
        self.p_bias.masked_fill_(~cache.key_ok[:, None, None, :], float("-inf"))  # (G, 1, 1, T0)
        self.last_emb = emb[:, -1:]  # (G, 1, D)
        hd = cfg.n_embd // cfg.n_head
        self.gk = torch.zeros(
            cfg.n_layer, self.groups * rows, cfg.n_head, max_new, hd, device=prefix.device, dtype=dtype
        )
        self.gv = torch.zeros_like(self.gk)
        self.g_ok = torch.zeros(max_new, dtype=torch.bool, device=prefix.device)
        self.agent_g = agent
        self.rows, self.length = rows, 0
        self.scale = 1.0 / math.sqrt(hd)

    def first_logits(self) -> torch.Tensor:
        """Logits after the prefix, one row per group (G, V)."""
        return self.model.decode(self.last_emb, self.t0 - 1, self.ctx_groups)[:, 0]

    def expand(self, index: torch.Tensor, rows: int) -> None:
        """Keep rows ``index`` (a flat row index per new row, groups in order, ``rows`` per group)."""
        self.gk = self.gk.index_select(1, index)
        self.gv = self.gv.index_select(1, index)
        self.rows = rows

    def _attend(self, layer: int, q: torch.Tensor) -> torch.Tensor:
        g, b, t = self.groups, self.rows, self.length + 1
        n, h, hd = q.shape
        qg = q.view(g, b, h, hd).transpose(1, 2)  # (G, H, B, hd)
        s_p = torch.matmul(qg, self.pk[layer].transpose(-1, -2)) * self.scale + self.p_bias  # (G, H, B, T0)
        keys = self.gk[layer, :, :, :t]  # (N, H, t, hd)
        s_g = torch.matmul(q[:, :, None], keys.transpose(-1, -2))[:, :, 0] * self.scale  # (N, H, t)
        s_g = s_g.masked_fill(~self.g_ok[:t], float("-inf"))
        s_p = s_p.transpose(1, 2).reshape(n, h, self.t0)
        w = torch.softmax(torch.cat([s_p, s_g], dim=-1).float(), dim=-1).to(q.dtype)  # (N, H, T0 + t)
        w_p = w[..., : self.t0].view(g, b, h, self.t0).transpose(1, 2)  # (G, H, B, T0)
        out = torch.matmul(w_p, self.pv[layer]).transpose(1, 2).reshape(n, h, hd)
        out = out + torch.matmul(w[..., self.t0 :, None].transpose(-1, -2), self.gv[layer, :, :, :t])[:, :, 0]
        return out  # (N, H, hd)

    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        """Append one token per row (N,) at window position ``pos``; returns next-token logits (N, V)."""
        model, t = self.model, self.length
        agent = self.agent_g.repeat_interleave(self.rows)
        x = model.embed(tokens[:, None], agent, pos)[:, 0]  # (N, D)
        self.g_ok[t] = bool(model.key_ok(torch.ones(1, 1, dtype=torch.bool, device=x.device), pos)[0, 0])
        n, d = x.shape
        for i, blk in enumerate(model.blocks):
            block = cast(Block, blk)
            q, k, v = block.attn.qkv(block.ln_1(x)).split(d, dim=-1)
            h = block.attn.n_head
            q, k, v = (z.view(n, h, d // h) for z in (q, k, v))
            self.gk[i, :, :, t] = k
            self.gv[i, :, :, t] = v
            x = x + block.attn.proj(self._attend(i, q).reshape(n, d))
            x = x + block.mlp(block.ln_2(x))
        self.length = t + 1
        emb = model.ln_f(x)[:, None]
        return model.decode(emb, pos, ctx)[:, 0]


class NaiveStepper:
    """Recompute every row's full sequence for each new token (reference implementation)."""

    def __init__(
        self,
        model: COMAT,
        prefix: torch.Tensor,
        agent: torch.Tensor,
        step_valid: torch.Tensor,
        encoded: tuple[torch.Tensor, KVCache],
        ctx: ContextKV | None,
        rows: int,
        max_new: int,
    ) -> None:
        self.model, self.ctx_groups = model, ctx
        self.groups, self.t0 = prefix.shape
        self.prefix, self.agent_g, self.step_valid = prefix, agent, step_valid
        self.generated = torch.zeros(self.groups * rows, 0, dtype=torch.long, device=prefix.device)
        self.rows = rows

    def _forward(self, seq: torch.Tensor, group: torch.Tensor, ctx: ContextKV | None) -> torch.Tensor:
        model = self.model
        valid = model.token_valid(self.step_valid.index_select(0, group), seq.shape[1])
        emb = model.trunk(seq, self.agent_g.index_select(0, group), valid)
        return model.decode(emb[:, -1:], seq.shape[1] - 1, ctx)[:, 0]

    def first_logits(self) -> torch.Tensor:
        group = torch.arange(self.groups, device=self.prefix.device)
        return self._forward(self.prefix, group, self.ctx_groups)

    def expand(self, index: torch.Tensor, rows: int) -> None:
        self.generated = self.generated.index_select(0, index)
        self.rows = rows

    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        self.generated = torch.cat([self.generated, tokens[:, None]], dim=1)
        group = torch.arange(self.groups, device=tokens.device).repeat_interleave(self.rows)
        seq = torch.cat([self.prefix.index_select(0, group), self.generated], dim=1)
        return self._forward(seq, group, ctx)
