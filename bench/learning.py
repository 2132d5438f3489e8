"""Closed-loop quality, rung by rung: does a trained model drive the robot, and where does it go wrong?

Every rung runs on the same dataset split and the same environment seeds, and is printed side by side:

* BC-MLP (trained here on the training episodes of the dataset, or loaded with ``--bc-mlp DIR``);
* each COMAT / MAT artifact (``--model LABEL=DIR``) planned greedily (COMAT-BC) with each action decoding
  (``bin``: the argmax bin's centre; ``expectation``: the expected value over the bins), and by beam search
  (``--beam``/``--horizon``) with each decoding;
* for each rung: the return over full episodes (``--steps``, mean +- std over ``--seeds``), the step at which
  the torso first turned past 90 degrees (the cheetah on its back), and the action error (mean squared, per
  dimension) by time in the episode (steps 0-5, 5-25, 25-75, 75+) and per agent, *open loop* (at the states
  of held-out dataset episodes, against the behaviour policy's mean action there) and *closed loop* (at the
  states the rung itself visits, against the behaviour policy's mean action at those states).

    OMP_WAIT_POLICY=PASSIVE python bench/learning.py --dataset data/hc-medium.h5 \\
        --model COMAT=runs/hc --seeds 4 --steps 1000 --out bench/results/learning.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts OpenMP

import argparse
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import write_json  # bench/, beside this script

from comat_core import tiny
from comat_core.artifact import load_artifact
from comat_core.config import BCConfig
from comat_core.data.build import mean_action_return
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs import make_env
from comat_core.envs.base import MultiAgentEnv
from comat_core.envs.mamujoco import MaMuJoCoEnv
from comat_core.envs.policies import MLPPolicy, load_shipped_policy
from comat_core.episode import AgentState, run_planned_episodes
from comat_core.planning.bc_policy import BCPolicy
from comat_core.planning.planner import Planner, PlannerConfig
from comat_core.training.bc_mlp import train_bc_mlp
from comat_core.training.train import split_episodes

BUCKETS = ((0, 5), (5, 25), (25, 75), (75, 10**9))
EVAL_SEED_BASE = 10_000
Policy = Planner | BCPolicy


def bucket_names() -> list[str]:
    return [f"{lo}-{hi}" if hi < 10**9 else f"{lo}+" for lo, hi in BUCKETS]


def errors_by_bucket(t: np.ndarray, err: np.ndarray) -> dict[str, Any]:
    """Mean squared error (per dimension) by time bucket and per agent; ``err`` (N, A, act_dim) differences."""
    out: dict[str, Any] = {}
    sq = err**2
    for name, (lo, hi) in zip(bucket_names(), BUCKETS, strict=True):
        sel = (t >= lo) & (t < hi)
        out[name] = float(sq[sel].mean()) if sel.any() else None
    out["per_agent"] = [float(v) for v in sq.mean(axis=(0, 2))]
    out["all"] = float(sq.mean())
    return out


def behaviour_mean(env: MaMuJoCoEnv, policy: MLPPolicy, states: np.ndarray) -> np.ndarray:
    """The behaviour policy's mean actions (clipped to the bounds) at global states (N, S) -> (N, A, act_dim)."""
    return env.global_to_local_action(policy.act(states, None))


def torso_angle_index(env_name: str) -> int | None:
    """Where the torso's pitch sits in the global state (HalfCheetah: qpos[2], which is state index 1)."""
    return 1 if "halfcheetah" in env_name else None


def closed_loop(policy: Policy, cfg: PlannerConfig, env_name: str, seeds: list[int], steps: int,
                behaviour: MLPPolicy) -> dict[str, Any]:
    """Every seed's episode in lockstep (one planner call per step), with the behaviour's mean action at each
    visited state beside the action taken."""
    envs = [make_env(env_name) for _ in seeds]
    assert isinstance(envs[0], MaMuJoCoEnv)
    pitch = torso_angle_index(env_name)
    flips: list[int | None] = [None] * len(seeds)
    times, errs = [], []

    def on_step(k: int, t: int, e: MultiAgentEnv, actions: np.ndarray) -> None:
        state = e.state()
        assert state is not None and isinstance(e, MaMuJoCoEnv)
        times.append(t)
        errs.append(np.asarray(actions, np.float64) - behaviour_mean(e, behaviour, state[None])[0])
        if pitch is not None and flips[k] is None and abs(state[pitch]) > np.pi / 2:
            flips[k] = t

    results = run_planned_episodes(envs, policy, cfg, seeds, steps, on_step=on_step)
    for env in envs:
        env.close()
    returns = [r.episode_return for r in results]
    return {
        "returns": returns,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "flip_step": flips,
        "plan_ms_p50_per_step": float(np.median(results[0].step_ms)),
        "closed_loop_error": errors_by_bucket(np.array(times), np.array(errs)),
    }


