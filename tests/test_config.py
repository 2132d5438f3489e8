"""Configs: validation naming the bad field, symmetric adjacency, exact to_dict/from_dict round trips."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from comat_core.config import ContextKind, EnvSpec, ModelConfig, TrainConfig, cyclic_neighbours, validate_neighbours


@pytest.mark.parametrize(
    ("n_agents", "expected"),
    [
        (1, ((),)),
        (2, ((1,), (0,))),
        (3, ((1, 2), (0, 2), (0, 1))),
        (4, ((1, 3), (0, 2), (1, 3), (0, 2))),
    ],
)
def test_cyclic_neighbours_are_i_minus_and_plus_one(n_agents: int, expected: tuple[tuple[int, ...], ...]) -> None:
    assert cyclic_neighbours(n_agents) == expected
    validate_neighbours(expected, n_agents)


def test_empty_neighbours_default_to_cyclic() -> None:
    cfg = ModelConfig(n_agents=5, obs_dim=2, act_dim=1)
    assert cfg.neighbours == cyclic_neighbours(5)
    assert cfg.n_adj == 2


@pytest.mark.parametrize(
    ("neighbours", "message"),
    [
        (((1,), ()), "symmetric"),
        (((1, 2), (0,), (1,)), "symmetric"),
        (((0,), ()), "own neighbour"),
        (((1, 1), (0,)), "duplicate"),
        (((5,), ()), "outside"),
        (((1,),), "one list per agent"),
    ],
)
def test_bad_adjacency_is_rejected(neighbours: tuple[tuple[int, ...], ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ModelConfig(n_agents=2 if len(neighbours) != 3 else 3, obs_dim=2, act_dim=1, neighbours=neighbours)
    with pytest.raises(ValueError, match=message):
        EnvSpec(name="x", n_agents=2 if len(neighbours) != 3 else 3, obs_dim=2, act_dim=1, neighbours=neighbours)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"n_agents": 0}, "n_agents"),
        ({"obs_dim": 0}, "obs_dim"),
        ({"n_bins": 0}, "n_bins"),
        ({"n_embd": 0}, "n_embd"),
        ({"n_layer": 0}, "n_layer"),
        ({"n_head": 0}, "n_head"),
        ({"n_embd": 10, "n_head": 4}, "n_head"),
        ({"context_len": -1}, "context_len"),
        ({"horizon": -1}, "horizon"),
        ({"context": "gru"}, "context"),
        ({"context_len": 0}, "context_len"),
        ({"dropout": 1.0}, "dropout"),
        ({"dropout": -0.1}, "dropout"),
        ({"n_actions": 5, "act_dim": 2}, "act_dim"),
    ],
)
def test_invalid_model_config_names_the_field(overrides: dict[str, Any], field: str) -> None:
    base: dict[str, Any] = dict(n_agents=2, obs_dim=3, act_dim=1, n_embd=16, n_head=2)
    base.update(overrides)
    with pytest.raises(ValueError, match=field):
        ModelConfig(**base)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"batch_size": 0}, "batch_size"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"epochs": 0.0, "max_steps": 0}, "max_steps"),
        ({"val_fraction": 1.0}, "val_fraction"),
        ({"val_fraction": -0.1}, "val_fraction"),
        ({"precision": "fp16"}, "precision"),
        ({"rtg_discount": 0.0}, "rtg_discount"),
        ({"rtg_discount": 1.5}, "rtg_discount"),
    ],
)
def test_invalid_train_config_names_the_field(overrides: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        TrainConfig(**overrides)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"n_agents": 0}, "n_agents"),
        ({"obs_dim": 0}, "obs_dim"),
        ({"action_kind": "hybrid"}, "action_kind"),
        ({"action_kind": "discrete", "n_actions": 1}, "n_actions"),
    ],
)
def test_invalid_env_spec_names_the_field(overrides: dict[str, Any], field: str) -> None:
    base: dict[str, Any] = dict(name="x", n_agents=2, obs_dim=3, act_dim=1)
    base.update(overrides)
    with pytest.raises(ValueError, match=field):
        EnvSpec(**base)


def test_from_dict_rejects_unknown_keys() -> None:
    data = ModelConfig(n_agents=2, obs_dim=3, act_dim=1).to_dict()
    data["n_embed"] = 64
    with pytest.raises(ValueError, match="n_embed"):
        ModelConfig.from_dict(data)


def _symmetric_neighbours(n_agents: int, edges: list[tuple[int, int]]) -> tuple[tuple[int, ...], ...]:
    adj: list[set[int]] = [set() for _ in range(n_agents)]
    for i, j in edges:
        if i % n_agents != j % n_agents:
            adj[i % n_agents].add(j % n_agents)
            adj[j % n_agents].add(i % n_agents)
    return tuple(tuple(sorted(a)) for a in adj)


@st.composite
def model_configs(draw: st.DrawFn) -> ModelConfig:
    n_agents = draw(st.integers(1, 6))
    n_head = draw(st.sampled_from([1, 2, 4]))
    n_actions = draw(st.sampled_from([0, 0, 3, 150]))
    context: ContextKind = draw(st.sampled_from(["attention", "mlp", "none"]))
    edges = draw(st.lists(st.tuples(st.integers(0, 5), st.integers(0, 5)), max_size=8))
    neighbours = _symmetric_neighbours(n_agents, edges) if draw(st.booleans()) else ()
    return ModelConfig(
        n_agents=n_agents,
        obs_dim=draw(st.integers(1, 20)),
        act_dim=1 if n_actions else draw(st.integers(1, 8)),
        n_bins=draw(st.integers(1, 200)),
        n_actions=n_actions,
        context_len=draw(st.integers(1 if context != "none" else 0, 6)),
        horizon=draw(st.integers(0, 4)),
        n_embd=n_head * draw(st.integers(1, 32)),
        n_layer=draw(st.integers(1, 6)),
        n_head=n_head,
        dropout=draw(st.floats(0.0, 0.9)),
        context=context,
        neighbours=neighbours,
    )


@given(model_configs())
def test_model_config_round_trips_through_json(cfg: ModelConfig) -> None:
    data = json.loads(json.dumps(cfg.to_dict()))
    again = ModelConfig.from_dict(data)
    assert again == cfg
    assert again.block_size == cfg.block_size


@given(
    batch_size=st.integers(1, 1024),
    learning_rate=st.floats(1e-6, 1.0),
    epochs=st.floats(0.1, 100.0),
    max_steps=st.integers(0, 10_000),
    betas=st.tuples(st.floats(0.0, 0.999), st.floats(0.0, 0.999)),
    val_fraction=st.floats(0.0, 0.99),
    precision=st.sampled_from(["fp32", "bf16"]),
    rtg_discount=st.floats(0.01, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_train_config_round_trips_through_json(**fields: Any) -> None:
    cfg = TrainConfig(**fields)
    again = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


@given(
    n_agents=st.integers(1, 8),
    discrete=st.booleans(),
    n_actions=st.integers(2, 20),
    obs_dim=st.integers(1, 30),
    act_dim=st.integers(1, 8),
)
def test_env_spec_round_trips_and_feeds_model_config(
    n_agents: int, discrete: bool, n_actions: int, obs_dim: int, act_dim: int
) -> None:
    spec = EnvSpec(
        name="env", n_agents=n_agents, obs_dim=obs_dim, act_dim=1 if discrete else act_dim,
        action_kind="discrete" if discrete else "continuous", n_actions=n_actions if discrete else 0,
    )
    assert EnvSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    cfg = ModelConfig.for_env(spec, n_embd=16, n_head=2)
    assert cfg.neighbours == spec.neighbours
    assert cfg.n_actions == (n_actions if discrete else 0)
    assert cfg.transition_dim == obs_dim + cfg.act_dim + 2
