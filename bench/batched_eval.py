"""Batched against sequential evaluation: episodes in lockstep (one planner call per step for all of them) or
one after the other, through ``comat-eval --local``'s own path (:func:`comat_eval.evaluate.evaluate`).

For each planner setting (greedy, the COMAT-BC variant; beam 16 / horizon 2 by default) the same episodes are
played both ways in the same run, on one torch thread, ``--repeats`` times alternating; the returns must be
identical (seeded plans do not depend on what shares their batch, nor on the search threads), and the figure is
the ratio of the median wall times, printed beside the median of each repeat's own ratio (``paired``: the runs of
a repeat follow each other, so a load that comes and goes over minutes moves both). With several ``--workers``
(search threads, ``comat-eval --workers``) both ways are played at each, and the best batched is compared with
the best sequential: more threads help lockstep, whose calls have many agents to share out, and can slow down
episodes one at a time, whose two agents are too little work to split. Prints a table and writes JSON.

Each way's seconds inside the native stepper's calls (``KernelStepper.step``, ``top1_run`` and ``select``, timed
around each call) are reported beside its wall time. Lockstep shares a step's Python and torch work among the
episodes but not that arithmetic, which is per row either way: so while the native seconds stay what they are
(both ways' are printed), the sequential wall time over its native seconds is the most batching can give
(``ceiling``), whatever the batch.

    python bench/batched_eval.py [--model halfcheetah-medium] [--episodes 8] [--steps 200] [--repeats 3]
        [--workers 1 2] [--out FILE]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP workers distort every timing here

import argparse
import contextlib
import platform
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from _common import write_json  # bench/, beside this script

from comat_core import tiny
from comat_core.hardware import describe
from comat_core.planning.steppers import KernelStepper
from comat_eval.evaluate import evaluate
from comat_eval.transports import LocalTransport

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


def compare(name: str, planner: dict[str, Any], workers: int, sequential: list[tuple[float, float, list[float]]],
            batched: list[tuple[float, float, list[float]]], repeats: int) -> dict[str, Any]:
    """One setting's row at one number of workers: medians, the paired ratio and (one worker) the ceiling;
    printed, and returned for the JSON."""
    seq_times, bat_times = [r[0] for r in sequential], [r[0] for r in batched]
    seq_native, bat_native = [r[1] for r in sequential], [r[1] for r in batched]
    seq_s, bat_s = statistics.median(seq_times), statistics.median(bat_times)
    # per repeat, so that both terms of each ratio saw the same load
    paired = statistics.median(s / b for s, b in zip(seq_times, bat_times, strict=True))
    # with several workers the native seconds are summed over threads: no ceiling then
    ceiling = statistics.median(s / n for s, n in zip(seq_times, seq_native, strict=True)) \
        if all(seq_native) and workers == 1 else None
    row = {"setting": name, "planner": planner, "workers": workers, "sequential_s": seq_s, "batched_s": bat_s,
           "speedup": seq_s / bat_s, "speedup_paired": paired, "sequential_times_s": seq_times,
           "batched_times_s": bat_times, "sequential_native_s": seq_native, "batched_native_s": bat_native,
           "ceiling": ceiling, "returns": batched[-1][2], "sequential_returns": sequential[-1][2]}
    native = f"  native {statistics.median(seq_native):5.1f} / {statistics.median(bat_native):5.1f} s" \
        if all(seq_native) else "  (torch stepper)"
    if ceiling is not None:
        native += f" (ceiling {ceiling:4.2f}x)"
    print(f"  {name:<13} {workers} worker(s)  sequential {seq_s:7.1f} s  batched {bat_s:7.1f} s  {seq_s / bat_s:5.2f}x "
          f"(paired {paired:4.2f}x){native}  (medians of {repeats})", flush=True)
    return row


def compare_best(name: str, runs: dict[tuple[int, int], list[tuple[float, float, list[float]]]],
                 workers: list[int], batch: int) -> dict[str, Any]:
    """Each way at its own best number of workers (by median), compared: the gain lockstep gives over the best
    that episodes one after the other can do here."""
    def median(w: int, b: int) -> float:
        return statistics.median(r[0] for r in runs[(w, b)])

    seq_w, bat_w = min(workers, key=lambda w: median(w, 1)), min(workers, key=lambda w: median(w, batch))
    paired = statistics.median(s[0] / b[0] for s, b in zip(runs[(seq_w, 1)], runs[(bat_w, batch)], strict=True))
    ratio = median(seq_w, 1) / median(bat_w, batch)
    print(f"  {name:<13} best of each: sequential {median(seq_w, 1):7.1f} s ({seq_w} worker(s)), batched "
          f"{median(bat_w, batch):7.1f} s ({bat_w} worker(s)): {ratio:5.2f}x (paired {paired:4.2f}x)", flush=True)
    return {"setting": name, "sequential_workers": seq_w, "batched_workers": bat_w,
            "sequential_s": median(seq_w, 1), "batched_s": median(bat_w, batch), "speedup": ratio,
            "speedup_paired": paired}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="halfcheetah-medium", help="model reference in the local registry")
    parser.add_argument("--env", default="2-halfcheetah")
    parser.add_argument("--episodes", type=int, default=8, help="episodes (environment seeds 0..N-1)")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode (1000 = full 2-halfcheetah)")
    parser.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--workers", type=int, nargs="+", default=[1],
                        help="search threads (comat-eval --workers); several: each way is played at each, and the "
                        "best batched is compared with the best sequential")
    parser.add_argument("--repeats", type=int, default=3, help="alternating runs of each way; medians are reported")
    parser.add_argument("--out", type=Path, default=Path("bench/results/batched_eval.json"))
    args = tiny.shrink(parser.parse_args(), "bench/batched_eval.py")
    torch.set_num_threads(args.threads)
    print(describe())
    seeds = list(range(args.episodes))
    rows, best = [], []
    for name in args.settings:
        planner = SETTINGS[name]
        play(args.model, planner, args.env, seeds[:1], 5, 1)  # warm-up: load, first-call allocations
        runs: dict[tuple[int, int], list[tuple[float, float, list[float]]]] = {}
        for _ in range(args.repeats):  # alternating, so that every way sees the same load
            for workers in args.workers:
                for batch in (1, len(seeds)):
                    runs.setdefault((workers, batch), []).append(
                        play(args.model, planner, args.env, seeds, args.steps, batch, workers))
        reference = runs[(args.workers[0], 1)][0][2]
        identical = all(r[2] == reference for way in runs.values() for r in way)
        for workers in args.workers:
            row = compare(name, planner, workers, runs[(workers, 1)], runs[(workers, len(seeds))], args.repeats)
            row["identical_returns"] = identical
            rows.append(row)
        if len(args.workers) > 1:
            best.append(compare_best(name, runs, args.workers, len(seeds)))
        print(f"  {name:<13} returns identical in every way: {identical}", flush=True)
    report = {
        "benchmark": "batched_eval", "model": args.model, "env": args.env, "episodes": args.episodes,
        "steps": args.steps, "threads": args.threads, "workers": args.workers, "repeats": args.repeats,
        "results": rows, "best": best,
        "machine": {"cpu": describe(), "cores": os.cpu_count(), "platform": platform.platform(),
                    "torch": torch.__version__},
    }
    write_json(args.out, report)


if __name__ == "__main__":
    main()
