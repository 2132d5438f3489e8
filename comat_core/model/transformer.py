"""The transformer module: causal self-attention over one agent's own window, with a key/value cache.

Attention rules (the same in training and in planning):
- causal: a token sees itself and earlier tokens;
- no token attends to a reward-to-go token (its value is unknown for history steps at plan time);
- tokens of invalid (padded) history steps are never attended by valid tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from comat_core.config import ModelConfig
from comat_core.hardware import bf16_attention
from comat_core.model.dropout import Dropout, attention


def attention_mask(key_ok: torch.Tensor, query_ok: torch.Tensor) -> torch.Tensor:
    """Boolean SDPA mask (N, 1, T, T) for a full sequence: True where query q may attend key k.

    ``key_ok`` (N, T) marks attendable keys (valid and not reward-to-go); ``query_ok`` (N, T) marks valid
    queries. An invalid (padded) query may attend any earlier non-reward-to-go token so that its row is never
    empty; its output is never used.
    """
    _n, t = key_ok.shape
    causal = torch.ones(t, t, dtype=torch.bool, device=key_ok.device).tril()  # (T, T)
    allowed = key_ok[:, None, :] | ~query_ok[:, :, None]  # (N, T, T)
    allowed = allowed & causal
    return allowed[:, None]  # (N, 1, T, T)


@dataclass
class KVCache:
    """Per-layer keys and values (N, H, capacity, head_dim) and which cached keys are attendable (N, capacity)."""

    k: list[torch.Tensor]
    v: list[torch.Tensor]
    key_ok: torch.Tensor
    length: int = 0

    @classmethod
    def empty(cls, config: ModelConfig, n: int, capacity: int, device: torch.device, dtype: torch.dtype) -> KVCache:
        hd = config.n_embd // config.n_head
        shape = (n, config.n_head, capacity, hd)
        k = [torch.empty(shape, device=device, dtype=dtype) for _ in range(config.n_layer)]
        v = [torch.empty(shape, device=device, dtype=dtype) for _ in range(config.n_layer)]
        return cls(k=k, v=v, key_ok=torch.zeros(n, capacity, dtype=torch.bool, device=device))

    @property
    def capacity(self) -> int:
        return int(self.key_ok.shape[1])

    def select(self, index: torch.Tensor) -> KVCache:
        """The cache of rows ``index`` (a copy), at the same length."""
        return KVCache([k[index] for k in self.k], [v[index] for v in self.v], self.key_ok[index], self.length)


class CausalSelfAttention(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.n_head = config.n_head
        self.qkv = nn.Linear(config.n_embd, 3 * config.n_embd)
        self.proj = nn.Linear(config.n_embd, config.n_embd)
        self.dropout = config.dropout
        self.resid_drop = Dropout(config.dropout, inplace=True)  # on proj's output, which nothing else reads

    def _heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n, t, d = x.shape
        q, k, v = self.qkv(x).split(d, dim=2)
        shape = (n, t, self.n_head, d // self.n_head)
        return (z.view(shape).transpose(1, 2) for z in (q, k, v))  # type: ignore[return-value]  # (N, H, T, hd)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Full-sequence attention; ``mask`` (N or 1, 1, T, T) bool. Under bf16 on a device where bf16 attention
        is slow (:func:`~comat_core.hardware.bf16_attention`), the attention itself runs in fp32. Without dropout
        (eval, planning, dropout 0) it is SDPA's fused kernel; with dropout on the CPU the explicit blocked
        attention of :func:`~comat_core.model.dropout.attention`, whose dropout masks cost far less."""
        n, t, d = x.shape
        q, k, v = self._heads(x)
        dropout = self.dropout if self.training else 0.0
        if q.dtype == torch.bfloat16 and not bf16_attention(q.device):
            with torch.autocast(q.device.type, enabled=False):  # autocast would cast the operands back to bf16
                y = attention(q.float(), k.float(), v.float(), mask, dropout).to(q.dtype)
        else:
            y = attention(q, k, v, mask, dropout)
        y = y.transpose(1, 2).reshape(n, t, d)  # (N, T, D)
        return self.resid_drop(self.proj(y))

    def forward_cached(self, x: torch.Tensor, cache: KVCache, layer: int, mask: torch.Tensor) -> torch.Tensor:
        """Attend ``x`` (N, t, D) over the cache plus itself, writing its keys/values at ``cache.length``."""
        n, t, d = x.shape
        q, k, v = self._heads(x)
        start, end = cache.length, cache.length + t
        cache.k[layer][:, :, start:end] = k.to(cache.k[layer].dtype)
        cache.v[layer][:, :, start:end] = v.to(cache.v[layer].dtype)
        keys = cache.k[layer][:, :, :end]
        values = cache.v[layer][:, :, :end]
        y = F.scaled_dot_product_attention(q, keys.to(q.dtype), values.to(q.dtype), attn_mask=mask)
        y = y.transpose(1, 2).reshape(n, t, d)  # (N, t, D)
        return self.proj(y)


class MLP(nn.Module):
    def __init__(self, n_embd: int, dropout: float, out: int | None = None) -> None:
        super().__init__()
        self.fc = nn.Linear(n_embd, 4 * n_embd)
        self.proj = nn.Linear(4 * n_embd, out or n_embd)
        self.drop = Dropout(dropout, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.proj(F.gelu(self.fc(x))))


class Block(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.n_embd)
        self.attn = CausalSelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.n_embd)
        self.mlp = MLP(config.n_embd, config.dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        return x + self.mlp(self.ln_2(x))

    def forward_cached(self, x: torch.Tensor, cache: KVCache, layer: int, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn.forward_cached(self.ln_1(x), cache, layer, mask)
        return x + self.mlp(self.ln_2(x))
