"""Does a cheap plan still answer at once while the largest plans a server allows saturate it?

Starts ``comat-serve`` (REST, one torch thread, two search threads, a fresh registry holding the bundled model)
once with scheduling by cost and once without (``--no-schedule-by-cost``: one queue per model version, served
oldest first). In each, ``--large`` clients send the largest plan the server allows at the same moment (beam 256,
n_expand 16, horizon 2, both agents with a full history), and 0.3 s later a probe sends a seeded greedy two-agent
plan, then another every ``--every`` seconds for as long as any large plan is unanswered. It prints and writes
the first probe's latency, all probes' (median, p90, max), and how long the large plans took in all (preempting
them costs them about the probes' own planning time), and checks that every probe's answer is bit for bit the
one the idle server gave.

    OMP_WAIT_POLICY=PASSIVE python bench/serve_priority.py [--large 8] [--every 0.3] \
        [--out bench/results/serve_priority.json]

Client and server share the machine's cores, so on a small machine the numbers are a bound, not a profile.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before anything starts OpenMP

import argparse
import contextlib
import json
import platform
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_load import started_server_process

from client.http import PlannerHttpClient
from comat_core import tiny
from comat_wire.agents import AgentState

REPO = Path(__file__).resolve().parents[1]
MODEL = "halfcheetah-medium"
LARGE = {"beam_width": 256, "n_expand": 16, "horizon": 2}
GREEDY = {"mode": "greedy", "seed": 7}


@contextlib.contextmanager
def serve(*flags: str) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """``comat-serve`` with ``flags`` (REST only, one torch thread, free port, fresh registry with the bundled model),
    stopped with SIGTERM; yields its URL and process (whose memory the memory benchmark reads)."""
    with started_server_process("--grpc-port", "-1", "--threads", "1", *flags) as (url, _, proc):
        yield url, proc


def request_agents(client: PlannerHttpClient, seed: int = 0) -> list[AgentState]:
    """A mid-episode joint step of the bundled model: both agents with a full T_p-step history."""
    version = client.version(MODEL, client.model(MODEL)["aliases"]["default"])
    spec, cfg = version["env_spec"], version["config"]
    rng = np.random.default_rng(seed)
    h, obs_dim, act_dim = cfg["context_len"], spec["obs_dim"], spec["act_dim"]
    return [AgentState(rng.normal(0, 0.1, obs_dim), rng.normal(0, 0.1, (h, obs_dim)), rng.uniform(-1, 1, (h, act_dim)),
                       rng.uniform(0, 2, h)) for _ in range(spec["n_agents"])]


def burst(url: str, agents: list[AgentState], n: int, planner: dict[str, Any]) -> tuple[list[threading.Thread],
                                                                                        list[float]]:
    """Start ``n`` clients that each send one ``planner`` plan at the same moment; returns once all are sent
    (their threads, and their latencies once answered)."""
    latencies: list[float] = []
    lock = threading.Lock()
    clients = [PlannerHttpClient(url, timeout=900) for _ in range(n)]  # connections made before the start
    ready = threading.Barrier(n + 1)

    def one(seed: int) -> None:
        with clients[seed] as client:
            ready.wait()
            t = time.perf_counter()
            client.plan(MODEL, agents, {**planner, "seed": seed})
            with lock:
                latencies.append(time.perf_counter() - t)

    threads = [threading.Thread(target=one, args=(s,)) for s in range(n)]
    for t in threads:
        t.start()
    ready.wait()
    return threads, latencies


def run(flags: tuple[str, ...], label: str, args: argparse.Namespace) -> dict[str, Any]:
    """One server: the greedy probes' latencies while ``args.large`` large plans are in flight."""
    with serve(*flags) as (url, _), PlannerHttpClient(url, timeout=900) as probe:
        agents = request_agents(probe)
        for _ in range(3):  # warm: the model loaded, the kernels and workspaces touched
            want = probe.plan(MODEL, agents, GREEDY)["agents"]
        probe.plan(MODEL, agents, {**LARGE, "horizon": 1})
        t = time.perf_counter()
        probe.plan(MODEL, agents, GREEDY)
        idle_ms = (time.perf_counter() - t) * 1e3
        started = time.perf_counter()
        threads, large = burst(url, agents, args.large, LARGE)
        time.sleep(0.3)
        probes: list[float] = []
        identical = True
        while any(t.is_alive() for t in threads):
            t = time.perf_counter()
            got = probe.plan(MODEL, agents, GREEDY)["agents"]
            probes.append((time.perf_counter() - t) * 1e3)
            identical &= got == want
            time.sleep(args.every)
        for t in threads:
            t.join()
        makespan = time.perf_counter() - started
    row = {"scheduling": label, "idle_greedy_ms": round(idle_ms, 1), "probes": len(probes),
           "first_greedy_ms": round(probes[0], 1), "greedy_median_ms": round(statistics.median(probes), 1),
           "greedy_p90_ms": round(float(np.percentile(probes, 90)), 1), "greedy_max_ms": round(max(probes), 1),
           "large_plans": len(large), "large_all_answered_s": round(makespan, 1),
           "large_median_s": round(statistics.median(large), 1), "greedy_identical": identical}
    print(f"{label:>8} {row['idle_greedy_ms']:>9} {row['probes']:>6} {row['first_greedy_ms']:>9} "
          f"{row['greedy_median_ms']:>10} "
          f"{row['greedy_p90_ms']:>8} {row['greedy_max_ms']:>8} {row['large_all_answered_s']:>12} "
          f"{identical!s:>9}", flush=True)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--large", type=int, default=8, help="large plans sent at once")
    p.add_argument("--every", type=float, default=0.3, help="seconds between two greedy probes")
    p.add_argument("--modes", nargs="+", default=["cost", "fifo"], choices=["cost", "fifo"])
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "serve_priority.json")
    args = tiny.shrink(p.parse_args(), "bench/serve_priority.py")
    from comat_core.hardware import describe

    print(describe(), flush=True)
    print(f"{args.large} plans {LARGE} at once, greedy probes every {args.every} s while they run")
    print(f"{'mode':>8} {'idle ms':>9} {'probes':>6} {'first ms':>9} {'median ms':>10} {'p90 ms':>8} {'max ms':>8} "
          f"{'large all s':>12} {'identical':>9}")
    flags = {"cost": ("--schedule-by-cost",), "fifo": ("--no-schedule-by-cost",)}
    rows = [run(flags[m], m, args) for m in args.modes]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                                    "load_average": os.getloadavg(), "large": LARGE, "greedy": GREEDY,
                                    "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
