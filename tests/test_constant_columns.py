"""Observation columns that never vary drop out of the tokens, losslessly: the tokenizer leaves them out and
restores them on decode, the artifact records them, planning and the REST wire take and return full
observations (a dropped column's value in a request is ignored), and a tiny model trained that way on a tiny
winnable battle (:class:`helpers.Rendezvous`) plays it clearly better than random legal actions."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from helpers import Rendezvous, rendezvous_dataset
from servers import agents_json, rest_server

from comat_core.artifact import LoadedModel, check_artifact, load_artifact, read_manifest
from comat_core.config import ModelConfig, TrainConfig
from comat_core.data.dataset import MultiAgentDataset
from comat_core.episode import AgentState, run_planned_episodes
from comat_core.errors import ArtifactError
from comat_core.planning.planner import Planner, PlannerConfig
from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.registry import Registry
from comat_core.tokenizer import FORMAT, FORMAT_DROPPED, Tokenizer, constant_obs_columns, dataset_columns

SEEDS = list(range(50_000, 50_040))
MARGIN = 0.4
"""Win rate over random legal actions: random play wins about a quarter of these battles, the scripted policy
every one, and its noisy data (30% random actions) about 97%."""


def columns_with_constants(n: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2 agents, 6 obs + 1 action + 2) columns whose obs columns 1 (the same constant for both agents), 3 (a
    constant per agent) and 4 (zero padding) never vary; and the mask of those."""
    rng = np.random.default_rng(seed)
    cols = rng.normal(size=(n, 2, 9))
    cols[:, :, 1] = 0.25
    cols[:, :, 3] = np.array([1.0, -7.5])
    cols[:, :, 4] = 0.0
    return cols, np.array([False, True, False, True, True, False])


def test_constant_columns_drop_out_of_the_tokens_and_come_back_exactly() -> None:
    cols, mask = columns_with_constants()
    np.testing.assert_array_equal(constant_obs_columns(cols[..., :6]), mask)
    tok = Tokenizer.fit(cols, 6, 1, n_bins=10, drop=True)
    assert tok.drops and tok.kept_columns.tolist() == [0, 2, 5] and tok.dropped_columns.tolist() == [1, 3, 4]
    assert (tok.n_obs_tokens, tok.token_dim, tok.transition_dim) == (3, 6, 9)
    tokens = tok.encode(cols)
    assert tokens.shape == (200, 2, 6)
    plain = Tokenizer.fit(cols, 6, 1, n_bins=10)  # the kept columns get the bins they get without dropping
    np.testing.assert_array_equal(tokens, plain.encode(cols)[..., [0, 2, 5, 6, 7, 8]])
    decoded = tok.decode(tokens)
    assert decoded.shape == cols.shape
    np.testing.assert_array_equal(decoded[..., :6][..., mask], cols[..., :6][..., mask])  # exactly, per agent
    np.testing.assert_array_equal(np.delete(decoded, np.flatnonzero(mask), axis=-1),
                                  np.delete(plain.decode(plain.encode(cols)), np.flatnonzero(mask), axis=-1))
    data = json.loads(json.dumps(tok.to_dict()))
    assert data["format"] == FORMAT_DROPPED and data["obs_kept"] == [0, 2, 5]
    assert data["obs_constants"] == [[0.25, 1.0, 0.0], [0.25, -7.5, 0.0]]
    again = Tokenizer.from_dict(data)
    np.testing.assert_array_equal(again.decode(again.encode(cols)), decoded)
    other = cols.copy()
    other[..., np.flatnonzero(mask)] = 3.0  # a dropped column's value is ignored, and reported
    np.testing.assert_array_equal(tok.encode(other), tokens)
    assert tok.off_constant(other[..., :6]).all() and not tok.off_constant(cols[..., :6]).any()


def test_a_drop_names_only_constant_columns_and_keeps_one() -> None:
    cols, mask = columns_with_constants()
    with pytest.raises(ValueError, match=r"drop: observation column\(s\) \[0\] vary"):
        Tokenizer.fit(cols, 6, 1, n_bins=10, drop=mask | np.eye(6, dtype=bool)[0])
    with pytest.raises(ValueError, match="drop: expected a boolean mask"):
        Tokenizer.fit(cols, 6, 1, n_bins=10, drop=np.ones(5, bool))
    flat = cols.copy()
    flat[..., :6] = 1.0
    only = Tokenizer.fit(flat, 6, 1, n_bins=10, drop=True)  # the model needs one observation token
    assert only.kept_columns.tolist() == [0] and only.token_dim == 4
    np.testing.assert_array_equal(only.decode(only.encode(flat))[..., :6], flat[..., :6])
    varying = np.random.default_rng(1).normal(size=(50, 2, 9))  # nothing constant: the plain tokenizer, as before
    assert Tokenizer.fit(varying, 6, 1, n_bins=10, drop=True).to_dict() == Tokenizer.fit(varying, 6, 1, 10).to_dict()


