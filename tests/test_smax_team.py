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


@pytest.mark.parametrize(("map_name", "obs_dim", "n_actions"), [("5m_vs_6m", 140, 11), ("3s5z_vs_3s6z", 218, 14)])
def test_the_shipped_teams_fit_their_map_and_are_ordered_by_strength(map_name: str, obs_dim: int,
                                                                     n_actions: int) -> None:
    from comat_core.envs.team_policy import load_team

    levels = {level: load_team(map_name, level) for level in ("team", "medium", "poor")}
    for level, team in levels.items():
        assert (team.obs_dim, team.n_actions) == (obs_dim, n_actions)
        assert team.info["level"] == level and team.info["evaluation"]["episodes"] >= 100
        assert "run_dir" not in team.info["settings"]  # nothing of the machine it was trained on
    evaluation = {level: team.info["evaluation"] for level, team in levels.items()}
    assert evaluation["team"]["mean_return"] > evaluation["medium"]["mean_return"] > evaluation["poor"]["mean_return"]
    assert evaluation["team"]["win_rate"] > evaluation["poor"]["win_rate"]
    with pytest.raises(ComatError, match="train one"):
        load_team(map_name, "legendary")
