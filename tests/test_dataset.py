"""MultiAgentDataset: validation errors name the array and the shapes, episodes, reward-to-go, HDF5 round trip."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from comat_core.data.dataset import MultiAgentDataset
from comat_core.data.synthetic import make_coupled_dataset
from comat_core.errors import DatasetError


def _arrays(n: int = 6, a: int = 2, obs_dim: int = 3, act_dim: int = 2) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    return dict(
        observations=rng.normal(size=(n, a, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(n, a, act_dim)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        terminals=np.zeros(n, bool),
        truncations=np.zeros(n, bool),
    )


@pytest.mark.parametrize(
    ("name", "value", "expected"),
    [
        ("observations", np.zeros((6, 2), np.float32),
         r"'observations' expected shape \(N, n_agents, obs_dim\), got shape \(6, 2\)"),
        ("observations", np.zeros((6, 2, 3), np.int32), r"'observations' expected a float array, got dtype int32"),
        ("actions", np.zeros((6, 3, 2), np.float32),
         r"'actions' expected shape \(6, 2, act_dim\), got shape \(6, 3, 2\)"),
        ("actions", np.zeros((5, 2), np.int64),
         r"'actions' expected shape \(6, 2\) for discrete actions, got shape \(5, 2\)"),
        ("actions", np.zeros((6, 2), np.float32), r"'actions' expected an integer array"),
        ("rewards", np.zeros((6, 1), np.float32), r"'rewards' expected shape \(6,\), got shape \(6, 1\)"),
        ("rewards", np.zeros(6, np.int64), r"'rewards' expected a float array, got dtype int64"),
        ("terminals", np.zeros(5, bool), r"'terminals' expected shape \(6,\), got shape \(5,\)"),
        ("truncations", np.zeros(6, np.int8), r"'truncations' expected a bool array, got dtype int8"),
    ],
)
def test_validation_names_array_expected_and_actual(name: str, value: np.ndarray, expected: str) -> None:
    arrays = _arrays()
    arrays[name] = value
    with pytest.raises(DatasetError, match=expected):
        MultiAgentDataset(**arrays)


@pytest.mark.parametrize("name", ["observations", "actions", "rewards"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_values_are_rejected(name: str, bad: float) -> None:
    arrays = _arrays()
    arrays[name] = arrays[name].copy()
    arrays[name].flat[3] = bad
    with pytest.raises(DatasetError, match=rf"'{name}' expected finite values, got NaN or infinity"):
        MultiAgentDataset(**arrays)


def test_legals_only_with_discrete_actions() -> None:
    arrays = _arrays()
    with pytest.raises(DatasetError, match="'legals'"):
        MultiAgentDataset(**arrays, legals=np.ones((6, 2, 4), bool))
    arrays["actions"] = np.full((6, 2), 4, np.int64)
    with pytest.raises(DatasetError, match=r"'actions' expected indices below n_actions=4, got maximum 4"):
        MultiAgentDataset(**arrays, legals=np.ones((6, 2, 4), bool))


def test_episode_bounds_come_from_terminals_or_truncations() -> None:
    arrays = _arrays(n=10)
    arrays["terminals"][2] = True
    arrays["truncations"][6] = True
    ds = MultiAgentDataset(**arrays)
    starts, ends = ds.episode_bounds()
    # the trailing steps 7..9 without an end flag form a last, unfinished episode
    assert starts.tolist() == [0, 3, 7]
    assert ends.tolist() == [3, 7, 10]
    arrays["truncations"][9] = True
    starts, ends = MultiAgentDataset(**arrays).episode_bounds()
    assert starts.tolist() == [0, 3, 7] and ends.tolist() == [3, 7, 10]


def test_reward_to_go_sums_within_each_episode() -> None:
    arrays = _arrays(n=5)
    arrays["rewards"] = np.array([1, 2, 3, 4, 5], np.float32)
    arrays["terminals"][1] = True
    ds = MultiAgentDataset(**arrays)
    np.testing.assert_allclose(ds.reward_to_go(), [3, 2, 12, 9, 5])
    np.testing.assert_allclose(ds.reward_to_go(0.5), [1 + 0.5 * 2, 2, 3 + 0.5 * 4 + 0.25 * 5, 4 + 0.5 * 5, 5])
    np.testing.assert_allclose(ds.episode_returns(), [3, 12])


@pytest.mark.parametrize("discrete", [False, True])
def test_save_load_round_trip_keeps_arrays_and_sha256(tmp_path: Path, discrete: bool) -> None:
    ds = make_coupled_dataset(n_agents=3, n_episodes=3, episode_len=7, discrete=discrete, seed=1)
    digest = ds.save(tmp_path / "d.h5")
    assert digest == ds.sha256()
    back = MultiAgentDataset.load(tmp_path / "d.h5")
    assert back.sha256() == digest
    assert back.metadata["sha256"] == digest
    for name, arr in ds.arrays().items():
        np.testing.assert_array_equal(getattr(back, name), arr)
        assert getattr(back, name).dtype == arr.dtype
    assert back.env_spec() == ds.env_spec()


def test_sha256_changes_with_any_value() -> None:
    ds = make_coupled_dataset(n_agents=2, n_episodes=2, episode_len=5)
    arrays: dict[str, Any] = dict(ds.arrays())
    arrays["rewards"] = arrays["rewards"].copy()
    arrays["rewards"][0] += 1e-3
    assert MultiAgentDataset(**arrays).sha256() != ds.sha256()


def test_corrupt_file_is_refused_by_its_sha256(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    make_coupled_dataset(n_agents=2, n_episodes=2, episode_len=5).save(path)
    with h5py.File(path, "r+") as f:
        f["rewards"][0] = f["rewards"][0] + 1.0
    with pytest.raises(DatasetError, match="do not match the recorded sha256"):
        MultiAgentDataset.load(path)
    # verify=False reads it anyway (for inspection)
    assert MultiAgentDataset.load(path, verify=False).n_steps == 10


def test_missing_array_is_named(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    make_coupled_dataset(n_agents=2, n_episodes=2, episode_len=5).save(path)
    with h5py.File(path, "r+") as f:
        del f["truncations"]
    with pytest.raises(DatasetError, match=r"missing array\(s\) \['truncations'\]"):
        MultiAgentDataset.load(path)


def test_wrong_shape_in_file_names_the_file_and_array(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    make_coupled_dataset(n_agents=2, n_episodes=2, episode_len=5).save(path)
    with h5py.File(path, "r+") as f:
        del f["rewards"]
        f["rewards"] = np.zeros((10, 2), np.float32)
    with pytest.raises(DatasetError, match=r"d\.h5: array 'rewards' expected shape \(10,\), got shape \(10, 2\)"):
        MultiAgentDataset.load(path)


def test_unreadable_files_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such dataset file"):
        MultiAgentDataset.load(tmp_path / "absent.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        MultiAgentDataset.load(tmp_path / "junk.h5")
    path = tmp_path / "meta.h5"
    make_coupled_dataset(n_agents=2, n_episodes=2, episode_len=5).save(path)
    with h5py.File(path, "r+") as f:
        f.attrs["metadata"] = json.dumps([1, 2])
    with pytest.raises(DatasetError, match="'metadata' must be a JSON object"):
        MultiAgentDataset.load(path)


def test_synthetic_dataset_is_deterministic_and_coupled() -> None:
    a = make_coupled_dataset(n_agents=3, n_episodes=4, episode_len=20, seed=3)
    b = make_coupled_dataset(n_agents=3, n_episodes=4, episode_len=20, seed=3)
    assert a.sha256() == b.sha256()
    assert a.sha256() != make_coupled_dataset(n_agents=3, n_episodes=4, episode_len=20, seed=4).sha256()
    starts, ends = a.episode_bounds()
    assert (ends - starts).tolist() == [20] * 4
    # agent i's action follows its left neighbour's previous action, not its own
    act = a.actions[:, :, 0]
    same_ep = np.ones(len(act), bool)
    same_ep[starts] = False
    left_prev = np.roll(act, 1, axis=1)[:-1][same_ep[1:]]
    own_prev = act[:-1][same_ep[1:]]
    now = act[1:][same_ep[1:]]
    assert np.corrcoef(left_prev.ravel(), now.ravel())[0, 1] > 0.8
    assert abs(np.corrcoef(own_prev.ravel(), now.ravel())[0, 1]) < 0.8
