"""The environment adapters: real MuJoCo (and, with the extra, SMAX) episodes, shapes, masks and maps."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

from comat_core.envs import make_env, normalized_score, task_info
from comat_core.envs.mamujoco import MaMuJoCoEnv
from comat_core.errors import ComatError

MUJOCO = [("2-halfcheetah", 2, 12, 3, 17, 6), ("4-ant", 4, 42, 2, 105, 8)]


@pytest.mark.mujoco
@pytest.mark.parametrize(("name", "n_agents", "obs_dim", "act_dim", "g_obs", "g_act"), MUJOCO)
def test_mamujoco_spec_and_step_shapes(
    name: str, n_agents: int, obs_dim: int, act_dim: int, g_obs: int, g_act: int
) -> None:
    with make_env(name) as env:
        assert isinstance(env, MaMuJoCoEnv)
        spec = env.spec
        assert (spec.n_agents, spec.obs_dim, spec.act_dim) == (n_agents, obs_dim, act_dim)
        assert (spec.action_kind, spec.action_low, spec.action_high) == ("continuous", -1.0, 1.0)
        assert (env.global_obs_dim, env.global_act_dim, env.episode_limit) == (g_obs, g_act, 1000)
        obs = env.reset(seed=3)
        assert obs.shape == (n_agents, obs_dim) and obs.dtype == np.float32
        assert env.legal_actions() is None
        rng = np.random.default_rng(0)
        for _ in range(5):
            step = env.step(rng.uniform(-1, 1, (n_agents, act_dim)))
            assert step.observations.shape == (n_agents, obs_dim)
            assert isinstance(step.reward, float)
            if step.terminated:
                break


@pytest.mark.mujoco
def test_halfcheetah_truncates_at_1000_steps_only() -> None:
    with make_env("2-halfcheetah") as env:
        env.reset(seed=0)
        for t in range(1000):
            step = env.step(np.zeros((2, 3)))
            assert not step.terminated
            assert step.truncated == (t == 999)
        with pytest.raises(ComatError, match="reset"):
            env.step(np.zeros((2, 3)))


@pytest.mark.mujoco
def test_shared_reward_and_observations_match_the_single_agent_task() -> None:
    """Stepping 2-halfcheetah is stepping HalfCheetah-v5 with the mapped global action."""
    single = gym.make("HalfCheetah-v5")
    g_obs, _ = single.reset(seed=11)
    with make_env("2-halfcheetah") as env:
        assert isinstance(env, MaMuJoCoEnv)
        local = env.reset(seed=11)
        np.testing.assert_allclose(local, env.global_to_local_obs(g_obs), rtol=0, atol=1e-6)
        rng = np.random.default_rng(1)
        for _ in range(20):
            action = rng.uniform(-1, 1, (2, 3))
            step = env.step(action)
            g_obs, g_rew, *_ = single.step(env.local_to_global_action(action))
            assert step.reward == pytest.approx(float(g_rew))
            np.testing.assert_allclose(step.observations, env.global_to_local_obs(g_obs), rtol=0, atol=1e-6)
            np.testing.assert_allclose(env.state(), g_obs, rtol=0, atol=1e-6)
    single.close()


@pytest.mark.mujoco
@pytest.mark.parametrize("name", ["2-halfcheetah", "4-ant"])
def test_local_global_maps_round_trip_and_agree_with_mamujoco(name: str) -> None:
    with make_env(name) as env:
        assert isinstance(env, MaMuJoCoEnv)
        rng = np.random.default_rng(2)
        g_obs = rng.normal(size=(7, env.global_obs_dim))
        local = env.global_to_local_obs(g_obs)  # (7, n_agents, obs_dim)
        np.testing.assert_array_equal(env.local_to_global_obs(local), g_obs)
        g_act = rng.uniform(-1, 1, (7, env.global_act_dim))
        l_act = env.global_to_local_action(g_act)
        np.testing.assert_array_equal(env.local_to_global_action(l_act), g_act)
        raw = env._raw  # the library's own maps, one sample at a time
        ref_obs = raw.map_global_state_to_local_observations(g_obs[0])
        ref_glob = raw.map_local_actions_to_global_action({a: l_act[0, i] for i, a in enumerate(env.agents)})
        for i, agent in enumerate(env.agents):
            np.testing.assert_array_equal(local[0, i], ref_obs[agent])
        np.testing.assert_array_equal(ref_glob, g_act[0])


@pytest.mark.mujoco
def test_bad_actions_and_names_raise_clear_errors() -> None:
    with make_env("2-halfcheetah", seed=0) as env:
        with pytest.raises(ComatError, match=r"\(2, 3\).*\(3, 2\)"):
            env.step(np.zeros((3, 2)))
        with pytest.raises(ComatError, match="finite"):
            env.step(np.full((2, 3), np.nan))
        assert isinstance(env, MaMuJoCoEnv)
        with pytest.raises(ComatError, match="size 17"):
            env.global_to_local_obs(np.zeros(16))
    with pytest.raises(ComatError, match="known"):
        make_env("3-hopper")


def test_normalized_scores_use_d4rl_references() -> None:
    assert normalized_score("2-halfcheetah", -280.178953) == pytest.approx(0.0)
    assert normalized_score("2-halfcheetah", 12135.0) == pytest.approx(100.0)
    assert normalized_score("4-ant", 3879.7) == pytest.approx(100.0)
    with pytest.raises(ComatError):
        normalized_score("5m_vs_6m", 1.0)


def test_smax_without_the_extra_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "jaxmarl", None)
    monkeypatch.setitem(sys.modules, "jaxmarl.environments", None)
    with pytest.raises(ComatError, match=r"pip install 'comat\[smax\]' && pip install --no-deps"):
        make_env("5m_vs_6m")
    assert task_info("5m_vs_6m").qualities == ("good", "medium", "poor")


@pytest.mark.smax
@pytest.mark.parametrize(
    ("name", "n_agents", "obs_dim", "n_actions"), [("5m_vs_6m", 5, 140, 11), ("3s5z_vs_3s6z", 8, 218, 14)]
)
def test_smax_steps_with_legal_masks(name: str, n_agents: int, obs_dim: int, n_actions: int) -> None:
    from comat_core.envs.smax import SMAXEnv

    with make_env(name) as env:
        assert isinstance(env, SMAXEnv)
        spec = env.spec
        assert (spec.n_agents, spec.obs_dim, spec.act_dim, spec.n_actions) == (
            n_agents,
            obs_dim,
            1,
            n_actions,
        )
        assert spec.discrete and env.episode_limit == 100
        obs = env.reset(seed=0)
        assert obs.shape == (n_agents, obs_dim)
        rng = np.random.default_rng(0)
        for _ in range(100):
            legal = env.legal_actions()
            assert legal.shape == (n_agents, n_actions) and legal.dtype == np.bool_
            actions = env.heuristic_actions(rng, 0.5)
            assert legal[np.arange(n_agents), actions].all()
            step = env.step(actions)
            assert step.observations.shape == (n_agents, obs_dim)
            if step.terminated or step.truncated:
                break
        assert step.terminated or step.truncated
        assert step.truncated == (step.info["step"] >= 100 and not step.info["battle_over"])


def test_smac_return_maps_damage_kills_and_the_win_onto_smacs_twenty() -> None:
    from comat_core.envs.smax import smac_return

    assert smac_return(2.0, 3, True, 3, 45.0) == pytest.approx(20.0)  # every enemy killed, the battle won
    assert smac_return(0.0, 0, False, 3, 45.0) == 0.0
    # 5m_vs_6m: SMAC's max_reward is 6 x 45 health + 6 x 10 + 200 = 530; one marine killed is 45 + 10 of it
    assert smac_return(1 / 6, 1, False, 6, 45.0) == pytest.approx(20 * 55 / 530)
    # damage without a kill: half of one marine's health
    assert smac_return(0.5 / 6, 0, False, 6, 45.0) == pytest.approx(20 * 22.5 / 530)


@pytest.mark.smax
@pytest.mark.parametrize(("name", "exact"), [("3m", True), ("2s3z", False)])
def test_a_battles_last_step_reports_its_kills_and_where_exact_its_smac_return(name: str, exact: bool) -> None:
    """Marines only (3m): the last step's SMAC-scale return is the formula's on the battle's own SMAX return and
    kills, 20 for a won battle; stalkers and zealots carry shields, so 2s3z reports none."""
    from comat_core.envs.smax import smac_return

    rng = np.random.default_rng(0)
    seen_won = seen_lost = False
    with make_env(name) as env:
        for seed in range(8):
            env.reset(seed=seed)
            total = 0.0
            while True:
                step = env.step(env.heuristic_actions(rng))  # SMAX's scripted play: 3m wins about half
                total += step.reward
                assert "kills" not in step.info or step.terminated or step.truncated
                if step.terminated or step.truncated:
                    break
            info = step.info
            assert 0 <= info["kills"] <= env.n_enemies and (info["kills"] == env.n_enemies) == info["won"]
            if not exact:
                assert "smac_return" not in info and env.smac_unit_health is None
                continue
            assert info["smac_return"] == pytest.approx(smac_return(total, info["kills"], info["won"], 3, 45.0))
            assert 0 <= info["smac_return"] <= 20 + 1e-5
            if info["won"]:
                assert info["smac_return"] == pytest.approx(20.0, abs=1e-4)
            seen_won |= info["won"]
            seen_lost |= not info["won"]
    assert not exact or (seen_won and seen_lost)


@pytest.mark.smax
def test_smax_rejects_illegal_actions() -> None:
    with make_env("5m_vs_6m", seed=0) as env:
        legal = env.legal_actions()
        assert legal is not None
        bad = np.array([int(np.flatnonzero(~legal[0])[0])] + [4] * 4)
        with pytest.raises(ComatError, match="illegal"):
            env.step(bad)
        with pytest.raises(ComatError, match="integer actions"):
            env.step(np.zeros((5, 1)))


def test_smax_is_installed_by_the_set_up() -> None:
    """SMAX is part of the tested environment: if its import breaks, this fails instead of the SMAX tests skipping."""
    import importlib.metadata

    from comat_core.envs.smax import import_jaxmarl

    _, smax = import_jaxmarl()
    assert importlib.metadata.version("jaxmarl").startswith("0.2.")
    assert smax.map_name_to_scenario("5m_vs_6m").num_allies == 5


@pytest.mark.smax
def test_smax_prints_no_third_party_notice() -> None:
    import subprocess
    import sys

    code = ("import numpy as np\nfrom comat_core.envs import make_env\n"
            "with make_env('5m_vs_6m') as env:\n"
            "    env.reset(seed=0)\n"
            "    env.step(np.full(5, 4))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stderr.strip() == "" and out.stdout.strip() == "", out.stderr + out.stdout


def test_building_and_stepping_an_env_prints_no_third_party_notice() -> None:
    """gymnasium-robotics' Adroit notice and MuJoCo's deprecation line for its model files are not shown."""
    import subprocess
    import sys

    code = ("import numpy as np\nfrom comat_core.envs import make_env\n"
            "with make_env('2-halfcheetah') as env:\n"
            "    env.reset(seed=0)\n"
            "    env.step(np.zeros((2, 3), np.float32))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stderr.strip() == "" and out.stdout.strip() == "", out.stderr + out.stdout
