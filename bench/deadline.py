"""How close to its deadline does a plan that cannot make it come back, over REST and gRPC?

Starts ``comat-serve`` on 127.0.0.1 and free ports over a fresh registry (the bundled 2-halfcheetah model), then
sends plans that need several times their deadline (beam 256, n_expand 4, horizon 2: about half a second here)
with ``deadline_ms`` (REST) or a gRPC deadline of 20, 50 and 100 ms. For each it prints the status and the
wall time the client waited (median and max over ``--repeats``), the overshoot past the deadline, and how long
the next small plan took (the worker must be free again at once: the late plan is stopped between tokens).

    OMP_WAIT_POLICY=PASSIVE python bench/deadline.py --out bench/results/deadline.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_load import started_server

from client.grpc import PlannerGrpcClient
from comat_core import tiny
from comat_core.envs import make_env
from comat_core.errors import DeadlineExceeded
from comat_wire.agents import AgentState

SLOW = {"beam_width": 256, "n_expand": 4, "horizon": 2}
SMALL = {"mode": "greedy"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--deadlines", type=float, nargs="+", default=[20.0, 50.0, 100.0], help="milliseconds")
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--out", type=Path, default=Path("bench/results/deadline.json"))
    args = tiny.shrink(p.parse_args(), "bench/deadline.py")
    from comat_core.hardware import describe

    print(describe(), flush=True)
    env = make_env("2-halfcheetah")
    obs = env.reset(seed=0)
    states = [AgentState.start(np.asarray(o, np.float32), act_dim=3) for o in obs]
    body = {"agents": [{"observation": np.asarray(o).tolist()} for o in obs]}
    rows: list[dict[str, object]] = []
    with started_server("--threads", "1") as (url, target):
        http = httpx.Client(base_url=url, timeout=60)
        grpc_client = PlannerGrpcClient(str(target))
        for _ in range(3):  # warm: the model loaded, the workspaces grown
            http.post("/v1/plan", json={**body, "planner": SLOW})
        t = time.perf_counter()
        http.post("/v1/plan", json={**body, "planner": SLOW})
        full_ms = (time.perf_counter() - t) * 1000
        print(f"the slow plan without a deadline: {full_ms:.0f} ms")

        def rest(deadline: float) -> str:
            r = http.post("/v1/plan", json={**body, "planner": SLOW, "deadline_ms": deadline})
            return str(r.status_code)

        def grpc(deadline: float) -> str:
            try:
                grpc_client.plan("halfcheetah-medium", states, planner=SLOW, timeout_s=deadline / 1000)
                return "OK"
            except DeadlineExceeded:
                return "DEADLINE_EXCEEDED"

        print(f"{'transport':>9} {'deadline':>8} {'status':>18} {'median ms':>9} {'max ms':>7} "
              f"{'over (median)':>13} {'next plan ms':>12}")
        for transport, call in (("REST", rest), ("gRPC", grpc)):
            for deadline in args.deadlines:
                waited, after, statuses = [], [], []
                for _ in range(args.repeats):
                    t = time.perf_counter()
                    statuses.append(call(deadline))
                    waited.append((time.perf_counter() - t) * 1000)
                    t = time.perf_counter()
                    http.post("/v1/plan", json={**body, "planner": SMALL})
                    after.append((time.perf_counter() - t) * 1000)
                row = {"transport": transport, "deadline_ms": deadline,
                       "statuses": sorted(set(statuses)), "median_ms": round(statistics.median(waited), 1),
                       "max_ms": round(max(waited), 1),
                       "overshoot_median_ms": round(statistics.median(waited) - deadline, 1),
                       "next_plan_median_ms": round(statistics.median(after), 1)}
                rows.append(row)
                print(f"{transport:>9} {deadline:>8.0f} {','.join(row['statuses']):>18} "  # type: ignore[arg-type]
                      f"{row['median_ms']:>9} {row['max_ms']:>7} {row['overshoot_median_ms']:>13} "
                      f"{row['next_plan_median_ms']:>12}", flush=True)
        grpc_client.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                                    "load_average": os.getloadavg(), "slow_plan_ms": round(full_ms, 1),
                                    "planner": SLOW, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