def test_a_tokenizer_without_the_record_keeps_every_column_and_bad_records_name_the_field() -> None:
    cols, _ = columns_with_constants()
    plain = Tokenizer.fit(cols, 6, 1, n_bins=10).to_dict()
    assert plain["format"] == FORMAT and "obs_kept" not in plain
    old = Tokenizer.from_dict(plain)
    assert not old.drops and old.token_dim == old.transition_dim == 9
    data = Tokenizer.fit(cols, 6, 1, n_bins=10, drop=True).to_dict()
    for change, field in [
        (lambda d: d.pop("obs_constants"), "obs_constants"),
        (lambda d: d.update(obs_kept=[0.0, 2.0, 5.0]), "obs_kept"),
        (lambda d: d.update(obs_kept=[0, 5, 2]), "obs_kept"),
        (lambda d: d.update(obs_kept=[0, 2, 6]), "obs_kept"),
        (lambda d: d.update(obs_constants=[[0.25, 1.0], [0.25, -7.5]]), "obs_constants"),
        (lambda d: d.update(obs_kept=[0, 2]), "edges"),
    ]:
        bad = json.loads(json.dumps(data))
        change(bad)
        with pytest.raises(ValueError, match=field):
            Tokenizer.from_dict(bad)


# ---------------------------------------------------------------------- a trained model


@pytest.fixture(scope="module")
def battles() -> MultiAgentDataset:
    return rendezvous_dataset(300)


def tiny_train(dataset: MultiAgentDataset, out: Path) -> Path:
    from comat_core.training.train import train as run

    model = ModelConfig.for_env(dataset.env_spec(), n_embd=32, n_layer=1, n_head=2, n_bins=8, context_len=1,
                                horizon=1, dropout=0.0)
    cfg = TrainConfig(batch_size=32, max_steps=300, learning_rate=3e-3, action_weight=5.0, val_fraction=0.1,
                      eval_every=300, checkpoint_every=300, precision="fp32")
    return run(dataset, model, cfg, out, progress=False).artifact_dir


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory, battles: MultiAgentDataset) -> Path:
    return tiny_train(battles, tmp_path_factory.mktemp("rendezvous"))


@pytest.fixture
def loaded(trained: Path) -> LoadedModel:
    return load_artifact(trained)


def test_the_artifact_records_the_kept_columns_and_the_constants(trained: Path, loaded: LoadedModel,
                                                                  registry: Registry,
                                                                  battles: MultiAgentDataset) -> None:
    manifest = read_manifest(trained)
    record = manifest["tokenizer"]
    assert record["format"] == FORMAT_DROPPED and record["obs_kept"] == [0, 1, 2]
    assert record["obs_constants"] == [[1.0, 0.0, 1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0, 0.0, 0.0]]
    assert manifest["model_config"]["obs_dim"] == 3 and manifest["env_spec"]["obs_dim"] == 9
    assert manifest["train_config"]["keep_constant_columns"] is False
    assert loaded.config.obs_dim == 3 and loaded.config.transition_dim == 6  # what the network reads
    assert loaded.obs_dim == loaded.shape.obs_dim == 9  # what requests carry
    check_artifact(manifest, trained / "model.safetensors")
    registry.publish(trained, "rendezvous")  # the registry's own checks
    cols = dataset_columns(battles.observations, battles.actions, battles.rewards, battles.rewards)
    fewer = np.arange(9) >= 4  # a valid tokenizer that keeps columns 0..3: one token more than the model reads
    broken = {**manifest, "tokenizer": Tokenizer.fit(cols, 9, 1, 8, 3, drop=fewer).to_dict()}
    kept = r"\[2, 7\] \(agents, columns\) \(4 of 9 observation columns kept\), the model \[2, 6\]"
    with pytest.raises(ArtifactError, match=kept):
        check_artifact(broken, trained / "model.safetensors")


def rendezvous_states(loaded: LoadedModel, seed: int, h: int) -> list[AgentState]:
    """Observations of a Rendezvous battle with ``h`` history steps of random legal actions."""
    env = Rendezvous()
    obs = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    hist: list[tuple[np.ndarray, np.ndarray, float]] = []
    for _ in range(h):
        acts = env.scripted(rng, 1.0)
        step = env.step(acts)
        hist.append((obs, acts, step.reward))
        obs = step.observations
    legal = env.legal_actions()
    return [AgentState(obs[i], np.array([o[i] for o, _, _ in hist], np.float32).reshape(h, loaded.obs_dim),
                       np.array([a[i] for _, a, _ in hist], np.int64), np.array([r for _, _, r in hist], np.float32),
                       legal[i]) for i in range(2)]


def scrambled(states: list[AgentState], value: float) -> list[AgentState]:
    """The same states with every dropped column (3..8) of every observation set to ``value``."""
    out = []
    for st in states:
        obs, hobs = np.array(st.observation), np.array(st.history_observations)
        obs[3:], hobs[:, 3:] = value, value
        out.append(AgentState(obs, hobs, st.history_actions, st.history_rewards, st.legal))
    return out


