"""COMAT: per-agent trajectory transformer + context encoder + context aggregator + MLP decoder.

Tokens of agent i at window position p (column ``c = p % transition_dim``) are embedded by a table that is
agent i's own; every other parameter is shared by all agents. The input value of a reward-to-go token is
replaced by a fixed placeholder, and no token attends to a reward-to-go position, so a history step's
reward-to-go (unknown at plan time) can never change a prediction.

``context="attention"`` is COMAT, ``"mlp"`` is COMAT-MLP and ``"none"`` is MAT (no encoder, no aggregator).
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from comat_core.config import ModelConfig
from comat_core.model.context import (
    ContextAggregator,
    ContextEncoder,
    ContextKV,
    MLPContextEncoder,
    Routing,
    route_context,
)
from comat_core.model.dropout import Dropout
from comat_core.model.objective import column_weights, loss_mask
from comat_core.model.transformer import Block, KVCache, attention_mask


class COMAT(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c, v, d = config.transition_dim, config.vocab_size, config.n_embd
        self.tok_emb = nn.Embedding(config.n_agents * c * v, d)
        self.pos_emb = nn.Parameter(torch.zeros(1, config.block_size, d))
        self.drop = Dropout(config.dropout, inplace=True)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(d)
        self.encoder: ContextEncoder | MLPContextEncoder | None = None
        self.aggregator: ContextAggregator | None = None
        if config.context == "attention":
            self.encoder = ContextEncoder(config)
        elif config.context == "mlp":
            self.encoder = MLPContextEncoder(config)
        if self.encoder is not None and config.n_adj > 0:
            self.aggregator = ContextAggregator(config)
        self.dec_ln = nn.LayerNorm(d)
        self.dec_fc = nn.Linear(d, d)
        self.head_w = nn.Parameter(torch.randn(c, d, v) * 0.02)  # (C, D, V): head c predicts column (c+1) % C
        self.head_b = nn.Parameter(torch.zeros(c, v))
        self.routing = Routing.from_neighbours(config.neighbours)
        self.is_rtg: torch.Tensor
        self.head_mask: torch.Tensor
        self.loss_mask: torch.Tensor
        self.register_buffer("is_rtg", torch.arange(c) == c - 1, persistent=False)
        self.register_buffer("head_mask", self._head_mask(), persistent=False)
        self.register_buffer("loss_mask", loss_mask(config), persistent=False)
        with torch.device("cpu"):  # also when the model is built on the meta device (artifact checks)
            self.loss_start = int(loss_mask(config).nonzero()[0])
        """The first window position that is a loss target (the current step's first action token)."""
        self.apply(self._init_weights)
        # The context path multiplies several projections; with GPT-style 0.02 init its signal starts ~1e-4 of
        # the residual stream and is learned far more slowly than with PyTorch's default (fan-in) init.
        for part in (self.encoder, self.aggregator):
            for module in part.modules() if part is not None else ():
                if isinstance(module, nn.Linear):
                    module.reset_parameters()

    def _head_mask(self) -> torch.Tensor:
        """(C, V) bool: the values the token predicted by head c can take."""
        cfg = self.config
        c, v = cfg.transition_dim, cfg.vocab_size
        allowed = torch.zeros(c, v, dtype=torch.bool)
        for head in range(c):
            col = (head + 1) % c
            is_action = cfg.obs_dim <= col < cfg.obs_dim + cfg.act_dim
            allowed[head, : (cfg.n_actions if cfg.n_actions and is_action else cfg.n_bins)] = True
        return allowed

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, 0.0, 0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, 0.0, 0.02)

    # ------------------------------------------------------------------ pieces
    def embed(self, tokens: torch.Tensor, agent: torch.Tensor, start: int) -> torch.Tensor:
        """Tokens (N, T) of agents ``agent`` (N,) starting at window position ``start`` -> (N, T, D)."""
        c, v = self.config.transition_dim, self.config.vocab_size
        t = tokens.shape[1]
        cols = (torch.arange(start, start + t, device=tokens.device) % c)[None, :]  # (1, T)
        tokens = tokens.masked_fill(self.is_rtg[cols], 0)  # reward-to-go inputs are placeholders
        ids = (agent[:, None] * c + cols) * v + tokens
        return self.drop(self.tok_emb(ids) + self.pos_emb[:, start : start + t])

    def key_ok(self, token_valid: torch.Tensor, start: int) -> torch.Tensor:
        """(N, T) valid tokens -> (N, T) tokens other tokens may attend (valid and not reward-to-go)."""
        c = self.config.transition_dim
        cols = torch.arange(start, start + token_valid.shape[1], device=token_valid.device) % c
        return token_valid & ~self.is_rtg[cols][None, :]

    def token_valid(self, step_valid: torch.Tensor, length: int) -> torch.Tensor:
        """(N, S) step validity -> (N, length) token validity."""
        return step_valid.repeat_interleave(self.config.transition_dim, dim=-1)[:, :length]

    def trunk(self, tokens: torch.Tensor, agent: torch.Tensor, token_valid: torch.Tensor) -> torch.Tensor:
        """The transformer module over full sequences from position 0: (N, T) -> embeddings (N, T, D)."""
        x = self.embed(tokens, agent, 0)
        mask = attention_mask(self.key_ok(token_valid, 0), token_valid)
        for block in self.blocks:
            x = block(x, mask)
        return self.ln_f(x)

    def send_context(self, emb: torch.Tensor, step_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """An agent's outgoing context from its history embeddings.

        ``emb`` (N, >= T_p*C, D) trajectory embeddings (only the T_p history steps are read), ``step_valid``
        (N, >= T_p) -> messages (N, Tc, n_adj, D) and their validity (N, Tc).
        """
        cfg = self.config
        if self.encoder is None:
            raise ValueError("a model with context='none' sends no context")
        tp, c, m = cfg.context_len, cfg.transition_dim, cfg.obs_dim + cfg.act_dim
        hist = emb[:, : tp * c].reshape(emb.shape[0], tp, c, emb.shape[-1])[:, :, :m]  # (N, T_p, M, D)
        valid = step_valid[:, :tp]
        if isinstance(self.encoder, MLPContextEncoder):
            return self.encoder(hist, valid), valid.any(dim=1, keepdim=True)
        return self.encoder(hist), valid

    def receive_context(self, messages: torch.Tensor, valid: torch.Tensor) -> ContextKV | None:
        """Messages of every agent (B, A, Tc, n_adj, D) -> each agent's prepared context, rows (B*A)."""
        if self.aggregator is None:
            return None
        ctx, ok = route_context(messages, valid, self.routing)  # (B, A, K, D), (B, A, K)
        return self.aggregator.prepare(ctx.flatten(0, 1), ok.flatten(0, 1))

    def decode(self, emb: torch.Tensor, start: int, ctx: ContextKV | None) -> torch.Tensor:
        """Embeddings (N, T, D) at window positions start.. -> next-token logits (N, T, V)."""
        if self.aggregator is not None and ctx is not None:
            emb = self.aggregator(emb, ctx)
        h = F.gelu(self.dec_fc(self.dec_ln(emb)))  # (N, T, D)
        c = self.config.transition_dim
        cols = torch.arange(start, start + emb.shape[1], device=emb.device) % c
        if emb.shape[1] == 1:
            logits = h[:, 0] @ self.head_w[cols[0]] + self.head_b[cols[0]]  # (N, V)
            logits = logits[:, None]
        else:
            logits = torch.einsum("ntd,tdv->ntv", h, self.head_w[cols]) + self.head_b[cols]
        return logits.masked_fill(~self.head_mask[cols], float("-inf"))

    # ------------------------------------------------------------------ training forward
    def forward(
        self, tokens: torch.Tensor, step_valid: torch.Tensor, weights: torch.Tensor | None = None,
        all_logits: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Full windows of every agent.

        ``tokens`` (B, A, L) int64 with L = block_size, ``step_valid`` (B, S) or (B, A, S) bool ->
        ``(logits (B, A, L, V), loss)``; logits at position p predict token p+1; the loss is eq. (4) summed
        over agents and averaged over loss tokens. With ``all_logits=False`` (training) only the positions that
        predict a loss token are decoded, the same loss at a fraction of the decoder's cost, and the logits
        returned are those of positions ``loss_start - 1 .. L-2``.
        """
        cfg = self.config
        b, a, length = tokens.shape
        if a != cfg.n_agents or length != cfg.block_size:
            raise ValueError(f"tokens: expected shape (B, {cfg.n_agents}, {cfg.block_size}), got {tuple(tokens.shape)}")
        if step_valid.dim() == 2:
            step_valid = step_valid[:, None].expand(b, a, -1)
        flat_valid = step_valid.reshape(b * a, -1)
        agent = torch.arange(a, device=tokens.device).repeat(b)  # (B*A,)
        emb = self.trunk(tokens.reshape(b * a, length), agent, self.token_valid(flat_valid, length))
        ctx = None
        if self.aggregator is not None:
            msg, msg_ok = self.send_context(emb, flat_valid)
            ctx = self.receive_context(msg.view(b, a, *msg.shape[1:]), msg_ok.view(b, a, -1))
        start = 0 if all_logits else self.loss_start - 1
        logits = self.decode(emb[:, start : length - 1], start, ctx).view(b, a, length - 1 - start, -1)
        if weights is None:
            weights = column_weights(cfg).to(tokens.device)
        loss = self._loss(logits, tokens[:, :, start + 1 :], weights[start + 1 :], start + 1)
        if all_logits:  # the last position predicts nothing inside the window
            logits = torch.cat([logits, self.decode(emb[:, length - 1 :], length - 1, ctx).view(b, a, 1, -1)], dim=2)
        return logits, loss


    def loss(self, logits: torch.Tensor, tokens: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Eq. (4) of full-window logits (B, A, L, V) against tokens (B, A, L) with per-position weights (L,)."""
        return self._loss(logits[:, :, :-1], tokens[:, :, 1:], weights[1:], 1)

    def _loss(self, pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, first: int) -> torch.Tensor:
        """Logits (B, A, T, V) predicting ``target`` (B, A, T), the tokens at window positions first.."""
        b, a, t = target.shape
        ce = F.cross_entropy(pred.float().flatten(0, 2), target.flatten(), reduction="none").view(b, a, t)
        w = (self.loss_mask[first : first + t] * weights).to(ce.dtype)  # (T,)
        return (ce * w).sum() / (w.sum() * b * a)

    # ------------------------------------------------------------------ planning pieces
    def prefix(
        self, tokens: torch.Tensor, agent: torch.Tensor, step_valid: torch.Tensor, capacity: int | None = None
    ) -> tuple[torch.Tensor, KVCache]:
        """Encode a window prefix once: tokens (N, T0) from position 0 -> (embeddings (N, T0, D), cache)."""
        n, t0 = tokens.shape
        capacity = capacity or self.config.block_size
        token_valid = self.token_valid(step_valid, t0)
        cache = KVCache.empty(self.config, n, capacity, tokens.device, self.pos_emb.dtype)
        x = self.embed(tokens, agent, 0)
        mask = attention_mask(self.key_ok(token_valid, 0), token_valid)
        for i, block in enumerate(self.blocks):
            x = cast(Block, block).forward_cached(x, cache, i, mask)  # writes keys/values at positions 0..T0
        cache.key_ok[:, :t0] = self.key_ok(token_valid, 0)
        cache.length = t0
        return self.ln_f(x), cache

    def extend(self, tokens: torch.Tensor, agent: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Append valid tokens (N, t) at ``cache.length`` -> their embeddings (N, t, D); the cache grows by t."""
        n, t = tokens.shape
        start = cache.length
        if start + t > cache.capacity:
            raise ValueError(f"cache holds {cache.capacity} tokens; cannot append {t} at {start}")
        x = self.embed(tokens, agent, start)
        cache.key_ok[:, start : start + t] = self.key_ok(
            torch.ones(n, t, dtype=torch.bool, device=tokens.device), start
        )
        causal = torch.ones(t, start + t, dtype=torch.bool, device=tokens.device).tril(diagonal=start)  # (t, L)
        mask = (cache.key_ok[:, None, : start + t] & causal[None])[:, None]  # (N, 1, t, L)
        for i, block in enumerate(self.blocks):
            x = cast(Block, block).forward_cached(x, cache, i, mask)
        cache.length = start + t
        return self.ln_f(x)
