"""Importers: D4RL, Minari and OG-MARL files made here in each format convert to valid datasets."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

from comat_core.data.importers import guess_quality, import_d4rl, import_minari, import_og_marl
from comat_core.envs import make_env
from comat_core.envs.mamujoco import MaMuJoCoEnv
from comat_core.errors import DatasetError


def _halfcheetah_rollout(steps: int, seed: int) -> dict[str, np.ndarray]:
    """Single-agent HalfCheetah-v5 transitions with random actions (obs has steps + 1 rows)."""
    env = gym.make("HalfCheetah-v5")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows: dict[str, list[np.ndarray]] = {"observations": [obs], "actions": [], "rewards": []}
    for _ in range(steps):
        action = rng.uniform(-1, 1, 6)
        obs, reward, *_ = env.step(action)
        rows["observations"].append(obs)
        rows["actions"].append(action)
        rows["rewards"].append(np.float64(reward))
    env.close()
    return {k: np.asarray(v) for k, v in rows.items()}


def _write_d4rl(path: Path, episodes: list[dict[str, np.ndarray]]) -> None:
    with h5py.File(path, "w") as f:
        f["observations"] = np.concatenate([e["observations"][:-1] for e in episodes]).astype(np.float32)
        f["actions"] = np.concatenate([e["actions"] for e in episodes]).astype(np.float32)
        f["rewards"] = np.concatenate([e["rewards"] for e in episodes]).astype(np.float32)
        f["terminals"] = np.zeros(sum(len(e["rewards"]) for e in episodes), dtype=bool)
        timeouts = np.concatenate([np.arange(len(e["rewards"])) == len(e["rewards"]) - 1 for e in episodes])
        f["timeouts"] = timeouts


@pytest.mark.mujoco
def test_d4rl_converts_exactly_to_2_halfcheetah(tmp_path: Path) -> None:
    episodes = [_halfcheetah_rollout(30, 0), _halfcheetah_rollout(20, 1)]
    path = tmp_path / "halfcheetah_medium-v2.hdf5"
    _write_d4rl(path, episodes)
    ds = import_d4rl(path)
    assert (ds.n_steps, ds.n_agents, ds.obs_dim, ds.act_dim) == (50, 2, 12, 3)
    assert ds.metadata["quality"] == "medium" and ds.metadata["env_spec"]["name"] == "2-halfcheetah"
    assert list(ds.episode_returns()) == pytest.approx([e["rewards"].sum() for e in episodes], rel=1e-5)
    # The per-agent observations are what MaMuJoCo shows its agents in the same states.
    with make_env("2-halfcheetah") as env:
        assert isinstance(env, MaMuJoCoEnv)
        local = env.reset(seed=0)
        np.testing.assert_allclose(ds.observations[0], local, atol=1e-6)
        step = env.step(ds.actions[0])
        np.testing.assert_allclose(ds.observations[1], step.observations, atol=1e-5)
        np.testing.assert_allclose(env.local_to_global_action(ds.actions), episodes_actions(episodes), atol=1e-7)
    assert ds.states is not None and ds.states.shape == (50, 17)


def episodes_actions(episodes: list[dict[str, np.ndarray]]) -> np.ndarray:
    return np.concatenate([e["actions"] for e in episodes]).astype(np.float32)


@pytest.mark.mujoco
def test_d4rl_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.hdf5"
    with h5py.File(bad, "w") as f:
        f["observations"] = np.zeros((4, 17), np.float32)
        f["actions"] = np.zeros((4, 6), np.float32)
    with pytest.raises(DatasetError, match=r"missing D4RL array\(s\) \['rewards', 'terminals', 'timeouts'\]"):
        import_d4rl(bad)
    hopper = tmp_path / "hopper.hdf5"
    _write_d4rl(hopper, [_halfcheetah_rollout(3, 0)])
    with h5py.File(hopper, "a") as f:
        del f["observations"]
        f["observations"] = np.zeros((3, 11), np.float32)
    with pytest.raises(DatasetError, match=r"'observations' expected shape \(N, 17\).*got \(3, 11\)"):
        import_d4rl(hopper)
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        import_d4rl(junk)


@pytest.mark.mujoco
def test_minari_local_dataset(tmp_path: Path) -> None:
    dataset_id = "mujoco/halfcheetah/expert-v0"
    folder = tmp_path / dataset_id / "data"
    folder.mkdir(parents=True)
    episodes = [_halfcheetah_rollout(15, 3), _halfcheetah_rollout(10, 4)]
    with h5py.File(folder / "main_data.hdf5", "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            g["observations"], g["actions"], g["rewards"] = ep["observations"], ep["actions"], ep["rewards"]
            g["terminations"] = np.zeros(len(ep["rewards"]), bool)
            g["truncations"] = np.arange(len(ep["rewards"])) == len(ep["rewards"]) - 1
    ds = import_minari(dataset_id, root=tmp_path)
    assert (ds.n_steps, ds.n_agents, ds.obs_dim) == (25, 2, 12)
    assert ds.metadata["quality"] == "expert" and len(ds.episode_bounds()[0]) == 2
    with h5py.File(folder / "main_data.hdf5", "a") as f:
        del f["episode_1/observations"]
        f["episode_1/observations"] = episodes[1]["observations"][:-1]
    with pytest.raises(DatasetError, match="episode_1 has 10 observations for 10 actions"):
        import_minari(dataset_id, root=tmp_path)
    with pytest.raises(DatasetError, match=r"no .*main_data\.hdf5"):
        import_minari("mujoco/halfcheetah/simple-v0", root=tmp_path)


def _write_vault(folder: Path, batch_axis: bool) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    t, a = 12, 3
    arrays = {
        "observations": rng.normal(size=(t, a, 5)).astype(np.float32),
        "actions": rng.integers(0, 4, size=(t, a)),
        "rewards": np.repeat(rng.normal(size=(t, 1)), a, axis=1).astype(np.float32),
        "terminals": np.zeros((t, a), bool),
        "truncations": np.zeros((t, a), bool),
        "legals": np.ones((t, a, 4), bool),
        "states": rng.normal(size=(t, 7)).astype(np.float32),
    }
    arrays["terminals"][5] = True
    arrays["truncations"][11] = True
    folder.mkdir(parents=True, exist_ok=True)
    for key, arr in arrays.items():
        np.save(folder / f"{key}.npy", arr[None] if batch_axis else arr)
    return arrays


@pytest.mark.parametrize("batch_axis", [False, True])
def test_og_marl_export(tmp_path: Path, batch_axis: bool) -> None:
    folder = tmp_path / "smac_v1-3m-good"
    arrays = _write_vault(folder, batch_axis)
    ds = import_og_marl(folder)
    assert (ds.n_steps, ds.n_agents, ds.obs_dim) == (12, 3, 5) and ds.discrete
    np.testing.assert_array_equal(ds.actions, arrays["actions"])
    np.testing.assert_allclose(ds.rewards, arrays["rewards"][:, 0])
    assert ds.legals is not None and ds.legals.shape == (12, 3, 4)
    assert list(ds.episode_bounds()[1]) == [6, 12]
    assert ds.metadata["quality"] == "good" and ds.env_spec().n_actions == 4


def test_og_marl_errors_name_the_problem(tmp_path: Path) -> None:
    folder = tmp_path / "vault"
    _write_vault(folder, batch_axis=False)
    rewards = np.load(folder / "rewards.npy")
    rewards[0, 1] += 1.0
    np.save(folder / "rewards.npy", rewards)
    with pytest.raises(DatasetError, match="differs between agents"):
        import_og_marl(folder)
    np.save(folder / "rewards.npy", np.array([{"r": 1}] * 12, dtype=object), allow_pickle=True)
    with pytest.raises(DatasetError, match="not a plain numeric"):
        import_og_marl(folder)
    (folder / "rewards.npy").unlink()
    with pytest.raises(DatasetError, match=r"missing \['rewards.npy'\]"):
        import_og_marl(folder)
    np.save(folder / "rewards.npy", np.zeros(11, np.float32))
    with pytest.raises(DatasetError, match=r"'rewards' expected shape \(12,\)"):
        import_og_marl(folder)


def test_quality_guess() -> None:
    assert guess_quality("halfcheetah_medium_replay-v2.hdf5") == "medium-replay"
    assert guess_quality("mujoco/halfcheetah/expert-v0") == "expert"
    assert guess_quality("whatever") == "unknown"


def test_cli_import_og_marl_then_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from comat_core.cli import data as cli
    from comat_core.data.dataset import MultiAgentDataset

    folder = tmp_path / "vault-poor"
    _write_vault(folder, batch_axis=True)
    parser = argparse.ArgumentParser(prog="comat")
    cli.add_parser(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "og.h5"
    args = parser.parse_args(["data", "import", "og-marl", str(folder), "--env", "toy", "--out", str(out)])
    assert args.func(args) == 0
    ds = MultiAgentDataset.load(out)
    assert ds.metadata["env"] == "toy" and ds.metadata["quality"] == "poor"
    assert "toy / poor" in capsys.readouterr().out
