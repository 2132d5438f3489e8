"""Training windows and the loss mask of eq. (4), checked against constructions written out by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import random_tokens, tiny_config, tiny_model

from comat_core.config import ModelConfig
from comat_core.data.dataset import MultiAgentDataset
from comat_core.training.windows import WindowSampler, column_weights, loss_mask, window_starts

MASK_CONFIGS = [
    tiny_config(),
    tiny_config(n_agents=3, context_len=5, horizon=3, obs_dim=4, act_dim=1),
    tiny_config(context_len=1, horizon=0),
    tiny_config(context="none", context_len=0, horizon=2),
    tiny_config(act_dim=1, n_actions=9),
]


def eq4_targets(config: ModelConfig) -> set[int]:
    """Window positions of eq. (4)'s predicted tokens, enumerated step by step.

    With t_s the window's current step (index T_p): the observation tokens of t_s+1..t_s+T_h and the action,
    reward and reward-to-go tokens of t_s..t_s+T_h. Nothing of the history, and not o_{t_s}.
    """
    c, m_o, m_a = config.transition_dim, config.obs_dim, config.act_dim
    t_s = config.context_len
    out: set[int] = set()
    for t in range(t_s + 1, t_s + config.horizon + 1):
        out.update(t * c + j for j in range(m_o))
    for t in range(t_s, t_s + config.horizon + 1):
        out.update(t * c + m_o + k for k in range(m_a))
        out.add(t * c + m_o + m_a)  # r_t
        out.add(t * c + m_o + m_a + 1)  # R_t
    return out


@pytest.mark.parametrize("config", MASK_CONFIGS, ids=lambda c: f"Tp{c.context_len}-Th{c.horizon}-C{c.transition_dim}")
def test_loss_mask_is_exactly_eq4(config: ModelConfig) -> None:
    mask = loss_mask(config)
    assert mask.dtype == torch.bool and mask.shape == (config.block_size,)
    assert set(mask.nonzero().flatten().tolist()) == eq4_targets(config)
    expected = config.horizon * config.obs_dim + (config.horizon + 1) * (config.act_dim + 2)
    assert int(mask.sum()) == expected
    assert not mask[: (config.context_len + 1) * config.transition_dim - config.act_dim - 2].any()


def test_column_weights_follow_the_columns() -> None:
    config = tiny_config(obs_dim=3, act_dim=2)
    w = column_weights(config, action=2.0, reward=3.0, value=4.0).view(config.window_steps, -1)
    assert w.shape == (config.window_steps, 7)
    for row in w:
        assert row.tolist() == [1.0, 1.0, 1.0, 2.0, 2.0, 3.0, 4.0]


@pytest.mark.parametrize("config", MASK_CONFIGS[:3], ids=["tiny", "paper-shape", "no-horizon"])
def test_model_loss_is_weighted_cross_entropy_over_eq4_tokens(config: ModelConfig) -> None:
    model = tiny_model(config)
    tokens = random_tokens(config, batch=3)
    valid = torch.ones(3, config.window_steps, dtype=torch.bool)
    weights = column_weights(config, action=2.0, reward=0.5, value=3.0)
    logits, loss = model(tokens, valid, weights)
    targets = sorted(eq4_targets(config))
    total, norm = torch.zeros(()), 0.0
    for p in targets:  # logits at p - 1 predict token p
        ce = F.cross_entropy(logits[:, :, p - 1].flatten(0, 1), tokens[:, :, p].flatten(), reduction="sum")
        total = total + weights[p] * ce
        norm += float(weights[p]) * 3 * config.n_agents
    torch.testing.assert_close(loss, total / norm, rtol=1e-5, atol=1e-6)


def _dataset(lengths: list[int], n_agents: int = 2) -> MultiAgentDataset:
    n = sum(lengths)
    rng = np.random.default_rng(0)
    truncations = np.zeros(n, bool)
    truncations[np.cumsum(lengths) - 1] = True
    return MultiAgentDataset(
        observations=rng.normal(size=(n, n_agents, 3)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(n, n_agents, 2)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        terminals=np.zeros(n, bool),
        truncations=truncations,
    )


def test_window_starts_stay_inside_episodes() -> None:
    ds = _dataset([6, 2, 1, 5])
    starts, ends = ds.episode_bounds()
    t_s, ep = window_starts(starts, ends, horizon=1)
    # every t_s with t_s + T_h inside its episode; the 1-step episode (index 8) has none
    assert t_s.tolist() == [0, 1, 2, 3, 4, 6, 9, 10, 11, 12]
    assert ep.tolist() == [0] * 5 + [6] + [9] * 4
    t_s, _ = window_starts(starts, ends, horizon=0)
    assert t_s.tolist() == list(range(14))
    empty_t, empty_ep = window_starts(starts, ends, horizon=10)
    assert empty_t.size == 0 and empty_ep.size == 0


@pytest.mark.parametrize(("context_len", "horizon"), [(2, 1), (5, 3), (1, 0)])
def test_windows_mask_missing_history_and_never_cross_episodes(context_len: int, horizon: int) -> None:
    config = tiny_config(context_len=context_len, horizon=horizon)
    ds = _dataset([7, 3, 9])
    starts, ends = ds.episode_bounds()
    c = config.transition_dim
    # distinct token per (step, agent, column) so every gathered token says where it came from
    table = np.arange(ds.n_steps * 2 * c, dtype=np.int64).reshape(ds.n_steps, 2, c) % 30_000 + 1
    t_s, ep = window_starts(starts, ends, horizon)
    sampler = WindowSampler(table, t_s, ep, config)
    batch = sampler.gather(torch.arange(len(sampler)))
    assert batch.tokens.shape == (len(t_s), 2, config.block_size)
    assert batch.step_valid.shape == (len(t_s), config.window_steps)
    ep_end = {int(s): int(e) for s, e in zip(starts, ends, strict=True)}
    for b, (t, s) in enumerate(zip(t_s.tolist(), ep.tolist(), strict=True)):
        n_missing = max(0, context_len - (t - s))
        expected_valid = [False] * n_missing + [True] * (config.window_steps - n_missing)
        assert batch.step_valid[b].tolist() == expected_valid
        assert t + horizon < ep_end[s]
        window = batch.tokens[b].view(2, config.window_steps, c)
        for k in range(config.window_steps):
            step = t - context_len + k
            if k < n_missing:
                assert (window[:, k] == 0).all()
            else:
                assert s <= step < ep_end[s]
                np.testing.assert_array_equal(window[:, k].numpy(), table[step])


def test_sampler_rejects_wrong_token_shape() -> None:
    config = tiny_config()
    with pytest.raises(ValueError, match=r"expected shape \(N, n_agents, 7\), got \(4, 2, 6\)"):
        WindowSampler(np.zeros((4, 2, 6), np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64), config)


def test_short_histories_look_like_an_episode_start() -> None:
    from comat_core.training.windows import history_drops

    config = tiny_config(n_agents=2, context_len=3, horizon=1)
    tokens = np.arange(40 * 2 * config.transition_dim).reshape(40, 2, config.transition_dim) % config.n_bins + 1
    sampler = WindowSampler(tokens, np.array([10, 20, 30]), np.array([0, 0, 0]), config)
    batch = sampler.gather(torch.tensor([0, 1, 2]), torch.tensor([0, 2, 3]))
    assert batch.step_valid.tolist() == [[True] * 5, [False, False, True, True, True], [False] * 3 + [True] * 2]
    c = config.transition_dim
    assert (batch.tokens[1, :, : 2 * c] == 0).all() and (batch.tokens[1, :, 2 * c :] > 0).all()
    assert history_drops(8, 3, 0.0, torch.Generator()) is None
    drops = history_drops(1000, 3, 0.25, torch.Generator().manual_seed(0))
    assert drops is not None and set(drops.tolist()) == {0, 1, 2, 3}
    assert 0.2 < float((drops > 0).float().mean()) < 0.3


def test_start_windows_fill_their_share_of_every_batch() -> None:
    from comat_core.config import TrainConfig
    from comat_core.training.train import batch_windows

    config = tiny_config(n_agents=2, context_len=2, horizon=1)
    t_s = np.concatenate([np.arange(0, 99), np.arange(100, 199)])
    ep = np.concatenate([np.zeros(99, np.int64), np.full(99, 100)])
    sampler = WindowSampler(np.zeros((200, 2, config.transition_dim), np.int64), t_s, ep, config)
    starts = sampler.near_start(10)
    assert sorted((t_s[starts] - ep[starts]).tolist()) == sorted(list(range(10)) * 2)
    train = TrainConfig(batch_size=40, start_fraction=0.25, short_history=0.5, seed=3)
    index, drops = batch_windows(7, train, len(sampler), starts, config.context_len)
    assert set(index[:10].tolist()) <= set(starts.tolist()) and drops is not None and len(drops) == 40
    again, _ = batch_windows(7, train, len(sampler), starts, config.context_len)
    assert torch.equal(index, again)  # a pure function of (seed, step)
