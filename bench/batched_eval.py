"""Batched against sequential evaluation: episodes in lockstep (one planner call per step for all of them) or
one after the other, through ``comat-eval --local``'s own path (:func:`client.evaluate.evaluate`).

For each planner setting (greedy, the COMAT-BC variant; beam 16 / horizon 2 by default) the same episodes are
played both ways in the same run, on one torch thread, ``--repeats`` times alternating; the returns must be
identical (seeded plans do not depend on what shares their batch), and the figure is the ratio of the median wall
times. Prints a table and writes JSON.

    python bench/batched_eval.py [--model halfcheetah-medium] [--episodes 8] [--steps 200] [--repeats 3] [--out FILE]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP workers distort every timing here

import argparse
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from client.evaluate import evaluate
from client.transports import LocalTransport
from comat_core.hardware import describe

SETTINGS: dict[str, dict[str, Any]] = {
    "greedy": {"mode": "greedy"},
    "beam 16 / h2": {"mode": "beam", "beam_width": 16, "horizon": 2},
}


def play(model: str, planner: dict[str, Any], env: str, seeds: list[int], steps: int, batch: int,
         ) -> tuple[float, list[float]]:
    """Wall seconds and per-episode returns of the episodes, ``batch`` at a time in lockstep."""
    with LocalTransport(model, planner) as transport:
        start = time.perf_counter()
        result = evaluate(transport, env, seeds, max_steps=steps, progress=False, batch=batch)
        wall = time.perf_counter() - start
    return wall, [e["return"] for e in result["episodes"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="halfcheetah-medium", help="model reference in the local registry")
    parser.add_argument("--env", default="2-halfcheetah")
    parser.add_argument("--episodes", type=int, default=8, help="episodes (environment seeds 0..N-1)")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode (1000 = full 2-halfcheetah)")
    parser.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--repeats", type=int, default=3, help="alternating runs of each way; medians are reported")
    parser.add_argument("--out", type=Path, default=Path("bench/results/batched_eval.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(describe())
    seeds = list(range(args.episodes))
    rows = []
    for name in args.settings:
        planner = SETTINGS[name]
        play(args.model, planner, args.env, seeds[:1], 5, 1)  # warm-up: load, first-call allocations
        seq_times, bat_times, identical = [], [], True
        for _ in range(args.repeats):  # alternating, so that both see the same load
            seq_s, seq_returns = play(args.model, planner, args.env, seeds, args.steps, 1)
            bat_s, bat_returns = play(args.model, planner, args.env, seeds, args.steps, len(seeds))
            seq_times.append(seq_s)
            bat_times.append(bat_s)
            identical = identical and seq_returns == bat_returns
        seq_s, bat_s = statistics.median(seq_times), statistics.median(bat_times)
        row = {"setting": name, "planner": planner, "sequential_s": seq_s, "batched_s": bat_s,
               "speedup": seq_s / bat_s, "identical_returns": identical, "sequential_times_s": seq_times,
               "batched_times_s": bat_times, "returns": bat_returns, "sequential_returns": seq_returns}
        rows.append(row)
        print(f"  {name:<13} sequential {seq_s:7.1f} s  batched {bat_s:7.1f} s  {seq_s / bat_s:5.2f}x  "
              f"(medians of {args.repeats})  returns identical: {identical}", flush=True)
    report = {
        "benchmark": "batched_eval", "model": args.model, "env": args.env, "episodes": args.episodes,
        "steps": args.steps, "threads": args.threads, "repeats": args.repeats, "results": rows,
        "machine": {"cpu": describe(), "cores": os.cpu_count(), "platform": platform.platform(),
                    "torch": torch.__version__},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
