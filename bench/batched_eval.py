"""Batched against sequential evaluation: episodes in lockstep (one planner call per step for all of them) or
one after the other, through ``comat-eval --local``'s own path (:func:`client.evaluate.evaluate`).

For each planner setting (greedy, the COMAT-BC variant; beam 16 / horizon 2 by default) the same episodes are
played both ways in the same run, on one torch thread, ``--repeats`` times alternating; the returns must be
identical (seeded plans do not depend on what shares their batch), and the figure is the ratio of the median wall
times, printed beside the median of each repeat's own ratio (``paired``: the two runs of a repeat follow each
other, so a load that comes and goes over minutes moves both). Prints a table and writes JSON.

Each way's seconds inside the native stepper's calls (``KernelStepper.step``, ``top1_run`` and ``select``, timed
around each call) are reported beside its wall time. Lockstep shares a step's Python and torch work among the
episodes but not that arithmetic, which is per row either way: so while the native seconds stay what they are
(both ways' are printed), the sequential wall time over its native seconds is the most batching can give
(``ceiling``), whatever the batch.

    python bench/batched_eval.py [--model halfcheetah-medium] [--episodes 8] [--steps 200] [--repeats 3] [--out FILE]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP workers distort every timing here

import argparse
import contextlib
import json
import platform
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from client.evaluate import evaluate
from client.transports import LocalTransport
from comat_core.hardware import describe
from comat_core.planning.steppers import KernelStepper

SETTINGS: dict[str, dict[str, Any]] = {
    "greedy": {"mode": "greedy"},
    "beam 16 / h2": {"mode": "beam", "beam_width": 16, "horizon": 2},
}


NATIVE_CALLS = ("step", "top1_run", "select")


@contextlib.contextmanager
def native_seconds() -> Iterator[list[float]]:
    """Time every call of the native stepper's :data:`NATIVE_CALLS` while inside; yields a one-element list
    holding their total seconds."""
    total = [0.0]
    originals = {name: getattr(KernelStepper, name) for name in NATIVE_CALLS}

    def timed(method: Any) -> Any:
        def call(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                total[0] += time.perf_counter() - start
        return call

    for name, method in originals.items():
        setattr(KernelStepper, name, timed(method))
    try:
        yield total
    finally:
        for name, method in originals.items():
            setattr(KernelStepper, name, method)


def play(model: str, planner: dict[str, Any], env: str, seeds: list[int], steps: int, batch: int, workers: int = 1,
         ) -> tuple[float, float, list[float]]:
    """Wall seconds, seconds in the native stepper and per-episode returns of the episodes, ``batch`` at a time
    in lockstep, the agents of each step searched by ``workers`` threads."""
    with LocalTransport(model, planner, workers=workers) as transport, native_seconds() as native:
        start = time.perf_counter()
        result = evaluate(transport, env, seeds, max_steps=steps, progress=False, batch=batch)
        wall = time.perf_counter() - start
    return wall, native[0], [e["return"] for e in result["episodes"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="halfcheetah-medium", help="model reference in the local registry")
    parser.add_argument("--env", default="2-halfcheetah")
    parser.add_argument("--episodes", type=int, default=8, help="episodes (environment seeds 0..N-1)")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode (1000 = full 2-halfcheetah)")
    parser.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--workers", type=int, default=1,
                        help="search threads (comat-eval --workers), the same both ways")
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
        seq_times, bat_times, seq_native, bat_native, identical = [], [], [], [], True
        for _ in range(args.repeats):  # alternating, so that both see the same load
            seq_s, seq_n, seq_returns = play(args.model, planner, args.env, seeds, args.steps, 1, args.workers)
            bat_s, bat_n, bat_returns = play(args.model, planner, args.env, seeds, args.steps, len(seeds),
                                              args.workers)
            seq_times.append(seq_s)
            bat_times.append(bat_s)
            seq_native.append(seq_n)
            bat_native.append(bat_n)
            identical = identical and seq_returns == bat_returns
        seq_s, bat_s = statistics.median(seq_times), statistics.median(bat_times)
        # per repeat, so that both terms of each ratio saw the same load
        paired = statistics.median(s / b for s, b in zip(seq_times, bat_times, strict=True))
        ceiling = statistics.median(s / n for s, n in zip(seq_times, seq_native, strict=True)) \
            if all(seq_native) else None
        row = {"setting": name, "planner": planner, "sequential_s": seq_s, "batched_s": bat_s,
               "speedup": seq_s / bat_s, "speedup_paired": paired, "identical_returns": identical,
               "sequential_times_s": seq_times,
               "batched_times_s": bat_times, "sequential_native_s": seq_native, "batched_native_s": bat_native,
               "ceiling": ceiling, "returns": bat_returns, "sequential_returns": seq_returns}
        rows.append(row)
        native = (f"  native {statistics.median(seq_native):5.1f} / {statistics.median(bat_native):5.1f} s"
                  f" (ceiling {ceiling:4.2f}x)" if ceiling is not None else "  (torch stepper)")
        print(f"  {name:<13} sequential {seq_s:7.1f} s  batched {bat_s:7.1f} s  {seq_s / bat_s:5.2f}x "
              f"(paired {paired:4.2f}x){native}  "
              f"(medians of {args.repeats})  returns identical: {identical}", flush=True)
    report = {
        "benchmark": "batched_eval", "model": args.model, "env": args.env, "episodes": args.episodes,
        "steps": args.steps, "threads": args.threads, "workers": args.workers, "repeats": args.repeats, "results": rows,
        "machine": {"cpu": describe(), "cores": os.cpu_count(), "platform": platform.platform(),
                    "torch": torch.__version__},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
