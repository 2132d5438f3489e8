"""Does a server give memory back after bursts of large plans?

Starts ``comat-serve`` (as ``bench/serve_priority.py`` does) once with ``--release-memory`` (the default) and once
with ``--no-release-memory``, warms it with a greedy and a small beam plan, then sends ``--bursts`` bursts of
``--large`` concurrent plans of the largest size the server allows (beam 256, n_expand 16, horizon 2, two agents
with history). It samples the server's resident set (``/proc/PID/statm``) every 50 ms and prints and writes it
before the bursts, at its peak, right after the last burst and after ``--settle`` idle seconds and one more small
plan.

    OMP_WAIT_POLICY=PASSIVE python bench/serve_memory.py [--bursts 2] [--large 4] \
        [--out bench/results/serve_memory.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before anything starts OpenMP

import argparse
import json
import platform
import sys
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_priority import GREEDY, LARGE, MODEL, REPO, burst, request_agents, serve

from client.http import PlannerHttpClient
from comat_core import tiny

SMALL = {"beam_width": 16, "horizon": 1, "seed": 0}


def rss_mib(pid: int) -> float:
    """Resident set of process ``pid``, MiB."""
    return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class Sampler:
    """The peak resident set of a process, sampled every ``every`` seconds in a background thread."""

    def __init__(self, pid: int, every: float = 0.05) -> None:
        self.pid, self.every, self.peak = pid, every, 0.0
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.done.wait(self.every):
            self.peak = max(self.peak, rss_mib(self.pid))

    def stop(self) -> float:
        self.done.set()
        self.thread.join()
        return self.peak


def run(flag: str, args: argparse.Namespace) -> dict[str, Any]:
    """One server: its resident set before, during and after the bursts."""
    with serve(flag) as (url, proc), PlannerHttpClient(url, timeout=900) as client:
        agents = request_agents(client)
        for planner in (GREEDY, SMALL, GREEDY):
            client.plan(MODEL, agents, planner)
        time.sleep(1.0)
        before = rss_mib(proc.pid)
        sampler = Sampler(proc.pid)
        started = time.perf_counter()
        for _ in range(args.bursts):
            threads, _ = burst(url, agents, args.large, LARGE)
            for t in threads:
                t.join()
        seconds = time.perf_counter() - started
        peak = sampler.stop()
        right_after = rss_mib(proc.pid)
        time.sleep(args.settle)
        client.plan(MODEL, agents, GREEDY)
        settled = rss_mib(proc.pid)
    row = {"release_memory": flag == "--release-memory", "before_mib": round(before), "peak_mib": round(peak),
           "right_after_mib": round(right_after), "settled_mib": round(settled),
           "left_over_mib": round(settled - before), "bursts_s": round(seconds, 1)}
    print(f"{flag:>20} {row['before_mib']:>7} {row['peak_mib']:>7} {row['right_after_mib']:>11} "
          f"{row['settled_mib']:>8} {row['left_over_mib']:>9} {row['bursts_s']:>8}", flush=True)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bursts", type=int, default=2, help="bursts of large plans, one after the other")
    p.add_argument("--large", type=int, default=4, help="concurrent large plans per burst")
    p.add_argument("--settle", type=float, default=2.0, help="idle seconds before the last reading")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "serve_memory.json")
    args = tiny.shrink(p.parse_args(), "bench/serve_memory.py")
    from comat_core.hardware import describe

    print(describe(), flush=True)
    print(f"{args.bursts} bursts of {args.large} plans {LARGE}; resident set of comat-serve, MiB")
    print(f"{'':>20} {'before':>7} {'peak':>7} {'right after':>11} {'settled':>8} {'left over':>9} {'bursts s':>8}")
    rows = [run(flag, args) for flag in ("--release-memory", "--no-release-memory")]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                                    "load_average": os.getloadavg(), "large": LARGE, "bursts": args.bursts,
                                    "per_burst": args.large, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
