"""The search plans: on a one-step bandit whose best action is rare in the data, a tiny model's beam search,
which scores candidate actions by their predicted reward, wins where its greedy decoding (the data's typical
action) cannot; and it acts the action it scored."""

from __future__ import annotations

import numpy as np
import pytest

from comat_core.artifact import load_artifact
from comat_core.config import EnvSpec, ModelConfig, TrainConfig
from comat_core.data.dataset import MultiAgentDataset
from comat_core.episode import AgentState
from comat_core.planning.planner import Planner, PlannerConfig

N_AGENTS, OBS_DIM = 2, 2
GOOD = 0.6
"""An agent's action above this earns its half of the team reward; the behaviour policy goes there 10% of the time."""


def bandit(n_steps: int, seed: int) -> MultiAgentDataset:
    """Every step is an episode of its own: a random observation (which tells nothing), one action per agent,
    drawn from [-1, GOOD] nine times in ten, and the team reward, the share of agents whose action is above GOOD."""
    rng = np.random.default_rng(seed)
    rare = rng.random((n_steps, N_AGENTS)) < 0.1
    actions = np.where(rare, rng.uniform(GOOD, 1.0, (n_steps, N_AGENTS)), rng.uniform(-1.0, GOOD, (n_steps, N_AGENTS)))
    spec = EnvSpec(name="bandit", n_agents=N_AGENTS, obs_dim=OBS_DIM, act_dim=1)
    return MultiAgentDataset(
        observations=rng.normal(0, 1, (n_steps, N_AGENTS, OBS_DIM)).astype(np.float32),
        actions=actions[:, :, None].astype(np.float32),
        rewards=reward(actions).astype(np.float32),
        terminals=np.ones(n_steps, bool),
        truncations=np.zeros(n_steps, bool),
        metadata={"env": spec.name, "env_spec": spec.to_dict(), "quality": "synthetic", "seed": seed},
    )


def reward(actions: np.ndarray) -> np.ndarray:
    return (np.asarray(actions).reshape(-1, N_AGENTS) > GOOD).mean(axis=-1)


@pytest.fixture(scope="module", params=["discounted", "sum"])
def planner(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Planner:
    """A tiny model of the bandit, with the Trajectory Transformer's value and with the paper's plain sum."""
    from comat_core.training.train import train

    data = bandit(4000, seed=0)
    model = ModelConfig.for_env(data.env_spec(), n_embd=32, n_layer=1, n_head=2, n_bins=20, context_len=1,
                                horizon=0, dropout=0.0)
    cfg = TrainConfig(batch_size=64, max_steps=500, learning_rate=3e-3, eval_every=500, checkpoint_every=500,
                      val_fraction=0.0, precision="fp32", value_target=request.param,
                      rtg_discount=0.99 if request.param == "discounted" else 1.0)
    out = tmp_path_factory.mktemp("bandit")
    train(data, model, cfg, out, progress=False)
    return Planner(load_artifact(out))


def played(planner: Planner, config: PlannerConfig, n: int = 24) -> tuple[float, list[float], np.ndarray]:
    """Mean true reward of the planned actions over ``n`` fresh states, the predicted returns and the actions."""
    rng = np.random.default_rng(1)
    got, predicted, acted = [], [], []
    for i in range(n):
        agents = [AgentState.start(rng.normal(0, 1, OBS_DIM).astype(np.float32), act_dim=1) for _ in range(N_AGENTS)]
        plan = planner.plan([agents], config.replace(seed=i) if config.mode != "greedy" else config)[0]
        got.append(float(reward(np.array([a.action for a in plan.agents]))[0]))
        predicted.extend(a.predicted_return for a in plan.agents)
        acted.append([a.action for a in plan.agents])
    return float(np.mean(got)), predicted, np.array(acted)


def test_beam_search_finds_the_rare_good_action_that_greedy_decoding_misses(planner: Planner) -> None:
    target = planner.loaded.manifest["train_config"]["value_target"]
    assert planner.value.target == target and planner.value.discount == (0.99 if target == "discounted" else 1.0)
    greedy, _, _ = played(planner, PlannerConfig(mode="greedy"))
    beam, predicted, _ = played(planner, PlannerConfig(beam_width=8, n_expand=4, cdf_act=0.0, horizon=0,
                                                        act="scored"))
    assert greedy <= 0.1, greedy  # the data's typical action earns nothing
    assert beam >= 0.8, (beam, greedy)
    # A one-step episode returns at most 1. Its reward is counted once: the plain sum's value R_0 already holds
    # r_0, and adding the predicted r_0 to it as well (as the search once did) would score a good action near 1.5.
    assert 0.3 < float(np.median(predicted)) <= 1.0, predicted


def test_the_acted_action_is_the_one_the_search_scored(planner: Planner) -> None:
    """With act='scored' a beam search whose best beam is the greedy candidate acts the greedy action; the legacy
    'expectation' act mixes dimensions and stays at the data's typical action here."""
    one = PlannerConfig(beam_width=1, n_expand=1, horizon=0, seed=0, act="scored")  # the greedy candidate alone
    greedy = played(planner, PlannerConfig(mode="greedy"), n=4)[2]
    np.testing.assert_allclose(played(planner, one, n=4)[2], greedy, atol=1e-6)
    legacy, _, _ = played(planner, PlannerConfig(beam_width=8, n_expand=4, cdf_act=0.0, horizon=0, act="expectation"))
    assert legacy <= 0.1, legacy  # an expectation over the bins, whichever beam won
