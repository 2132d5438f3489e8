"""Value-based offline RL anchors on the same data: IQL and TD3+BC from d3rlpy, played through the same episode loop.

They say how far value-based methods get past the behaviour policy's mean action on a dataset, beside COMAT's
beam search, its greedy decoding and BC-MLP. Each is d3rlpy's algorithm with the settings of its MuJoCo
reproductions (batch 256, learning rates 3e-4; IQL: expectile 0.7, temperature 3, rewards scaled by 1000 over the
return range; TD3+BC: alpha 2.5, standardized observations), trained on the training episodes of the same split
COMAT and BC-MLP take (``split_episodes``, validation fraction 0.05, the training seed), as one centralized
policy: every agent's local observation in, the joint action out. The policy plays the evaluation episodes
in training, after every ``--eval-every`` steps and at the end (no checkpoint is unpickled), through
:func:`comat_core.episode.play_episodes`, and the JSON (``comat-eval``'s ``return_mean``, ``episodes[]`` of the
last point, and ``curve``: every point's step, training seconds and return) is rewritten after each point.

d3rlpy is a lab dependency, never a server one: it pins gymnasium 1.0.0 and imports the old gym, so it is
installed without its own pins, as JaxMARL is (``pip install --no-deps -r requirements/offline-rl-no-deps.txt``
after ``pip install -e ".[offline-rl]"``)::

    python -m comat_lab.offline_rl --algo td3bc --dataset data/hc-medium-1000.h5 --env 2-halfcheetah \\
        --steps 150000 --eval-every 25000 --out runs/td3bc-s0.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from comat_core import tiny

ALGOS = ("iql", "td3bc")


def transitions(path: Path, val_fraction: float, seed: int) -> tuple[Any, dict[str, Any]]:
    """The training episodes of the dataset at ``path`` as a d3rlpy ``MDPDataset`` of joint observations and
    actions (the agents' arrays concatenated in agent order), and a description of them."""
    import d3rlpy

    from comat_core.data.dataset import MultiAgentDataset
    from comat_core.training.train import split_episodes

    data = MultiAgentDataset.load(path)
    if data.discrete:
        raise SystemExit("offline_rl: these anchors are for continuous actions (MuJoCo tasks)")
    starts, ends = data.episode_bounds()
    train_ep, _ = split_episodes(len(starts), val_fraction, seed)
    rows = np.concatenate([np.arange(starts[e], ends[e]) for e in train_ep])
    n = len(rows)
    terminals = data.terminals[rows].astype(np.float32)
    # every episode ends in a terminal or a time-out: the last step of an episode that did not terminate
    timeouts = (np.isin(rows, ends - 1) & (terminals == 0)).astype(np.float32)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=data.observations[rows].reshape(n, -1).astype(np.float32),
        actions=data.actions[rows].reshape(n, -1).astype(np.float32),
        rewards=data.rewards[rows].astype(np.float32),
        terminals=terminals,
        timeouts=timeouts,
    )
    return dataset, {"sha256": data.sha256(), "episodes": len(train_ep), "transitions": n}


def make_algo(name: str, seed: int) -> Any:
    """d3rlpy's IQL or TD3+BC with its MuJoCo reproduction settings, on the CPU."""
    import d3rlpy

    d3rlpy.seed(seed)
    if name == "iql":
        return d3rlpy.algos.IQLConfig(
            actor_learning_rate=3e-4, critic_learning_rate=3e-4, batch_size=256, weight_temp=3.0, max_weight=100.0,
            expectile=0.7, reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
        ).create(device="cpu:0")
    if name == "td3bc":
        return d3rlpy.algos.TD3PlusBCConfig(
            actor_learning_rate=3e-4, critic_learning_rate=3e-4, batch_size=256, target_smoothing_sigma=0.2,
            target_smoothing_clip=0.5, alpha=2.5, update_actor_interval=2,
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
        ).create(device="cpu:0")
    raise SystemExit(f"offline_rl: --algo is one of {', '.join(ALGOS)}, got {name!r}")


