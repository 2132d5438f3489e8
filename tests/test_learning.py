"""Closed-loop guards on real MuJoCo: a model trained for seconds on a few behaviour episodes must drive the
2-halfcheetah clearly better than uniform random actions (COMAT greedy, and the BC-MLP baseline)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from comat_core.artifact import load_artifact
from comat_core.config import BCConfig, ModelConfig, TrainConfig
from comat_core.data.build import build_dataset
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs import make_env
from comat_core.episode import run_planned_episode
from comat_core.errors import ArtifactError
from comat_core.planning.bc_policy import BCPolicy
from comat_core.planning.planner import Planner, PlannerConfig
from comat_core.training.bc_mlp import train_bc_mlp

SEEDS = (10_000, 10_001)
STEPS = 100
MARGIN = 60.0
"""Over 100 steps random actions return about -40 and the behaviour policy about +400."""


@pytest.fixture(scope="module")
def medium() -> MultiAgentDataset:
    return build_dataset("2-halfcheetah", "medium", episodes=4, seed=0)


def random_return(seed: int) -> float:
    env = make_env("2-halfcheetah")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    total = sum(env.step(rng.uniform(-1, 1, (2, 3)).astype(np.float32)).reward for _ in range(STEPS))
    env.close()
    return float(total)


def mean_return(policy: Planner | BCPolicy) -> float:
    env = make_env("2-halfcheetah")
    returns = [run_planned_episode(env, policy, PlannerConfig(mode="greedy"), s, STEPS).episode_return for s in SEEDS]
    env.close()
    return float(np.mean(returns))


def test_comat_trained_for_seconds_beats_random_actions(tmp_path: Path, medium: MultiAgentDataset) -> None:
    from comat_core.training.train import train

    model = ModelConfig.for_env(medium.env_spec(), n_embd=32, n_layer=1, n_head=2, n_bins=32, context_len=1,
                                horizon=0, dropout=0.0)
    cfg = TrainConfig(batch_size=64, max_steps=400, learning_rate=3e-3, action_weight=5.0, short_history=0.2,
                      eval_every=400, checkpoint_every=400, val_fraction=0.0, precision="fp32")
    train(medium, model, cfg, tmp_path, progress=False)
    got, floor = mean_return(Planner(load_artifact(tmp_path))), float(np.mean([random_return(s) for s in SEEDS]))
    assert got > floor + MARGIN, (got, floor)


def test_bc_mlp_beats_random_actions_and_round_trips(tmp_path: Path, medium: MultiAgentDataset) -> None:
    result = train_bc_mlp(medium, BCConfig(hidden=64, max_steps=600, eval_every=300, val_fraction=0.25), tmp_path,
                          progress=False)
    assert result.metrics["val_loss"] < 0.05  # mean squared error on held-out episodes' actions
    policy = BCPolicy.load(tmp_path)
    assert mean_return(policy) > float(np.mean([random_return(s) for s in SEEDS])) + MARGIN
    (tmp_path / "bc_mlp.safetensors").write_bytes(b"\x80\x04not safetensors")  # a pickle's first bytes
    with pytest.raises(ArtifactError, match="not a readable BC-MLP artifact"):
        BCPolicy.load(tmp_path)


def test_a_shared_bc_mlp_is_one_network_that_tells_the_agents_apart(tmp_path: Path,
                                                                     medium: MultiAgentDataset) -> None:
    import torch

    result = train_bc_mlp(medium, BCConfig(hidden=32, max_steps=200, eval_every=100, val_fraction=0.25,
                                           shared=True), tmp_path, progress=False)
    policy = BCPolicy.load(tmp_path)
    model, spec = policy.model, medium.env_spec()
    assert policy.meta["config"]["shared"] is True and np.isfinite(result.metrics["val_loss"])
    assert [w.shape[0] for w in model.weights] == [1, 1, 1]  # one set of weights for both agents
    assert model.weights[0].shape[1] == spec.obs_dim + spec.n_agents  # the observation and a one-hot index
    assert torch.equal(model.obs_mean[0], model.obs_mean[1]) and torch.equal(model.obs_std[0], model.obs_std[1])
    same = torch.as_tensor(medium.observations[:5, :1]).float().expand(-1, spec.n_agents, -1)
    out = model(same)  # both agents see the same observation: only the index tells them apart
    assert out.shape == (5, spec.n_agents, spec.act_dim) and not torch.allclose(out[:, 0], out[:, 1])
    per_agent = BCConfig(hidden=32, max_steps=1, val_fraction=0.25)
    train_bc_mlp(medium, per_agent, tmp_path / "own", progress=False)
    assert [w.shape[0] for w in BCPolicy.load(tmp_path / "own").model.weights] == [2, 2, 2]


@pytest.mark.parametrize("config", [PlannerConfig(mode="greedy"), PlannerConfig(beam_width=8, horizon=1, seed=3)],
                         ids=["greedy", "beam"])
def test_episodes_in_lockstep_play_as_they_do_alone(config: PlannerConfig) -> None:
    from comat_core.bundled import bundled_model_dir
    from comat_core.episode import run_planned_episodes

    with bundled_model_dir() as path:
        assert path is not None
        planner = Planner(load_artifact(path))
    seeds = [10_000, 10_001, 10_002]
    alone = [run_planned_episode(make_env("2-halfcheetah"), planner, config, s, 30) for s in seeds]
    together = run_planned_episodes([make_env("2-halfcheetah") for _ in seeds], planner, config, seeds, 30)
    assert [r.episode_return for r in together] == [r.episode_return for r in alone]
    assert [r.length for r in together] == [30, 30, 30]


def test_cli_trains_a_bc_mlp_that_comat_eval_plays(tmp_path: Path, medium: MultiAgentDataset,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from comat_core.cli import main
    from comat_eval.evaluate import main as eval_main

    medium.save(tmp_path / "medium.h5")
    out = tmp_path / "bc"
    assert main(["train", "--method", "bc-mlp", "--dataset", str(tmp_path / "medium.h5"), "--out", str(out),
                 "--max-steps", "300", "--bc-hidden", "32", "--val-fraction", "0.25", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["artifact"] == str(out)
    code = eval_main(["--local", "--model", str(out), "--env", "2-halfcheetah", "--episodes", "1", "--max-steps",
                      "20", "--out", str(tmp_path / "eval.json")])
    assert code == 0
    result = json.loads((tmp_path / "eval.json").read_text())
    assert result["n_episodes"] == 1 and result["max_steps"] == 20
    assert main(["train", "--method", "bc-mlp", "--dataset", str(tmp_path / "medium.h5"), "--out", str(out),
                 "--publish", "x", "--no-progress"]) == 2
    assert main(["train", "--method", "bc-mlp", "--dataset", str(tmp_path / "medium.h5"), "--out",
                 str(tmp_path / "shared"), "--max-steps", "5", "--bc-shared", "--no-progress"]) == 0
    assert json.loads((tmp_path / "shared" / "bc_mlp.json").read_text())["config"]["shared"] is True
