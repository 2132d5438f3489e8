"""Behaviour policies: our numpy forward, the safetensors + JSON files, the shipped policies."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from comat_core.envs.policies import MLPPolicy, load_shipped_policy, shipped_policies
from comat_core.errors import ComatError


def _policy(obs_dim: int = 17, act_dim: int = 6, hidden: int = 8, seed: int = 0) -> MLPPolicy:
    rng = np.random.default_rng(seed)
    sizes = [obs_dim, hidden, hidden, act_dim]
    layers = [
        (rng.normal(size=(o, i)).astype(np.float32) / np.sqrt(i), rng.normal(size=o).astype(np.float32))
        for i, o in itertools.pairwise(sizes)
    ]
    return MLPPolicy(
        layers=layers,
        log_std=np.full(act_dim, -1.0, np.float32),
        obs_mean=rng.normal(size=obs_dim),
        obs_var=rng.uniform(0.5, 2.0, obs_dim),
        info={"note": "test"},
    )


def test_forward_matches_a_torch_mlp() -> None:
    policy = _policy()
    net = torch.nn.Sequential(
        torch.nn.Linear(17, 8), torch.nn.ReLU(), torch.nn.Linear(8, 8), torch.nn.ReLU(), torch.nn.Linear(8, 6)
    )
    with torch.no_grad():
        for layer, (w, b) in zip([net[0], net[2], net[4]], policy.layers, strict=True):
            layer.weight.copy_(torch.from_numpy(w))
            layer.bias.copy_(torch.from_numpy(b))
    obs = np.random.default_rng(1).normal(size=(5, 17)) * 30  # some entries hit the +-10 clip
    x = np.clip((obs - policy.obs_mean) / np.sqrt(policy.obs_var + 1e-8), -10, 10)
    expected = net(torch.from_numpy(x.astype(np.float32))).detach().numpy()
    np.testing.assert_allclose(policy.mean_action(obs), expected, rtol=1e-5, atol=1e-5)
    act = policy.act(obs)
    assert act.shape == (5, 6) and act.min() >= -1 and act.max() <= 1


def test_sampling_is_seeded() -> None:
    policy, obs = _policy(), np.zeros(17)
    a = policy.act(obs, np.random.default_rng(3))
    b = policy.act(obs, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, policy.act(obs))


def test_save_load_round_trip(tmp_path: Path) -> None:
    policy = _policy()
    weights, meta = policy.save(tmp_path / "p")
    assert weights.suffix == ".safetensors" and meta.suffix == ".json"
    loaded = MLPPolicy.load(tmp_path / "p")
    obs = np.random.default_rng(0).normal(size=(3, 17))
    np.testing.assert_array_equal(loaded.mean_action(obs), policy.mean_action(obs))
    assert loaded.info == {"note": "test"}


def test_corrupt_or_mismatched_files_raise(tmp_path: Path) -> None:
    _policy().save(tmp_path / "p")
    with pytest.raises(ComatError, match="does not exist"):
        MLPPolicy.load(tmp_path / "missing")
    meta = json.loads((tmp_path / "p.json").read_text())
    (tmp_path / "p.json").write_text(json.dumps({**meta, "obs_mean": [0.0] * 5}))
    with pytest.raises(ComatError, match="obs_mean"):
        MLPPolicy.load(tmp_path / "p")
    (tmp_path / "p.json").write_text(json.dumps({**meta, "format": "sb3-zip"}))
    with pytest.raises(ComatError, match="format"):
        MLPPolicy.load(tmp_path / "p")
    (tmp_path / "p.json").write_text(json.dumps(meta))
    (tmp_path / "p.safetensors").write_bytes(b"\x00garbage")
    with pytest.raises(ComatError, match="unreadable"):
        MLPPolicy.load(tmp_path / "p")
    with pytest.raises(ComatError, match="observations of size 17"):
        _policy().act(np.zeros(12))


def test_unknown_shipped_policy_lists_the_available_ones() -> None:
    with pytest.raises(ComatError, match="available"):
        load_shipped_policy("2-halfcheetah-legendary")


@pytest.mark.mujoco
@pytest.mark.parametrize("name", shipped_policies())
def test_shipped_policies_drive_their_task(name: str) -> None:
    from comat_core.envs import make_env
    from comat_core.envs.mamujoco import MaMuJoCoEnv

    policy = load_shipped_policy(name)
    env_name = name.rsplit("-", 1)[0]
    assert policy.info["eval"]["stochastic_return"] > 0
    with make_env(env_name, seed=0) as env:
        assert isinstance(env, MaMuJoCoEnv)
        assert (policy.obs_dim, policy.act_dim) == (env.global_obs_dim, env.global_act_dim)
        total = 0.0
        for _ in range(100):
            total += env.step(env.global_to_local_action(policy.act(env.state()))).reward
        assert total > 0  # a trained policy runs forward from the first steps


def test_export_from_stable_baselines3_matches_its_policy() -> None:
    """stable-baselines3 comes with the dev extra: this runs wherever the tests do."""
    from comat_lab.behaviour.train_mujoco import Args, build, export_policy

    model, venv, _ = build(Args(n_envs=1, hidden=16, n_steps=64, batch_size=64))
    venv.obs_rms.mean = np.linspace(-1, 1, 17)
    venv.obs_rms.var = np.linspace(0.5, 2, 17)
    policy = export_policy(model, venv, {})
    obs = np.random.default_rng(0).normal(size=(4, 17))
    with torch.no_grad():
        normed = torch.as_tensor(venv.normalize_obs(obs), dtype=torch.float32)
        expected = model.policy.get_distribution(normed).distribution.mean.numpy()
    np.testing.assert_allclose(policy.mean_action(obs), expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.exp(policy.log_std), np.exp(-2.0), rtol=1e-6)
