"""``comat demo``: the whole loop on one machine, from nothing.

Builds a small 2-halfcheetah dataset from the shipped medium behaviour policy (real MuJoCo), trains a small
COMAT on it, publishes it to the local registry, loads it back from the registry and plans a short episode
with it, printing the return next to the behaviour policy's.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="build data, train, publish, plan a short 2-halfcheetah episode",
                       description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--episodes", type=int, default=4, help="behaviour episodes to build the dataset from")
    p.add_argument("--train-steps", type=int, default=300, help="training steps of the small model")
    p.add_argument("--eval-steps", type=int, default=100, help="environment steps of the planned episode")
    p.add_argument("--beam-width", type=int, default=16, help="beam width of the planner")
    p.add_argument("--name", default="halfcheetah-demo", help="registry name to publish under")
    p.add_argument("--workdir", type=Path, default=argparse.SUPPRESS,
                   help="where to keep the dataset and run (default: a new temporary directory)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from comat_core import tiny
    from comat_core.config import ModelConfig, TrainConfig
    from comat_core.data.build import build_dataset
    from comat_core.envs import make_env
    from comat_core.episode import run_planned_episode
    from comat_core.planning.planner import Planner, PlannerConfig
    from comat_core.registry import open_registry
    from comat_core.training.train import train

    tiny.shrink(args, "comat demo")
    work = getattr(args, "workdir", None) or Path(tempfile.mkdtemp(prefix="comat-demo-"))
    t0 = time.perf_counter()
    dataset = build_dataset("2-halfcheetah", "medium", episodes=args.episodes, seed=0)
    print(f"dataset: {dataset.n_steps} transitions, return {dataset.episode_returns().mean():.1f} per episode")
    model_cfg = ModelConfig.for_env(dataset.env_spec(), n_embd=64, n_layer=2, n_head=4, dropout=0.0)
    train_cfg = TrainConfig(batch_size=32, max_steps=args.train_steps, eval_every=100, checkpoint_every=100)
    result = train(dataset, model_cfg, train_cfg, work / "run")
    registry = open_registry()
    version = registry.publish(result.artifact_dir, args.name, aliases=("demo",))
    print(f"published {version.ref}")
    loaded = registry.load(f"{args.name}@demo")
    env = make_env("2-halfcheetah")
    episode = run_planned_episode(env, Planner(loaded), PlannerConfig(beam_width=args.beam_width, seed=0), seed=1,
                                  max_steps=args.eval_steps)
    behaviour = dataset.rewards[: args.eval_steps].sum()
    median_ms = sorted(episode.step_ms)[len(episode.step_ms) // 2]
    print(json.dumps({"model": version.ref, "steps": episode.length, "return": round(episode.episode_return, 2),
                      "behaviour_return_same_steps": round(float(behaviour), 2),
                      "median_plan_ms": round(median_ms, 1), "wall_s": round(time.perf_counter() - t0, 1)}))
    return 0
