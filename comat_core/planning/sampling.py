"""Small sampling helpers of the beam search (pure functions on logits)."""

from __future__ import annotations

import torch


def filter_cdf(logits: torch.Tensor, threshold: float) -> torch.Tensor:
    """The Trajectory Transformer's cdf filtering: drop the least likely tokens whose probabilities add up to
    less than ``threshold`` (0.6 keeps the likely tokens that hold the top 40% of the mass or a little more; 0
    keeps every token); the most likely token is always kept. (N, V) -> (N, V)."""
    probs = logits.float().softmax(dim=-1)
    sorted_probs, order = probs.sort(dim=-1)  # ascending
    drop_sorted = _dropped(sorted_probs, threshold)
    drop = torch.zeros_like(drop_sorted).scatter(-1, order, drop_sorted)
    return logits.masked_fill(drop, float("-inf"))


def _dropped(sorted_probs: torch.Tensor, threshold: float) -> torch.Tensor:
    """Which of the ascending probabilities (N, V) :func:`filter_cdf` drops: those whose running sum is below
    ``threshold``, never the last (most likely) one."""
    drop = sorted_probs.cumsum(dim=-1) < threshold
    drop[:, -1] = False
    return drop


def sample(logits: torch.Tensor, uniform: torch.Tensor, cdf: float | None = None) -> torch.Tensor:
    """One token per row from (N, V) logits by inverse-CDF sampling with the row's uniform draw ``uniform`` (N,)
    in [0, 1), optionally cdf-filtered (see :func:`filter_cdf`). Returns (N,) int64.

    The caller supplies the draws, so a row's token depends only on its own logits and its own draw: a search can
    take each agent's draws from that agent's own generator and stay reproducible whatever shares the batch.
    With a cdf threshold the filtering and the sampling share one sort (ascending probabilities).
    """
    probs = logits.float().softmax(dim=-1)  # (N, V)
    order = None
    if cdf is not None:
        probs, order = probs.sort(dim=-1)  # ascending
        probs = probs.masked_fill(_dropped(probs, cdf), 0.0)
    cum = probs.cumsum(dim=-1)
    target = uniform.to(cum.dtype)[:, None] * cum[:, -1:]  # (N, 1)
    # The first token whose cumulative mass exceeds the target; a zero-probability token never is that first one.
    index = torch.searchsorted(cum, target, right=True).clamp_(max=logits.shape[-1] - 1)  # (N, 1)
    return (index if order is None else order.gather(1, index))[:, 0]


def expectation(logits: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Expected value of (N, V) logits over per-row bin centres (N, V). Returns (N,) float32.

    The sum runs in float64: a float32 sum's order (and so its last bit) can change with the number of rows,
    and a row's value must not depend on what shares its batch."""
    probs = logits.float().softmax(dim=-1)
    return (probs.double() * centers.double()).sum(dim=-1).float()
