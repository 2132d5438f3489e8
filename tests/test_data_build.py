"""Dataset builds from shipped policies: deterministic, valid, with honest metadata; and the data CLI."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from comat_core.cli import data as cli
from comat_core.data.build import SMAX_RANDOM_PROB, build_dataset, plan_episodes
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs.policies import shipped_policies
from comat_core.errors import ComatError

needs_medium = pytest.mark.skipif(
    "2-halfcheetah-medium" not in shipped_policies(), reason="the 2-halfcheetah medium policy is not shipped"
)


def _run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="comat")
    cli.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


@pytest.mark.mujoco
@pytest.mark.parametrize("env", ["2-halfcheetah", "4-ant"])
def test_random_build_is_deterministic_and_valid(env: str) -> None:
    a = build_dataset(env, "random", 2, seed=5)
    b = build_dataset(env, "random", 2, seed=5)
    c = build_dataset(env, "random", 2, seed=6)
    assert a.sha256() == b.sha256() != c.sha256()
    spec = a.env_spec()
    assert spec.name == env and a.n_agents == spec.n_agents and a.obs_dim == spec.obs_dim
    assert a.states is not None and a.states.shape[0] == a.n_steps
    meta = a.metadata
    for key in (
        "env",
        "quality",
        "behaviour_policy",
        "return_mean",
        "return_std",
        "seed",
        "normalized_score",
    ):
        assert key in meta
    assert meta["return_mean"] == pytest.approx(float(a.episode_returns().mean()))
    starts, _ = a.episode_bounds()
    assert len(starts) == 2
    assert (a.terminals | a.truncations).sum() == 2


@pytest.mark.mujoco
@needs_medium
def test_policy_build_same_seed_same_sha256(tmp_path: Path) -> None:
    first = build_dataset("2-halfcheetah", "medium", 1, seed=0)
    second = build_dataset("2-halfcheetah", "medium", 1, seed=0)
    assert first.sha256() == second.sha256()
    assert first.n_steps == 1000 and first.truncations[-1] and not first.terminals.any()
    assert first.metadata["return_mean"] > 1000  # a trained policy, not noise
    digest = first.save(tmp_path / "m.h5")
    assert MultiAgentDataset.load(tmp_path / "m.h5").sha256() == digest


@pytest.mark.mujoco
@needs_medium
def test_mixtures_and_replay_take_their_shares() -> None:
    names = [n for n, _ in plan_episodes("2-halfcheetah", "medium-expert", 4)]
    assert names == ["2-halfcheetah-medium"] * 2 + ["2-halfcheetah-expert"] * 2
    replay = [n for n, _ in plan_episodes("2-halfcheetah", "medium-replay", 12)]
    assert len(set(replay)) > 1 and replay == sorted(replay)


def test_unknown_quality_and_bad_counts_fail_before_playing() -> None:
    with pytest.raises(ComatError, match="unknown quality"):
        build_dataset("2-halfcheetah", "good", 1)
    with pytest.raises(ComatError, match="episodes"):
        build_dataset("2-halfcheetah", "random", 0)
    with pytest.raises(ComatError, match="unknown environment"):
        build_dataset("walker", "random", 1)
    assert SMAX_RANDOM_PROB["good"] < SMAX_RANDOM_PROB["medium"] < SMAX_RANDOM_PROB["poor"]


@pytest.mark.mujoco
def test_cli_build_then_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.h5"
    assert _run_cli(["data", "build", "2-halfcheetah", "random", "--episodes", "1", "--out", str(out)]) == 0
    ds = MultiAgentDataset.load(out)
    capsys.readouterr()
    assert _run_cli(["data", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2-halfcheetah / random" in text and ds.sha256() in text and "observations (1000, 2, 12)" in text
    assert _run_cli(["data", "info", "--json", str(out)]) == 0
    assert '"transitions": 1000' in capsys.readouterr().out


@pytest.mark.smax
def test_smax_build_is_deterministic_with_masks() -> None:
    a = build_dataset("5m_vs_6m", "medium", 2, seed=1)
    b = build_dataset("5m_vs_6m", "medium", 2, seed=1)
    assert a.sha256() == b.sha256()
    assert a.discrete and a.legals is not None and a.legals.shape[1:] == (5, 11)
    assert a.legals[np.arange(a.n_steps)[:, None], np.arange(5)[None, :], a.actions].all()
    assert 0.0 <= a.metadata["win_rate"] <= 1.0


@pytest.mark.smax
@pytest.mark.slow
def test_smax_batched_build_is_the_same_whatever_the_batch_and_keeps_to_legal_actions(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from comat_core.data import smax_batch
    from comat_core.data.smax_batch import build_smax_batched

    a = build_smax_batched("5m_vs_6m", "good", 3, seed=2, batch=2)  # the last round is padded
    b = build_smax_batched("5m_vs_6m", "good", 3, seed=2, batch=3)
    assert a.sha256() == b.sha256() and a.metadata["episodes"] == 3
    assert a.legals is not None and a.legals[np.arange(a.n_steps)[:, None], np.arange(5)[None, :], a.actions].all()
    ends = a.terminals | a.truncations
    assert ends.sum() == 3 and ends[-1]
    assert a.metadata["behaviour_policy"] == {"5m_vs_6m-team": 3}
    # a map with no team shipped is played by SMAX's heuristic (the teams are looked up in an empty folder)
    monkeypatch.setattr(smax_batch, "team_path", lambda map_name, level: tmp_path / f"{map_name}-{level}")
    heuristic = build_smax_batched("3s5z_vs_3s6z", "poor", 2, seed=0, batch=2)
    assert list(heuristic.metadata["behaviour_policy"]) == ["smax-heuristic(random_prob=0.5)"]
    assert heuristic.legals is not None
    assert heuristic.legals[np.arange(heuristic.n_steps)[:, None], np.arange(8)[None, :], heuristic.actions].all()