def open_loop(policy: Policy, cfg: PlannerConfig, dataset: MultiAgentDataset, episodes: list[int],
              behaviour: MLPPolicy, env: MaMuJoCoEnv, per_episode: int, batch: int = 128) -> dict[str, Any]:
    """Plan at the states of held-out episodes (with their true histories) and compare with the behaviour's mean
    action there; ``per_episode`` states per episode, all of steps 0-25 and the rest spread evenly."""
    starts, ends = dataset.episode_bounds()
    hist_len = policy.history_len
    discrete = dataset.discrete
    picks: list[tuple[int, int]] = []  # (row, t)
    for e in episodes:
        n = int(ends[e] - starts[e])
        ts = sorted(set(range(min(25, n))) | set(np.linspace(25, n - 1, max(per_episode - 25, 0)).astype(int)))
        picks.extend((int(starts[e]) + t, t) for t in ts if t < n)
    t_all, err = [], []
    for i in range(0, len(picks), batch):
        chunk = picks[i : i + batch]
        requests = []
        for row, t in chunk:
            h = min(t, hist_len)
            agents = []
            for a in range(dataset.n_agents):
                acts = dataset.actions[row - h : row, a]
                agents.append(AgentState(dataset.observations[row, a], dataset.observations[row - h : row, a],
                                         acts if discrete else acts.reshape(h, dataset.act_dim),
                                         dataset.rewards[row - h : row], None))
            requests.append(agents)
        plans = policy.plan(requests, cfg)
        got = np.array([[np.atleast_1d(a.action) for a in p.agents] for p in plans], np.float64)
        assert dataset.states is not None
        want = behaviour_mean(env, behaviour, dataset.states[[row for row, _ in chunk]])
        err.append(got - want)
        t_all.extend(t for _, t in chunk)
    return errors_by_bucket(np.array(t_all), np.concatenate(err))


def rungs(models: list[tuple[str, Planner]], bc: BCPolicy | None, beam: PlannerConfig
          ) -> list[tuple[str, Policy, PlannerConfig]]:
    out: list[tuple[str, Policy, PlannerConfig]] = []
    if bc is not None:
        out.append(("BC-MLP", bc, PlannerConfig(mode="greedy")))
    for label, planner in models:
        for decoding in ("bin", "expectation"):
            out.append((f"{label} greedy {decoding}", planner, PlannerConfig(mode="greedy", decoding=decoding)))
        for decoding in ("bin", "expectation"):
            out.append((f"{label} beam{beam.beam_width}/h{beam.horizon} {decoding}", planner,
                        beam.replace(decoding=decoding)))
    return out


def print_table(report: dict[str, Any]) -> None:
    print(f"\nclosed-loop ladder on {report['env']} ({report['steps']} steps x {len(report['seeds'])} seeds; "
          f"behaviour mean-action return {report['behaviour']['return_mean']:.0f})")
    names = bucket_names()
    head = f"{'rung':<34} {'return':>15} {'flip':>6} " + " ".join(f"{'cl ' + n:>9}" for n in names)
    head += " " + " ".join(f"{'ol ' + n:>9}" for n in names) + f" {'ms':>6}"
    print(head)
    for r in report["rungs"]:
        cl, ol = r["closed_loop_error"], r["open_loop_error"]
        flips = [f for f in r["flip_step"] if f is not None]
        flip = f"{min(flips)}" if flips else "-"
        line = f"{r['name']:<34} {r['return_mean']:>8.0f} +-{r['return_std']:>5.0f} {flip:>6} "
        line += " ".join(f"{cl[n]:>9.5f}" if cl[n] is not None else f"{'-':>9}" for n in names)
        line += " " + " ".join(f"{ol[n]:>9.5f}" if ol[n] is not None else f"{'-':>9}" for n in names)
        print(line + f" {r['plan_ms_p50_per_step']:>6.1f}")
    print("flip: first step with the torso past 90 degrees (worst seed); cl/ol: closed/open-loop action MSE vs "
          "the behaviour's mean action, by step of the episode; ms: one planner call for every seed's episode")


