"""Per-agent quantile tokenizer: round trip within a bin width, discrete pass-through, exact JSON round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from comat_core.data.synthetic import make_coupled_dataset
from comat_core.tokenizer import Tokenizer, constant_obs_columns, dataset_columns


@st.composite
def column_data(draw: st.DrawFn) -> tuple[np.ndarray, int, int, int]:
    n = draw(st.integers(2, 60))
    a = draw(st.integers(1, 4))
    obs_dim = draw(st.integers(1, 4))
    act_dim = draw(st.integers(1, 3))
    n_bins = draw(st.integers(2, 20))
    values = draw(
        hnp.arrays(np.float64, (n, a, obs_dim + act_dim + 2),
                   elements=st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32))
    )
    return values, obs_dim, act_dim, n_bins


@given(column_data())
def test_round_trip_within_a_bin_width(data: tuple[np.ndarray, int, int, int]) -> None:
    values, obs_dim, act_dim, n_bins = data
    tok = Tokenizer.fit(values, obs_dim, act_dim, n_bins)
    tokens = tok.encode(values)
    assert tokens.dtype == np.int64 and tokens.shape == values.shape
    assert tokens.min() >= 0 and tokens.max() < n_bins
    decoded = tok.decode(tokens)
    # the bin a value fell into, per agent and column: its width bounds the decoding error
    agent = np.arange(values.shape[1])[:, None]
    col = np.arange(values.shape[2])[None, :]
    lo = tok.edges[agent, col, tokens]
    hi = tok.edges[agent, col, tokens + 1]
    assert np.all(values >= lo - 1e-9) and np.all(values <= hi + 1e-9)
    assert np.all(np.abs(decoded - values) <= (hi - lo) / 2 + 1e-9)


@given(column_data(), st.floats(-1e4, 1e4, allow_nan=False))
def test_out_of_range_values_go_to_the_edge_bins(data: tuple[np.ndarray, int, int, int], shift: float) -> None:
    values, obs_dim, act_dim, n_bins = data
    tok = Tokenizer.fit(values, obs_dim, act_dim, n_bins)
    big = np.full(values.shape[1:], 1e9)
    assert (tok.encode(big) == n_bins - 1).all()
    assert (tok.encode(-big) == 0).all()
    tokens = tok.encode(values + shift)
    assert tokens.min() >= 0 and tokens.max() < n_bins


@given(column_data())
def test_json_round_trip_is_exact(data: tuple[np.ndarray, int, int, int]) -> None:
    values, obs_dim, act_dim, n_bins = data
    tok = Tokenizer.fit(values, obs_dim, act_dim, n_bins)
    again = Tokenizer.from_dict(json.loads(json.dumps(tok.to_dict())))
    np.testing.assert_array_equal(again.edges, tok.edges)
    np.testing.assert_array_equal(again.encode(values), tok.encode(values))
    np.testing.assert_array_equal(again.decode(tok.encode(values)), tok.decode(tok.encode(values)))
    assert (again.obs_dim, again.act_dim, again.n_actions) == (obs_dim, act_dim, 0)


def test_quantile_bins_are_balanced() -> None:
    rng = np.random.default_rng(0)
    values = rng.exponential(size=(4000, 1, 5))
    tok = Tokenizer.fit(values, 2, 1, n_bins=10)
    counts = np.stack([np.bincount(tok.encode(values)[:, 0, c], minlength=10) for c in range(5)])
    assert counts.min() >= 380 and counts.max() <= 420


def test_bins_are_fitted_per_agent() -> None:
    rng = np.random.default_rng(0)
    values = rng.uniform(0, 1, size=(500, 2, 5))
    values[:, 1] = values[:, 0] * 100.0  # agent 1: the same draws over a range a hundred times wider
    tok = Tokenizer.fit(values, 2, 1, n_bins=8)
    assert not np.allclose(tok.edges[0], tok.edges[1])
    np.testing.assert_allclose(tok.edges[1], tok.edges[0] * 100.0, rtol=1e-9)
    # the same value lands in different bins for the two agents; each agent uses all its bins
    same = np.full((2, 5), 0.9)
    tokens = tok.encode(same)
    assert (tokens[0] == 7).all() and (tokens[1] == 0).all()
    encoded = tok.encode(values)
    for agent in range(2):
        assert len(np.unique(encoded[:, agent, 0])) == 8


def test_discrete_actions_pass_through() -> None:
    ds = make_coupled_dataset(n_agents=2, obs_dim=3, n_episodes=4, episode_len=10, discrete=True, n_actions=5)
    cols = dataset_columns(ds.observations, ds.actions, ds.rewards, ds.reward_to_go())
    assert cols.shape == (40, 2, 3 + 1 + 2)
    tok = Tokenizer.fit(cols, obs_dim=3, act_dim=1, n_bins=4, n_actions=5)
    tokens = tok.encode(cols)
    np.testing.assert_array_equal(tokens[..., 3], ds.actions)
    np.testing.assert_array_equal(tok.decode(tokens)[..., 3], ds.actions)
    assert tokens[..., [0, 1, 2, 4, 5]].max() < 4
    again = Tokenizer.from_dict(json.loads(json.dumps(tok.to_dict())))
    np.testing.assert_array_equal(again.encode(cols), tokens)
    bad = cols.copy()
    bad[0, 0, 3] = 5
    with pytest.raises(ValueError, match=r"discrete actions must lie in \[0, 5\)"):
        tok.encode(bad)


def test_dataset_columns_layout() -> None:
    ds = make_coupled_dataset(n_agents=3, obs_dim=2, act_dim=2, n_episodes=2, episode_len=4)
    rtg = ds.reward_to_go()
    cols = dataset_columns(ds.observations, ds.actions, ds.rewards, rtg)
    np.testing.assert_array_equal(cols[..., :2], ds.observations)
    np.testing.assert_array_equal(cols[..., 2:4], ds.actions)
    for agent in range(3):
        np.testing.assert_array_equal(cols[:, agent, 4], ds.rewards)
        np.testing.assert_array_equal(cols[:, agent, 5], rtg)


def test_shape_errors_quote_the_shape() -> None:
    tok = Tokenizer.fit(np.random.default_rng(0).normal(size=(20, 2, 5)), 2, 1, n_bins=4)
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 2, 5\), got \(3, 5\)"):
        tok.encode(np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"got \(2, 4\)"):
        tok.decode(np.zeros((2, 4), np.int64))
    with pytest.raises(ValueError, match="n_bins"):
        Tokenizer.fit(np.zeros((20, 2, 5)), 2, 1, n_bins=1)
    data = tok.to_dict()
    data["format"] = "pickle"
    with pytest.raises(ValueError, match="unknown format"):
        Tokenizer.from_dict(data)


@st.composite
def data_with_constant_columns(draw: st.DrawFn) -> tuple[np.ndarray, int, int, int]:
    """Columns (N, A, obs_dim + act_dim + 2), some of whose observation columns hold one value per agent."""
    values, obs_dim, act_dim, n_bins = draw(column_data())
    mask = np.array(draw(st.lists(st.booleans(), min_size=obs_dim, max_size=obs_dim)))
    per_agent = draw(hnp.arrays(np.float64, (values.shape[1], obs_dim),
                                elements=st.floats(-1e3, 1e3, allow_nan=False, width=32)))
    cols = np.flatnonzero(mask)
    values[:, :, cols] = per_agent[:, cols]
    return values, obs_dim, act_dim, n_bins


@given(data_with_constant_columns())
def test_dropped_constant_columns_round_trip_exactly(data: tuple[np.ndarray, int, int, int]) -> None:
    values, obs_dim, act_dim, n_bins = data
    constant = constant_obs_columns(values[..., :obs_dim])
    tok = Tokenizer.fit(values, obs_dim, act_dim, n_bins, drop=True)
    again = Tokenizer.from_dict(json.loads(json.dumps(tok.to_dict())))
    kept = np.flatnonzero(~constant) if (~constant).any() else np.zeros(1, np.int64)
    np.testing.assert_array_equal(again.kept_columns, kept)
    tokens = again.encode(values)
    assert tokens.shape == (*values.shape[:2], len(kept) + act_dim + 2) and tokens.max() < n_bins
    decoded = again.decode(tokens)
    assert decoded.shape == values.shape
    dropped = np.setdiff1d(np.arange(obs_dim), kept)
    np.testing.assert_array_equal(decoded[..., dropped], values[..., dropped])  # exactly
    plain = Tokenizer.fit(values, obs_dim, act_dim, n_bins)  # the kept columns as without dropping
    rest = np.concatenate([kept, np.arange(obs_dim, values.shape[2])])
    np.testing.assert_array_equal(tokens, plain.encode(values)[..., rest])
    np.testing.assert_array_equal(decoded[..., rest], plain.decode(plain.encode(values))[..., rest])
