"""Training windows and the loss mask of eq. (4)/(5).

A window around step t_s holds ``context_len`` (T_p) history steps, the current step and ``horizon`` (T_h)
future steps of every agent, flattened to ``window_steps * transition_dim`` tokens per agent. The model reads
the whole window and predicts each next token; the loss covers the observation tokens of t_s+1..t_s+T_h and the
action, reward and reward-to-go tokens of t_s..t_s+T_h. Windows near an episode start keep their length: the
missing history steps are marked invalid and masked out of attention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from comat_core.config import ModelConfig
from comat_core.model.objective import column_weights, loss_mask

__all__ = ["WindowBatch", "WindowSampler", "column_weights", "history_drops", "loss_mask", "window_starts"]


def window_starts(starts: np.ndarray, ends: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Every t_s whose T_h future steps stay inside its episode, with that episode's start.

    Returns ``(t_s, episode_start)``, int64 arrays of the same length.
    """
    ts_list, ep_list = [], []
    for s, e in zip(starts, ends, strict=True):
        last = e - 1 - horizon
        if last < s:
            continue
        ts = np.arange(s, last + 1, dtype=np.int64)
        ts_list.append(ts)
        ep_list.append(np.full_like(ts, s))
    if not ts_list:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(ts_list), np.concatenate(ep_list)


@dataclass
class WindowBatch:
    """One batch of windows: tokens (B, A, L) int64 and step validity (B, S) bool."""

    tokens: torch.Tensor
    step_valid: torch.Tensor

    def to(self, device: torch.device | str) -> WindowBatch:
        return WindowBatch(self.tokens.to(device, non_blocking=True), self.step_valid.to(device, non_blocking=True))


class WindowSampler:
    """Gathers windows from a dataset's token array (N, A, transition_dim) by t_s."""

    def __init__(self, tokens: np.ndarray, t_s: np.ndarray, episode_start: np.ndarray, config: ModelConfig) -> None:
        if tokens.ndim != 3 or tokens.shape[2] != config.transition_dim:
            raise ValueError(f"tokens: expected shape (N, n_agents, {config.transition_dim}), got {tokens.shape}")
        self.tokens = torch.as_tensor(tokens.astype(np.int16 if tokens.max() < 2**15 else np.int64))
        self.t_s = torch.as_tensor(t_s)
        self.episode_start = torch.as_tensor(episode_start)
        self.config = config
        self.offsets = torch.arange(-config.context_len, config.horizon + 1)  # (S,)

    def __len__(self) -> int:
        return int(self.t_s.numel())

    def near_start(self, steps: int) -> torch.Tensor:
        """Positions (in this sampler's t_s list) of the windows whose t_s is within ``steps`` of its episode's
        start, int64."""
        return torch.nonzero(self.t_s - self.episode_start < steps).flatten()

    def gather(self, index: torch.Tensor, drop_history: torch.Tensor | None = None) -> WindowBatch:
        """The windows at positions ``index`` of this sampler's t_s list.

        ``drop_history`` (B,) int: how many of each window's oldest history steps to mark invalid as well, so the
        window looks as it would that many steps closer to its episode start (0 keeps it as it is).
        """
        t_s = self.t_s[index]
        steps = t_s[:, None] + self.offsets  # (B, S)
        valid = steps >= self.episode_start[index][:, None]  # (B, S)
        if drop_history is not None:
            valid &= torch.arange(len(self.offsets))[None, :] >= drop_history[:, None]
        tok = self.tokens[steps.clamp(min=0)].long()  # (B, S, A, C)
        tok = tok.masked_fill(~valid[:, :, None, None], 0)
        b, s, a, c = tok.shape
        tok = tok.permute(0, 2, 1, 3).reshape(b, a, s * c)  # (B, A, L)
        return WindowBatch(tok.contiguous(), valid)


def history_drops(n: int, context_len: int, fraction: float, generator: torch.Generator) -> torch.Tensor | None:
    """For ``n`` windows: 0, or with probability ``fraction`` a uniform 1..T_p history steps to drop, (n,) int64."""
    if fraction <= 0 or context_len == 0:
        return None
    cut = torch.rand(n, generator=generator) < fraction
    return torch.randint(1, context_len + 1, (n,), generator=generator) * cut
