"""The value-based anchors (``python -m comat_lab.offline_rl``): d3rlpy's IQL and TD3+BC trained on the training
split COMAT and BC-MLP take, as one centralized policy, and played through the same episode loop.

d3rlpy is the lab's ``offline-rl`` extra; ``make setup`` installs it, so these run in CI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import rendezvous_dataset

from comat_core.data.build import build_dataset
from comat_core.training.train import split_episodes
from comat_lab import offline_rl

pytest.importorskip("d3rlpy", reason="the offline-rl extra (make setup installs it)")


@pytest.fixture(scope="module")
def medium(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three short episodes of 2-halfcheetah medium data on disk."""
    path = tmp_path_factory.mktemp("orl") / "hc.h5"
    data = build_dataset("2-halfcheetah", "medium", 3, seed=0)
    data.save(path)
    return path


def test_transitions_are_the_training_split_as_joint_observations_and_actions(medium: Path) -> None:
    from comat_core.data.dataset import MultiAgentDataset

    data = MultiAgentDataset.load(medium)
    dataset, info = offline_rl.transitions(medium, val_fraction=0.34, seed=0)
    starts, ends = data.episode_bounds()
    train_ep, val_ep = split_episodes(len(starts), 0.34, 0)
    assert len(val_ep) == 1 and len(train_ep) == 2
    rows = np.concatenate([np.arange(starts[e], ends[e]) for e in train_ep])
    assert info == {"sha256": data.sha256(), "episodes": 2, "transitions": len(rows)}
    episodes = dataset.episodes
    assert [len(e.rewards) for e in episodes] == [ends[e] - starts[e] for e in train_ep]
    joint_obs = np.concatenate([e.observations for e in episodes])
    joint_act = np.concatenate([e.actions for e in episodes])
    # agent 0's columns, then agent 1's: the order the play loop concatenates a team's observations in
    n_agents, obs_dim = data.observations.shape[1:]
    np.testing.assert_array_equal(joint_obs, data.observations[rows].reshape(len(rows), n_agents * obs_dim))
    np.testing.assert_array_equal(joint_act, data.actions[rows].reshape(len(rows), -1))
    np.testing.assert_array_equal(np.concatenate([e.rewards[:, 0] for e in episodes]), data.rewards[rows])
    # HalfCheetah never terminates: every episode ends in a time-out, none in a terminal
    assert not any(e.terminated for e in episodes)
    assert dataset.transition_count == len(rows) - len(episodes)


@pytest.mark.parametrize("algo", offline_rl.ALGOS)
def test_an_anchor_trains_and_plays_evaluation_episodes_into_a_curve(medium: Path, tmp_path: Path, algo: str) -> None:
    out = tmp_path / f"{algo}.json"
    assert offline_rl.main(["--algo", algo, "--dataset", str(medium), "--steps", "4", "--eval-every", "2",
                            "--seeds", "10000", "10001", "--max-steps", "15", "--val-fraction", "0.34",
                            "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["algo"] == algo and result["trained_steps"] == 4 and result["seeds"] == [10000, 10001]
    assert [p["step"] for p in result["curve"]] == [2, 4]
    assert [e["seed"] for e in result["episodes"]] == [10000, 10001]
    assert all(e["length"] == 15 for e in result["episodes"])
    returns = [e["return"] for e in result["episodes"]]
    assert result["return_mean"] == pytest.approx(np.mean(returns))
    assert result["curve"][-1]["return_mean"] == result["return_mean"]
    assert result["curve"][0]["train_s"] <= result["curve"][1]["train_s"] == result["train_s"]


def test_discrete_data_is_refused_with_the_reason(tmp_path: Path) -> None:
    path = tmp_path / "rv.h5"
    rendezvous_dataset(2).save(path)
    with pytest.raises(SystemExit, match="continuous actions"):
        offline_rl.transitions(path, 0.05, 0)
