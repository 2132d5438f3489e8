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
    """Three-level key/value cache: prefix per group, completed steps per beam, the current step per expansion.

    During a step's action, reward and reward-to-go tokens there are ``W * E`` rows (each beam expanded E times);
    they share their beam's keys of the earlier steps, so those are stored once per beam (``W`` rows) and each
    expansion keeps only its own current-step tokens. ``select`` keeps the best expansions as the new beams
    (copying only the filled part of the beam cache); during the observation tokens there are ``W`` rows.
    Keys are stored transposed, (rows, H, hd, capacity), the layout the batched score products read fastest.
    """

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
        expand_by: int = 1,
    ) -> None:
        cfg = model.config
        dtype = torch.float32  # attention runs in fp32 even for a bf16 model: its small products gain nothing
        dev = prefix.device
        self.model, self.ctx_groups = model, ctx
        self.groups, self.t0 = prefix.shape
        emb, cache = encoded  # model.prefix over the whole prefix, computed once by the planner
        # Heads lead every layout below, so no score or weight tensor is ever transposed and copied.
        self.pk = [k.permute(1, 0, 3, 2).float().contiguous() for k in cache.k]  # per layer (H, G, hd, T0)
        self.pv = [v.transpose(0, 1).float().contiguous() for v in cache.v]  # per layer (H, G, T0, hd)
        self.p_bias = torch.zeros(self.groups, 1, self.t0, device=dev, dtype=torch.float32)
        self.p_bias.masked_fill_(~cache.key_ok[:, None, :], float("-inf"))  # (G, 1, T0)
        self.last_emb = emb[:, -1:]  # (G, 1, D)
        self.hd = cfg.n_embd // cfg.n_head
        self.e = expand_by
        self.beams = self.groups * rows // expand_by
        self.beam_keys, self.beam_values = self._buffers(self.beams, max_new, dtype, dev)
        self.spare_keys, self.spare_values = self._buffers(self.beams, max_new, dtype, dev)
        self.beam_ok = torch.zeros(max_new, dtype=torch.bool, device=dev)
        self.beam_len = 0
        self.exp_keys, self.exp_values = self._buffers(self.beams * expand_by, cfg.act_dim + 2, dtype, dev)
        self.exp_ok = torch.zeros(cfg.act_dim + 2, dtype=torch.bool, device=dev)
        self.exp_len = 0
        self.expanding = True  # a search starts with its first step's action tokens
        self.agent_g = agent
        self.rows = rows
        self.scale = 1.0 / math.sqrt(self.hd)

    def _buffers(
        self, rows: int, capacity: int, dtype: torch.dtype, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.model.config
        keys = torch.empty(cfg.n_layer, cfg.n_head, rows, self.hd, capacity, device=device, dtype=dtype)
        values = torch.empty(cfg.n_layer, cfg.n_head, rows, capacity, self.hd, device=device, dtype=dtype)
        return keys, values  # never read past what was written: no need to clear

    def first_logits(self, rows: int) -> torch.Tensor:
        """Logits after the prefix, ``rows`` identical rows per group (G * rows, V).

        Decoded on every row rather than once per group: a product over so few rows as there are groups rounds
        differently with their number, and a plan must not depend on what shares its batch.
        """
        return self.model.decode(self.last_emb.repeat_interleave(rows, dim=0), self.t0 - 1, self.ctx_groups)[:, 0]

    def select(self, index: torch.Tensor) -> None:
        """Keep expansions ``index`` (flat rows, W per group, groups in order) as the beams of the next step."""
        n, m = self.beam_len, self.exp_len
        parent = torch.div(index, self.e, rounding_mode="floor")  # the beam each kept expansion came from
        # The position axis: last for the transposed keys, second to last for the values.
        for src, exp, dst, axis in ((self.beam_keys, self.exp_keys, self.spare_keys, -1),
                                    (self.beam_values, self.exp_values, self.spare_values, -2)):
            if n:
                dst.narrow(axis, 0, n).copy_(src.narrow(axis, 0, n).index_select(2, parent))
            dst.narrow(axis, n, m).copy_(exp.narrow(axis, 0, m).index_select(2, index))
        self.beam_keys, self.spare_keys = self.spare_keys, self.beam_keys
        self.beam_values, self.spare_values = self.spare_values, self.beam_values
        self.beam_ok[n : n + m] = self.exp_ok[:m]
        self.beam_len, self.exp_len = n + m, 0
        self.expanding, self.rows = False, index.numel() // self.groups

    def expand(self) -> None:
        """Start a new step: every beam becomes E expansion rows (nothing is copied)."""
        self.expanding, self.rows = True, self.rows * self.e

    def _attend(self, layer: int, q: torch.Tensor) -> torch.Tensor:
        """Attention of the new tokens ``q`` (H, N, hd) over prefix, beam and expansion keys in one softmax."""
        g, (h, n, hd) = self.groups, q.shape
        e = self.e if self.expanding else 1
        s_p = torch.matmul(q.view(h, g, n // g, hd), self.pk[layer]) + self.p_bias  # (H, G, B, T0)
        parts = [s_p.view(h, n, self.t0)]
        nb, ne = self.beam_len, self.exp_len if self.expanding else 0
        if nb:
            qb = q.view(h, n // e, e, hd)  # an expansion shares its beam's keys
            s_b = torch.matmul(qb, self.beam_keys[layer, :, :, :, :nb])  # (H, beams, E, nb)
            parts.append(s_b.view(h, n, nb).masked_fill(~self.beam_ok[:nb], float("-inf")))
        if ne:
            # At most act_dim + 2 keys: a broadcast product beats a batched matmul of 1 x ne matrices here.
            s_e = (q[..., None] * self.exp_keys[layer, :, :, :, :ne]).sum(dim=-2)  # (H, N, ne)
            parts.append(s_e.masked_fill(~self.exp_ok[:ne], float("-inf")))
        w = torch.softmax(torch.cat(parts, dim=-1) * self.scale, dim=-1)  # (H, N, T0 + nb + ne)
        out = torch.matmul(w[..., : self.t0].view(h, g, n // g, self.t0), self.pv[layer]).view(h, n, hd)
        if nb:
            w_b = w[..., self.t0 : self.t0 + nb].view(h, n // e, e, nb)
            out = out + torch.matmul(w_b, self.beam_values[layer, :, :, :nb]).view(h, n, hd)
        if ne:
            out = out + (w[..., self.t0 + nb :, None] * self.exp_values[layer, :, :, :ne]).sum(dim=-2)
        return out  # (H, N, hd)

    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        """Append one token per row (N,) at window position ``pos``; returns next-token logits (N, V)."""
        model = self.model
        agent = self.agent_g.repeat_interleave(self.rows)
        x = model.embed(tokens[:, None], agent, pos)[:, 0]  # (N, D)
        ok = bool(model.key_ok(torch.ones(1, 1, dtype=torch.bool, device=x.device), pos)[0, 0])
        keys, values, t = (
            (self.exp_keys, self.exp_values, self.exp_len) if self.expanding
            else (self.beam_keys, self.beam_values, self.beam_len)
        )
        (self.exp_ok if self.expanding else self.beam_ok)[t] = ok
        if self.expanding:
            self.exp_len = t + 1
        else:
            self.beam_len = t + 1
        n, d = x.shape
        for i, blk in enumerate(model.blocks):
            block = cast(Block, blk)
            h = block.attn.n_head
            qkv = block.attn.qkv(block.ln_1(x)).float().view(n, 3, h, d // h).permute(1, 2, 0, 3)  # (3, H, N, hd)
            keys[i, :, :, :, t] = qkv[1]
            values[i, :, :, t] = qkv[2]
            y = self._attend(i, qkv[0].contiguous()).transpose(0, 1).reshape(n, d).to(x.dtype)  # (N, D)
            x = x + block.attn.proj(y)
            x = x + block.mlp(block.ln_2(x))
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
        expand_by: int = 1,
    ) -> None:
        self.model, self.ctx_groups = model, ctx
        self.e = expand_by
        self.groups, self.t0 = prefix.shape
        self.prefix, self.agent_g, self.step_valid = prefix, agent, step_valid
        self.generated = torch.zeros(self.groups * rows, 0, dtype=torch.long, device=prefix.device)
        self.rows = rows

    def _forward(self, seq: torch.Tensor, group: torch.Tensor, ctx: ContextKV | None, rows: int = 1) -> torch.Tensor:
        model = self.model
        valid = model.token_valid(self.step_valid.index_select(0, group), seq.shape[1])
        emb = model.trunk(seq, self.agent_g.index_select(0, group), valid)
        return model.decode(emb[:, -1:].repeat_interleave(rows, dim=0), seq.shape[1] - 1, ctx)[:, 0]

    def first_logits(self, rows: int) -> torch.Tensor:
        group = torch.arange(self.groups, device=self.prefix.device)
        return self._forward(self.prefix, group, self.ctx_groups, rows)

    def select(self, index: torch.Tensor) -> None:
        self.generated = self.generated.index_select(0, index)
        self.rows = index.numel() // self.groups

    def expand(self) -> None:
        self.generated = self.generated.repeat_interleave(self.e, dim=0)
        self.rows *= self.e

    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        self.generated = torch.cat([self.generated, tokens[:, None]], dim=1)
        group = torch.arange(self.groups, device=tokens.device).repeat_interleave(self.rows)
        seq = torch.cat([self.prefix.index_select(0, group), self.generated], dim=1)
        return self._forward(seq, group, ctx)