@pytest.mark.parametrize("config", [PlannerConfig(mode="greedy", return_trajectory=True),
                                    PlannerConfig(beam_width=4, horizon=1, seed=3, return_trajectory=True)],
                         ids=["greedy", "beam"])
def test_plans_take_full_observations_and_ignore_the_dropped_columns(loaded: LoadedModel, config: PlannerConfig,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    planner = Planner(loaded)
    requests = [rendezvous_states(loaded, s, h) for s, h in ((1, 0), (2, 1), (3, 1))]
    plans = planner.plan(requests, config)
    assert loaded.off_constant == 0
    with caplog.at_level(logging.WARNING, logger="comat_core.artifact"):
        for value in (0.0, -3.0, 1e6):
            again = planner.plan([scrambled(r, value) for r in requests], config)
            for p, q in zip(plans, again, strict=True):
                assert [(a.action, a.predicted_return, a.trajectory) for a in p.agents] == \
                    [(a.action, a.predicted_return, a.trajectory) for a in q.agents]
    assert loaded.off_constant == 3 * 3 * 2  # every agent of every request, three times
    assert len([r for r in caplog.records if "dropped column(s) [3, 4, 5, 6, 7, 8]" in r.message]) == 1
    trajectory = plans[0].agents[1].trajectory
    assert trajectory is not None
    predicted = np.array(trajectory["observations"])  # full observations, the constants restored
    assert predicted.shape == (1 if config.mode == "greedy" else 2, 9)  # the current step and the planned ones
    constants = np.broadcast_to([1.0, 0.0, 0.0, 1.0, 0.0, 0.0], (len(predicted), 6))
    np.testing.assert_array_equal(predicted[:, 3:], constants)


def test_the_rest_wire_plans_full_observations(trained: Path, loaded: LoadedModel, registry: Registry) -> None:
    registry.publish(trained, "rendezvous", aliases=("default",))
    agents = rendezvous_states(loaded, 4, 1)
    planner = {"beam_width": 4, "horizon": 1, "seed": 5}
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc, rest_server(svc) as srv, \
            httpx.Client(base_url=srv.url, timeout=10.0) as http:
        got = []
        for body in (agents_json(agents), agents_json(scrambled(agents, 0.5)),
                     [{"observation": a.observation.tolist(), "legal": a.legal.tolist()} for a in agents]):
            response = http.post("/v1/plan", json={"model": "rendezvous", "agents": body, "planner": planner})
            assert response.status_code == 200, response.text
            got.append([(a["action"], a["predicted_return"]) for a in response.json()["agents"]])
        wrong = agents_json(agents)
        wrong[0]["observation"] = wrong[0]["observation"][:3]  # the model reads 3 columns, requests carry 9
        response = http.post("/v1/plan", json={"model": "rendezvous", "agents": wrong, "planner": planner})
        assert response.status_code == 422 and "agents[0].observation" in response.text
        direct = svc.plan("rendezvous", agents, planner)
    assert got[0] == got[1]  # the dropped columns are ignored on the wire too
    assert got[0] == [(a.action, pytest.approx(a.predicted_return)) for a in direct.agents]


def test_keep_constant_columns_tokenizes_every_column(battles: MultiAgentDataset) -> None:
    from comat_core.training.train import prepare

    model = ModelConfig.for_env(battles.env_spec(), n_embd=16, n_layer=1, n_head=2, n_bins=8, context_len=1,
                                horizon=1)
    kept = prepare(battles, model, TrainConfig(max_steps=1, keep_constant_columns=True))
    dropped = prepare(battles, model, TrainConfig(max_steps=1))
    assert not kept.tokenizer.drops and kept.config == model and kept.tokenizer.to_dict()["format"] == FORMAT
    assert dropped.config == model.replace(obs_dim=3) and dropped.tokenizer.token_dim == 6
    assert dropped.config.block_size * 2 == kept.config.block_size  # 6 tokens a step instead of 12


def random_win_rate() -> float:
    wins = []
    for s in SEEDS:
        env, rng = Rendezvous(), np.random.default_rng(s)
        env.reset(seed=s)
        while True:
            step = env.step(env.scripted(rng, 1.0))  # noise 1: a uniformly random legal action every step
            if step.terminated or step.truncated:
                wins.append(step.info["won"])
                break
    return float(np.mean(wins))


@pytest.fixture(scope="module")
def random_play() -> Iterator[float]:
    yield random_win_rate()


@pytest.mark.parametrize("config", [PlannerConfig(mode="greedy"), PlannerConfig(beam_width=4, horizon=1, seed=1)],
                         ids=["greedy", "beam"])
def test_a_model_trained_on_the_kept_columns_wins_clearly_more_than_random_play(
        loaded: LoadedModel, random_play: float, config: PlannerConfig) -> None:
    results = run_planned_episodes([Rendezvous() for _ in SEEDS], Planner(loaded), config, SEEDS)
    won = float(np.mean([r.won for r in results]))
    assert won >= random_play + MARGIN, (won, random_play)
    assert np.mean([r.episode_return for r in results]) == won  # the reward is the win