def behaviour_rung(env_name: str, behaviour_name: str, seeds: list[int], steps: int) -> dict[str, Any]:
    """The behaviour policy's mean actions through the same environment adapter (the reference return)."""
    returns = [mean_action_return(env_name, behaviour_name, seed, steps) for seed in seeds]
    return {"returns": returns, "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, required=True, help="the dataset the models were trained on")
    parser.add_argument("--model", action="append", default=[], metavar="LABEL=DIR",
                        help="a COMAT/MAT artifact directory to evaluate (repeatable)")
    parser.add_argument("--bc-mlp", type=Path, help="a trained BC-MLP artifact (default: train one into --work)")
    parser.add_argument("--no-bc-mlp", action="store_true", help="leave the BC-MLP rung out")
    parser.add_argument("--bc-steps", type=int, default=BCConfig.max_steps, help="BC-MLP training steps")
    parser.add_argument("--work", type=Path, default=Path("runs/learning"), help="where a BC-MLP is trained")
    parser.add_argument("--val-fraction", type=float, default=0.05,
                        help="the models' validation fraction (the split BC-MLP trains on and open loop reads)")
    parser.add_argument("--seed", type=int, default=0, help="the models' training seed (the same split)")
    parser.add_argument("--seeds", type=int, default=4, help="environment seeds (10000, 10001, ...)")
    parser.add_argument("--steps", type=int, default=1000, help="steps per episode (1000 = the full episode)")
    parser.add_argument("--beam", type=int, default=16, help="beam width of the beam rungs")
    parser.add_argument("--horizon", type=int, default=2, help="horizon of the beam rungs")
    parser.add_argument("--no-beam", action="store_true", help="greedy rungs only")
    parser.add_argument("--open-loop-episodes", type=int, default=4, help="held-out episodes read open loop")
    parser.add_argument("--open-loop-states", type=int, default=100,
                        help="states read open loop per held-out episode (steps 0-25 always, the rest evenly)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", type=Path, default=Path("bench/results/learning.json"))
    args = tiny.shrink(parser.parse_args(argv), "bench/learning.py")
    torch.set_num_threads(args.threads)

    dataset = MultiAgentDataset.load(args.dataset)
    env_name = str(dataset.metadata["env"])
    behaviour_name = next(iter(dataset.metadata.get("behaviour_policy", {})), None)
    if behaviour_name is None:
        raise SystemExit(f"{args.dataset}: no behaviour policy recorded in its metadata")
    behaviour = load_shipped_policy(behaviour_name)
    env = make_env(env_name)
    assert isinstance(env, MaMuJoCoEnv), "the ladder reads MaMuJoCo states"
    starts, _ = dataset.episode_bounds()
    _, val_ep = split_episodes(len(starts), args.val_fraction, args.seed)
    held_out = [int(e) for e in val_ep[: args.open_loop_episodes]]
    seeds = [EVAL_SEED_BASE + i for i in range(args.seeds)]

    bc = None
    if not args.no_bc_mlp:
        if args.bc_mlp is None:
            t0 = time.perf_counter()
            result = train_bc_mlp(dataset, BCConfig(max_steps=args.bc_steps, val_fraction=args.val_fraction,
                                                    seed=args.seed), args.work / "bc-mlp")
            print(f"BC-MLP trained in {time.perf_counter() - t0:.0f} s: {result.metrics}")
            args.bc_mlp = result.artifact_dir
        bc = BCPolicy.load(args.bc_mlp)
    models = []
    for item in args.model:
        label, _, path = item.partition("=")
        models.append((label, Planner(load_artifact(path or label))))
    beam = PlannerConfig(beam_width=args.beam, horizon=args.horizon, seed=0)
    report: dict[str, Any] = {
        "benchmark": "learning", "dataset": str(args.dataset), "env": env_name, "steps": args.steps,
        "seeds": seeds, "open_loop_episodes": held_out,
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "torch": torch.__version__, "threads": args.threads},
        "behaviour": behaviour_rung(env_name, behaviour_name, seeds, args.steps),
        "rungs": [],
    }
    chosen = rungs(models, bc, beam)
    if args.no_beam:
        chosen = [r for r in chosen if r[2].mode == "greedy"]
    for name, policy, cfg in chosen:
        t0 = time.perf_counter()
        row: dict[str, Any] = {"name": name, "planner": cfg.to_dict()}
        row.update(closed_loop(policy, cfg, env_name, seeds, args.steps, behaviour))
        row["open_loop_error"] = open_loop(policy, cfg, dataset, held_out, behaviour, env,
                                           per_episode=args.open_loop_states)
        row["wall_s"] = time.perf_counter() - t0
        report["rungs"].append(row)
        print(f"{name}: return {row['return_mean']:.0f} +- {row['return_std']:.0f} ({row['wall_s']:.0f} s)",
              flush=True)
    print_table(report)
    write_json(args.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