def play(algo: Any, env_name: str, seeds: list[int], max_steps: int | None = None) -> list[dict[str, Any]]:
    """The trained policy over full episodes of ``env_name`` in lockstep, one ``predict`` call per step (at most
    ``max_steps`` steps each, if given)."""
    from comat_core.envs import make_env
    from comat_core.episode import Decision, play_episodes

    envs = [make_env(env_name) for _ in seeds]
    spec = envs[0].spec

    def act(t: int, sessions: list[int], teams: list[list[Any]]) -> list[Decision]:
        del t, sessions
        start = time.perf_counter()
        obs = np.stack([np.concatenate([a.observation for a in team]) for team in teams]).astype(np.float32)
        joint = np.clip(algo.predict(obs), spec.action_low, spec.action_high).astype(np.float32)
        ms = (time.perf_counter() - start) * 1e3
        return [Decision(list(j.reshape(spec.n_agents, spec.act_dim)), [0.0] * spec.n_agents, [ms] * spec.n_agents)
                for j in joint]

    results = play_episodes(envs, seeds, act, history_len=0, max_steps=max_steps)
    for env in envs:
        env.close()
    return [{"seed": r.seed, "return": r.episode_return, "length": r.length} for r in results]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m comat_lab.offline_rl", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--algo", choices=ALGOS, required=True, help="iql: Implicit Q-Learning; td3bc: TD3+BC")
    p.add_argument("--dataset", type=Path, required=True, help="a MultiAgentDataset file (comat data build)")
    p.add_argument("--env", default="2-halfcheetah", help="the task the evaluation episodes play")
    p.add_argument("--steps", type=int, default=500_000, help="gradient steps (d3rlpy's reproductions: 500,000)")
    p.add_argument("--seed", type=int, default=0, help="training seed (and the split's, as comat train's)")
    p.add_argument("--val-fraction", type=float, default=0.05, help="held-out episodes, as the cpu preset's")
    p.add_argument("--seeds", type=int, nargs="+", default=[10_000 + i for i in range(16)],
                   help="environment seeds of the evaluation episodes")
    p.add_argument("--eval-every", type=int, default=0,
                   help="also play the evaluation episodes after every this many steps (0: only at the end); "
                        "each result joins the JSON's curve")
    p.add_argument("--max-steps", type=int, default=None, help="cap on each evaluation episode's length")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--out", type=Path, required=True, help="result JSON")
    p.add_argument("--progress", action="store_true", help="d3rlpy's progress bar and logs")
    args = tiny.shrink(p.parse_args(argv), "python -m comat_lab.offline_rl")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(args.threads)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # d3rlpy imports the old gym, which warns on import
        dataset, info = transitions(args.dataset, args.val_fraction, args.seed)
        algo = make_algo(args.algo, args.seed)
    every = min(args.eval_every or args.steps, args.steps)
    result: dict[str, Any] = {"algo": args.algo, "dataset": {"path": str(args.dataset), **info}, "steps": args.steps,
                              "seed": args.seed, "env": args.env, "seeds": args.seeds, "curve": []}
    train_s = 0.0
    t0 = time.perf_counter()
    # one d3rlpy "epoch" per evaluation: the policy plays the evaluation seeds after every ``every`` steps, and the
    # JSON is rewritten each time, so a long run's curve survives an interruption
    for epoch, _ in algo.fitter(dataset, n_steps=args.steps, n_steps_per_epoch=every, save_interval=10**9,
                                show_progress=args.progress, with_timestamp=False,
                                experiment_name=f"{args.algo}-{args.seed}", logger_adapter=_no_files()):
        train_s += time.perf_counter() - t0
        step = min(epoch * every, args.steps)
        episodes = play(algo, args.env, args.seeds, args.max_steps)
        returns = np.array([e["return"] for e in episodes])
        point = {"step": step, "train_s": train_s, "return_mean": float(returns.mean()),
                 "return_std": float(returns.std())}
        result["curve"].append(point)
        result.update(train_s=train_s, trained_steps=step, episodes=episodes, n_episodes=len(episodes),
                      return_mean=point["return_mean"], return_std=point["return_std"])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"{args.algo} seed {args.seed}, {step:,} steps ({train_s / 60:.1f} min of training): "
              f"{point['return_mean']:,.0f} ± {point['return_std']:,.0f} over {len(episodes)} episodes", flush=True)
        t0 = time.perf_counter()
    return 0


def _no_files() -> Any:
    """d3rlpy's logger that writes nothing to disk (the result JSON is the record)."""
    import d3rlpy

    return d3rlpy.logging.NoopAdapterFactory()


if __name__ == "__main__":
    raise SystemExit(main())
