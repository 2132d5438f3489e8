"""The SMAX team: its numpy forward and files, and the MAPPO run that trains it (resumable, exported)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from comat_core.envs.team_policy import TeamPolicy
from comat_core.errors import ComatError


def _team(obs_dim: int = 6, n_actions: int = 4, seed: int = 0) -> TeamPolicy:
    rng = np.random.default_rng(seed)
    return TeamPolicy([(0.1 * rng.normal(size=(8, obs_dim)), 0.1 * rng.normal(size=8)),
                       (0.1 * rng.normal(size=(n_actions, 8)), 0.1 * rng.normal(size=n_actions))], {"note": "test"})


def test_a_team_only_picks_legal_actions_and_greedy_is_the_argmax() -> None:
    team = _team()
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3, 6))
    legal = np.array([[True, False, True, False], [False, False, False, True], [True] * 4])
    picks = np.stack([team.act(obs, legal, rng) for _ in range(300)])
    assert legal[np.arange(3), picks].all()
    assert (picks[:, 1] == 3).all() and len(set(picks[:, 2])) > 1  # samples, not always the same
    greedy = team.act(obs, legal, rng, greedy=True)
    assert (greedy == np.where(legal, team.logits(obs, legal), -np.inf).argmax(axis=1)).all()


def test_a_team_round_trips_through_safetensors_and_json(tmp_path: Path) -> None:
    team = _team()
    weights, meta = team.save(tmp_path / "5m_vs_6m-team")
    assert weights.suffix == ".safetensors" and json.loads(meta.read_text())["info"] == {"note": "test"}
    again = TeamPolicy.load(tmp_path / "5m_vs_6m-team")
    obs, legal = np.ones((2, 6)), np.ones((2, 4), bool)
    np.testing.assert_array_equal(team.logits(obs, legal), again.logits(obs, legal))
    meta.write_text(json.dumps({"format": "pickle"}))
    with pytest.raises(ComatError, match="format"):
        TeamPolicy.load(tmp_path / "5m_vs_6m-team")


def test_a_team_saved_from_transposed_weights_loads_the_same(tmp_path: Path) -> None:
    """The trainer hands over (in, out) matrices transposed: views, not copies. They must not be scrambled."""
    rng = np.random.default_rng(1)
    w_in_out = rng.normal(size=(6, 8)).astype(np.float32)
    team = TeamPolicy([(w_in_out.T, np.zeros(8)), (rng.normal(size=(4, 8)), np.zeros(4))])
    team.save(tmp_path / "t")
    again = TeamPolicy.load(tmp_path / "t")
    np.testing.assert_array_equal(again.layers[0][0], w_in_out.T)


def test_a_team_refuses_inputs_that_do_not_fit() -> None:
    team = _team()
    with pytest.raises(ComatError, match="observations"):
        team.act(np.ones((2, 5)), np.ones((2, 4), bool), np.random.default_rng(0))
    with pytest.raises(ComatError, match="legal"):
        team.act(np.ones((2, 6)), np.zeros((2, 4), bool), np.random.default_rng(0))
    with pytest.raises(ComatError, match="inputs"):
        TeamPolicy([(np.ones((8, 6)), np.ones(8)), (np.ones((4, 7)), np.ones(4))])


@pytest.mark.smax
@pytest.mark.slow
def test_mappo_trains_resumes_and_exports_a_team_that_plays_legally(tmp_path: Path) -> None:
    from comat_core.envs import make_env
    from comat_lab.behaviour.train_smax import Args, Trainer, export

    run_dir = tmp_path / "run"
    small = {"map": "5m_vs_6m", "run_dir": str(run_dir), "n_envs": 4, "n_steps": 16, "checkpoint_every": 2}
    Trainer(Args(total_steps=2 * 64, **small)).run()  # type: ignore[arg-type]
    first = json.loads((run_dir / "checkpoint.json").read_text())
    assert (first["update"], first["steps"]) == (2, 128)
    Trainer(Args(total_steps=4 * 64, **small)).run()  # type: ignore[arg-type]  # goes on, does not restart
    curve = [json.loads(line) for line in (run_dir / "curve.jsonl").read_text().splitlines()]
    assert [c["env_steps"] for c in curve] == [128, 256]
    assert all(0.0 <= c["win_rate"] <= 1.0 and c["episodes"] > 0 for c in curve)
    assert len(list((run_dir / "snapshots").glob("*.safetensors"))) == 2

    report = export(Args(total_steps=4 * 64, **small), episodes=2, export_dir=tmp_path / "ship")  # type: ignore[arg-type]
    assert set(report) >= {"team", "medium", "poor"}
    team = TeamPolicy.load(tmp_path / "ship" / "5m_vs_6m-team")
    assert team.info["level"] == "team" and team.info["evaluation"]["episodes"] == 2
    rng = np.random.default_rng(0)
    with make_env("5m_vs_6m") as env:
        obs = env.reset(seed=3)
        for _ in range(5):
            legal = env.legal_actions()
            assert legal is not None
            step = env.step(team.act(obs, legal, rng))  # SMAXEnv raises on an illegal action
            obs = step.observations


@pytest.mark.parametrize(("map_name", "obs_dim", "n_actions"), [("5m_vs_6m", 140, 11), ("3s5z_vs_3s6z", 218, 14),
                                                                 ("3m", 75, 8)])
def test_the_shipped_teams_fit_their_map(map_name: str, obs_dim: int, n_actions: int) -> None:
    from comat_core.envs.team_policy import load_team

    for level in ("team", "medium", "poor"):
        team = load_team(map_name, level)
        assert (team.obs_dim, team.n_actions) == (obs_dim, n_actions)
        assert team.info["level"] == level and team.info["evaluation"]["episodes"] >= 100
        assert "run_dir" not in team.info["settings"]  # nothing of the machine it was trained on
    with pytest.raises(ComatError, match="train one"):
        load_team(map_name, "legendary")


@pytest.mark.smax
@pytest.mark.slow
@pytest.mark.parametrize(("map_name", "battles"), [("5m_vs_6m", 200), ("3s5z_vs_3s6z", 48), ("3m", 48)])
def test_the_shipped_teams_are_ordered_by_strength_in_play(map_name: str, battles: int) -> None:
    """Each level plays the same seeded battles, sampling its actions as the dataset builds do: mean return
    team > medium > poor, and the team wins more often than the poor one. ``battles`` keeps each gap at least
    three standard errors wide by the shipped evaluations (the team and the medium one are close on 5m_vs_6m)."""
    from comat_core.envs.team_policy import load_team
    from comat_lab.behaviour.train_smax import evaluate_team

    played = {level: evaluate_team(map_name, load_team(map_name, level), battles, seed=0)
              for level in ("team", "medium", "poor")}
    returns = {level: stats["mean_return"] for level, stats in played.items()}
    assert returns["team"] > returns["medium"] > returns["poor"], played
    assert played["team"]["win_rate"] > played["poor"]["win_rate"], played


def _recurrent_team(obs_dim: int = 6, hidden: int = 5, n_actions: int = 4, seed: int = 0) -> TeamPolicy:
    rng = np.random.default_rng(seed)
    n = lambda *shape: 0.5 * rng.normal(size=shape)  # noqa: E731
    return TeamPolicy([(n(8, obs_dim), n(8)), (n(7, hidden), n(7)), (n(n_actions, 7), n(n_actions))],
                      {"note": "test"}, gru=(n(3 * hidden, 8), n(3 * hidden, hidden), n(3 * hidden), n(3 * hidden)))


def test_a_recurrent_team_is_torch_grucell_between_its_layers_and_round_trips(tmp_path: Path) -> None:
    import torch

    team = _recurrent_team()
    lin = [torch.nn.Linear(w.shape[1], w.shape[0]) for w, _ in team.layers]
    cell = torch.nn.GRUCell(8, 5)
    assert team.gru is not None
    with torch.no_grad():
        for layer, (w, b) in zip(lin, team.layers, strict=True):
            layer.weight.copy_(torch.from_numpy(w))
            layer.bias.copy_(torch.from_numpy(b))
        for p, x in zip((cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh), team.gru, strict=True):
            p.copy_(torch.from_numpy(x))
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(4, 3, 6)).astype(np.float32)
    legal = np.ones((3, 4), bool)
    state, h = None, torch.zeros(3, 5)
    for t in range(4):
        logits, state = team.step(obs[t], legal, state)
        with torch.no_grad():
            h = cell(torch.relu(lin[0](torch.from_numpy(obs[t]))), h)
            ref = lin[2](torch.relu(lin[1](h)))
        np.testing.assert_allclose(logits, ref.numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(state, h.numpy(), rtol=1e-5, atol=1e-5)
    # memory matters: the same observation after another history gives other logits
    assert not np.allclose(team.step(obs[3], legal, state)[0], team.step(obs[3], legal, None)[0])

    team.save(tmp_path / "gru-team")
    assert json.loads((tmp_path / "gru-team.json").read_text())["format"] == "comat.team_policy/2"
    again = TeamPolicy.load(tmp_path / "gru-team")
    assert again.recurrent and again.hidden_size == 5 and again.gru_after == 1
    np.testing.assert_array_equal(again.step(obs[0], legal, state)[0], team.step(obs[0], legal, state)[0])
    with pytest.raises(ComatError, match="hidden state"):
        again.act(obs[0], legal, rng)  # a recurrent team cannot act as if it had no memory
    with pytest.raises(ComatError, match="state must be"):
        again.step(obs[0], legal, np.zeros((3, 4)))


def test_a_recurrent_team_refuses_a_gru_that_does_not_fit() -> None:
    team = _recurrent_team()
    assert team.gru is not None
    w_ih, w_hh, b_ih, b_hh = team.gru
    with pytest.raises(ComatError, match="GRU"):
        TeamPolicy(team.layers, gru=(w_ih[:, :7], w_hh, b_ih, b_hh))
    with pytest.raises(ComatError, match="between layers"):
        TeamPolicy(team.layers, gru=team.gru, gru_after=3)


@pytest.mark.smax
@pytest.mark.slow
def test_a_recurrent_mappo_team_trains_exports_and_builds_the_same_logits_in_jax_and_numpy(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from comat_core.data import smax_batch
    from comat_core.data.build import run_episode, team_actor
    from comat_core.envs import make_env
    from comat_lab.behaviour.train_smax import Args, Trainer, export

    args = Args(map="5m_vs_6m", run_dir=str(tmp_path / "run"), n_envs=4, n_steps=16, checkpoint_every=2,
                total_steps=2 * 64, actor="gru", critic="gru", hidden=16)  # JaxMARL's recurrent actor and critic
    trainer = Trainer(args)
    trainer.run()
    with pytest.raises(ValueError, match="holds a run"):  # a feed-forward run cannot resume a recurrent one
        Trainer(Args(**{**args.__dict__, "actor": "mlp"})).run()
    run = trainer.restore(trainer.init(), tmp_path / "run")
    # with a learning rate of 0 the update must replay exactly the policy that played the rollout (each env
    # from the hidden state it had, restarted at each battle): no divergence at all
    still = Trainer(Args(**{**args.__dict__, "lr": 0.0, "n_steps": 64}))
    sharp = trainer.jax.tree.map(lambda x: x, run["params"])
    sharp["actor"]["head"][-1]["w"] = 300.0 * sharp["actor"]["head"][-1]["w"]  # a peaked policy: memory shows
    sharp["critic"]["head"][-1]["w"] = 30.0 * sharp["critic"]["head"][-1]["w"]  # values that vary
    out = still._update(sharp, still.tx.init(sharp), run["key"], run["env"], run["ep_return"], run["hidden"],
                        run["first"])
    metrics = out[-1]
    assert int(metrics["episodes"]) >= 2  # battles restarted inside the rollout
    assert float(metrics["entropy"]) < 1.5  # far from uniform over the legal actions
    assert abs(float(metrics["approx_kl"])) < 1e-6 and float(metrics["clip_frac"]) == 0.0
    assert float(metrics["value_drift"]) < 1e-5  # the critic's memory replays the same way
    jnp = trainer.jax.numpy
    ws = jnp.asarray(np.random.default_rng(0).normal(size=(3, trainer.state_dim)).astype(np.float32))
    values, _ = trainer._critic_step(sharp["critic"], ws, jnp.zeros((3, trainer.n_agents, 16)), jnp.ones(3, bool))
    assert values.shape == (3, trainer.n_agents)  # a value per agent: the world state with the agent's id
    assert float(jnp.abs(values[:, 0] - values[:, 1]).max()) > 1e-4
    team = trainer.actor_policy(run["params"], {})
    assert team.recurrent and team.hidden_size == 16
    rng = np.random.default_rng(0)
    legal = rng.random((5, team.n_actions)) < 0.7
    legal[:, 4] = True
    h, state = jnp.zeros((5, 16)), None
    for t in range(3):  # the trainer's JAX actor and the shipped numpy forward, step by step
        obs = rng.normal(size=(5, team.obs_dim)).astype(np.float32)
        ref, h = trainer._actor_step(run["params"]["actor"], jnp.asarray(obs), jnp.asarray(legal), h,
                                     jnp.asarray(t == 0))
        logits, state = team.step(obs, legal, state)
        np.testing.assert_allclose(np.where(legal, logits, -1e9), np.asarray(ref), rtol=1e-4, atol=1e-4)

    report = export(args, episodes=2, export_dir=tmp_path / "ship")
    assert report["team"]["episodes"] == 2
    shipped = TeamPolicy.load(tmp_path / "ship" / "5m_vs_6m-team")
    assert shipped.recurrent
    w, b = shipped.layers[-1]  # peaked, so that what the team remembers shows in what it does
    peaked = TeamPolicy([*shipped.layers[:-1], (300.0 * w, b)], gru=shipped.gru, gru_after=shipped.gru_after)
    with make_env("5m_vs_6m") as env:  # one-by-one build: legal actions, memory restarted at each battle
        act = team_actor(peaked)
        episodes = [run_episode(env, act, seed, np.random.default_rng(seed)) for seed in (1, 2)]
        fresh = run_episode(env, team_actor(peaked), 2, np.random.default_rng(2))
    for ep in episodes:
        assert all(legal_t[np.arange(5), a_t].all() for legal_t, a_t in zip(ep.legals, ep.actions, strict=True))
    # the second battle forgot the first: it plays as a fresh actor plays it
    np.testing.assert_array_equal(np.stack(episodes[1].actions), np.stack(fresh.actions))

    monkeypatch.setattr(smax_batch, "team_path", lambda map_name, level: tmp_path / "ship" / f"{map_name}-team")
    ds = smax_batch.build_smax_batched("5m_vs_6m", "good", 2, seed=0, batch=2)  # the jitted GRU forward
    assert ds.metadata["behaviour_policy"] == {"5m_vs_6m-team": 2}
    assert ds.legals is not None
    picked = np.take_along_axis(ds.legals, ds.actions[..., None].astype(np.int64), axis=-1)
    assert picked.all()


@pytest.mark.smax
def test_separate_optimizers_keep_the_actors_step_its_own(tmp_path: Path) -> None:
    from comat_lab.behaviour.train_smax import Args, Trainer

    # a clip far below the gradients' norm, so that it shrinks every step
    trainers = {o: Trainer(Args(run_dir=str(tmp_path), optimizers=o, max_grad_norm=1e-3, hidden=8))
                for o in ("shared", "separate")}
    jax = trainers["shared"].jax
    params = trainers["shared"].init()["params"]  # the same networks either way
    leaves, treedef = jax.tree.flatten(params)
    rng = np.random.default_rng(0)
    grads = jax.tree.unflatten(treedef, [rng.normal(size=x.shape).astype(np.float32) for x in leaves])

    def actor_step(optimizers: str, critic_scale: float) -> list[np.ndarray]:
        """The actor's third Adam step, with the critic's gradient scaled by ``critic_scale``."""
        tx = trainers[optimizers].tx
        g = dict(grads, critic=jax.tree.map(lambda x: critic_scale * x, grads["critic"]))
        opt = tx.init(params)
        for _ in range(3):
            updates, opt = tx.update(g, opt, params)
        return [np.asarray(x) for x in jax.tree.leaves(updates["actor"])]

    # separate: however large the critic's gradient, the actor's steps are the same
    for a, b in zip(actor_step("separate", 1.0), actor_step("separate", 100.0), strict=True):
        np.testing.assert_array_equal(a, b)
    # one shared clip: a larger critic gradient shrinks the actor's steps
    shared = zip(actor_step("shared", 1.0), actor_step("shared", 100.0), strict=True)
    assert max(float(np.abs(a - b).max()) for a, b in shared) > 1e-6
    with pytest.raises(ValueError, match="optimizers"):
        Trainer(Args(run_dir=str(tmp_path), optimizers="one"))
