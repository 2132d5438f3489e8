"""Tokens that carry information: observation columns kept, tokens per step and training speed, with constant
columns dropped (``comat train``'s default) and kept (``--keep-constant-columns``).

Per map, on a small dataset built by ``comat_core.data.build.build_dataset`` (SMAX: ``good``, one battle at a
time; MaMuJoCo: ``medium``; seed 0):

* observation columns kept / total: a column is dropped where every agent holds one value over the whole
  dataset (each agent may hold its own), so every agent keeps the same columns and tokens per step;
* ``padded``: what dropping each agent's own constant columns would keep instead, padded to the agent that
  keeps the most (the batch is (B, A, L): every agent needs the same number of tokens);
* training steps per minute of the ``smax-cpu`` experiment's shape (n_embd 64, 2 layers, 4 heads, T_p 1,
  T_h 1, batch 32 windows, fp32, action weight 20): the real training step (``comat_core.training.train``) on the
  real tokens, ``--warmup`` untimed then ``--steps`` timed steps, both variants alternating in one process on
  one torch thread, ``--repeats`` times; the medians are reported.

    python bench/tokens.py [--maps 5m_vs_6m 3m] [--smax-episodes 20] [--mujoco-episodes 3] [--steps 3]
                           [--repeats 3] [--out bench/results/tokens.json]
"""

from __future__ import annotations

import os

# Before torch starts OpenMP: spinning worker threads on a shared machine distort every timing.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import write_json  # bench/, beside this script

from comat_core.config import ModelConfig, TrainConfig
from comat_core.data.build import build_dataset
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs.registry import TASKS, task_info
from comat_core.hardware import cpu_info
from comat_core.model import COMAT
from comat_core.tokenizer import constant_obs_columns
from comat_core.training.train import Distributed, Prepared, _Loop, make_optimizer, prepare

MAPS = ("5m_vs_6m", "3s5z_vs_3s6z", "3m", "2s3z", "8m", "2-halfcheetah", "4-ant")
SMAX_CPU_MODEL = dict(n_embd=64, n_layer=2, n_head=4, context_len=1, horizon=1, dropout=0.0)
SMAX_CPU_TRAIN = dict(batch_size=32, learning_rate=1e-3, precision="fp32", action_weight=20.0, val_fraction=0.0)


def column_counts(dataset: MultiAgentDataset) -> dict[str, Any]:
    """Observation columns kept when constant ones drop, shared (one set for all agents) and per agent."""
    obs = dataset.observations
    shared = constant_obs_columns(obs)
    per_agent = [int((~np.all(obs[:, a] == obs[:1, a], axis=0)).sum()) for a in range(obs.shape[1])]
    return {"obs_total": int(obs.shape[2]), "obs_kept": max(1, int((~shared).sum())),
            "obs_kept_per_agent": per_agent, "obs_kept_padded": max(1, max(per_agent)),
            "dropped_columns": np.flatnonzero(shared).tolist()}


def timed_steps(data: Prepared, train: TrainConfig, warmup: int, steps: int, out: Path) -> float:
    """Seconds of ``steps`` training steps after ``warmup`` untimed ones, from freshly seeded weights."""
    torch.manual_seed(0)
    model = COMAT(data.config).train()
    optimizer = make_optimizer(model, train)
    loop = _Loop(model, model, optimizer, data, train, Distributed("cpu"), out, warmup + steps, [], None)
    for step in range(warmup):
        loop.step(step)
    t0 = time.perf_counter()
    for step in range(warmup, warmup + steps):
        loop.step(step)
    return time.perf_counter() - t0


def bench_map(name: str, args: argparse.Namespace) -> dict[str, Any]:
    family = task_info(name).family
    quality, episodes = ("good", args.smax_episodes) if family == "smax" else ("medium", args.mujoco_episodes)
    t0 = time.perf_counter()
    dataset = build_dataset(name, quality, episodes, seed=0)
    built = time.perf_counter() - t0
    spec = dataset.env_spec()
    counts = column_counts(dataset)
    model = ModelConfig.for_env(spec, **SMAX_CPU_MODEL)
    variants = {"before": True, "after": False}  # keep_constant_columns
    trains = {v: TrainConfig(**SMAX_CPU_TRAIN, max_steps=args.warmup + args.steps,  # type: ignore[arg-type]
                             keep_constant_columns=keep) for v, keep in variants.items()}
    prepared = {v: prepare(dataset, model, trains[v]) for v in variants}
    assert prepared["after"].config.obs_dim == counts["obs_kept"]
    seconds: dict[str, list[float]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for v in variants:
                seconds[v].append(timed_steps(prepared[v], trains[v], args.warmup, args.steps, Path(tmp)))
    extra = spec.act_dim + 2
    row: dict[str, Any] = {
        "map": name, "family": family, "quality": quality, "episodes": episodes, "transitions": dataset.n_steps,
        "dataset_sha256": dataset.sha256()[:12], "build_s": round(built, 1), "n_agents": spec.n_agents, **counts,
        "tokens_per_step_before": counts["obs_total"] + extra, "tokens_per_step_after": counts["obs_kept"] + extra,
        "tokens_per_step_padded": counts["obs_kept_padded"] + extra,
    }
    for v in variants:
        row[f"window_tokens_{v}"] = prepared[v].config.n_agents * prepared[v].config.block_size
        row[f"step_s_{v}"] = [round(s / args.steps, 4) for s in seconds[v]]
        row[f"steps_per_min_{v}"] = round(60.0 * args.steps / statistics.median(seconds[v]), 2)
    row["speedup"] = round(row["steps_per_min_after"] / row["steps_per_min_before"], 3)
    return row


def print_row(r: dict[str, Any]) -> None:
    print(f"{r['map']:<14} {r['obs_kept']:>4} / {r['obs_total']:<4} {r['obs_kept_padded']:>6} "
          f"{r['tokens_per_step_before']:>5} -> {r['tokens_per_step_after']:<5} "
          f"{r['steps_per_min_before']:>8.1f} -> {r['steps_per_min_after']:<8.1f} x{r['speedup']:.2f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", nargs="+", default=[m for m in MAPS if m in TASKS], choices=sorted(TASKS))
    p.add_argument("--smax-episodes", type=int, default=20)
    p.add_argument("--mujoco-episodes", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "tokens.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{'map':<14} {'kept / total':<12} {'padded':>6} {'tokens/step':<12} {'steps/min before -> after':<26}")
    rows = []
    for name in args.maps:
        rows.append(bench_map(name, args))
        print_row(rows[-1])
    cpu, _ = cpu_info()
    report = {
        "benchmark": "tokens",
        "model": SMAX_CPU_MODEL, "train": SMAX_CPU_TRAIN,
        "warmup": args.warmup, "steps": args.steps, "repeats": args.repeats, "threads": 1,
        "machine": {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
                    "torch": torch.__version__},
        "results": rows,
    }
    write_json(args.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
