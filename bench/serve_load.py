"""Load on a running ``comat-serve``: agent plans per second and p50/p99 latency by concurrency, transport and
mode, and the bytes each mode puts on the wire per agent and step.

N concurrent agents = N closed-loop clients, each planning one agent of a 2-halfcheetah step per request,
sending its next request as soon as the last is answered, for ``--seconds`` after a 1 s warm-up; each client
is a thread. The modes (``--modes``):

* ``joint``: ``POST /v1/plan`` / ``Plan`` with every agent's history and ``plan_agents=[i % 2]`` (the other
  agent's history is context);
* ``decentral``: ``POST /v1/plan/agent`` / ``PlanAgent``, the agent's own history and the context messages of
  its neighbours (zeros of the model's message shape), answered with the messages it sends next;
* ``brokered`` (gRPC only): ``PlanStream`` sessions, N / 2 episodes of two agents, each agent sending only its
  observation and reward per step while the server keeps the histories and steps the agents in lockstep
  (concurrencies that are not a multiple of the agents are left out).

Bytes per agent and step are the serialized request plus its answer: JSON bodies over REST, protobuf messages
over gRPC (without HTTP/2 framing or headers). REST goes through
``client.http.PlannerHttpClient`` (one connection per client), gRPC through ``client.grpc.PlannerGrpcClient``
(one channel shared by the clients). By default the script starts ``comat-serve`` itself twice (batching on,
then ``--no-batching``) on free ports with a fresh registry holding the bundled model; ``--http-url`` and
``--grpc-target`` measure an already running server instead (one pass, batching as that server was started).

    python bench/serve_load.py [--concurrency 1 4 16 64] [--seconds 4] [--beam-width 16] [--horizon 1]
                               [--max-batch 64] [--server-threads 1] [--out bench/results/serve_load.json]

Client and server share the machine's cores, so on a small machine the numbers are a lower bound.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np

from client.http import PlannerHttpClient
from comat_core import tiny
from comat_wire.agents import AgentState, Message
from comat_wire.rest import agent_plan_body, plan_body

REPO = Path(__file__).resolve().parents[1]
MODEL = "halfcheetah-medium@default"
WARMUP_S = 1.0
"""Seconds of every cell before its latencies count (``--warmup``)."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16, 64], help="concurrent agents")
    p.add_argument("--seconds", type=float, default=4.0, help="measured seconds per cell (after the warm-up)")
    p.add_argument("--warmup", type=float, default=WARMUP_S, help="seconds of warm-up per cell")
    p.add_argument("--beam-width", type=int, default=16, help="planner beam width of every request")
    p.add_argument("--horizon", type=int, default=1, help="planner horizon of every request")
    p.add_argument("--max-batch", type=int, default=64, help="--max-batch of the started servers")
    p.add_argument("--max-wait-ms", type=float, default=2.0, help="--max-wait-ms of the started servers")
    p.add_argument("--server-threads", type=int, default=1, help="torch threads of the started servers")
    p.add_argument("--transports", nargs="+", default=["rest", "grpc"], choices=["rest", "grpc"])
    p.add_argument("--modes", nargs="+", default=["joint", "decentral", "brokered"],
                   choices=["joint", "decentral", "brokered"], help="what each request carries (see above)")
    p.add_argument("--http-url", default=None, help="measure this running server instead (e.g. http://host:8000)")
    p.add_argument("--grpc-target", default=None, help="gRPC target of that server (e.g. host:50051)")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "serve_load.json")
    return tiny.shrink(p.parse_args(argv), "bench/serve_load.py")


def request_agents(version: dict[str, Any], seed: int = 0) -> list[AgentState]:
    """A mid-episode joint step for the model: every agent with a full T_p-step history."""
    spec, cfg = version["env_spec"], version["config"]
    rng = np.random.default_rng(seed)
    h, obs_dim, act_dim = cfg["context_len"], spec["obs_dim"], spec["act_dim"]
    return [
        AgentState(
            rng.normal(0, 0.1, obs_dim),
            rng.normal(0, 0.1, (h, obs_dim)),
            rng.uniform(-1, 1, (h, act_dim)),
            rng.uniform(0, 2, h),
        )
        for _ in range(spec["n_agents"])
    ]


def summarise(latencies: list[float], errors: int, seconds: float) -> dict[str, Any]:
    ms = np.array(latencies) * 1e3
    return {
        "plans": len(latencies),
        "errors": errors,
        "plans_per_s": len(latencies) / seconds,
        "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
        "p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
    }


def closed_loop(call: Callable[[int], Any], n: int, seconds: float) -> dict[str, Any]:
    """``n`` threads each calling ``call(i)`` back to back for ``WARMUP_S`` of warm-up plus ``seconds``; the
    summary."""
    latencies: list[float] = []
    errors = [0]
    lock = threading.Lock()
    start = time.monotonic()
    warm_until, stop_at = start + WARMUP_S, start + WARMUP_S + seconds

    def client_loop(i: int) -> None:
        while (now := time.monotonic()) < stop_at:
            try:
                call(i)
            except Exception:
                with lock:
                    errors[0] += now >= warm_until
                continue
            if now >= warm_until:
                with lock:
                    latencies.append(time.monotonic() - now)

    threads = [threading.Thread(target=client_loop, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return summarise(latencies, errors[0], seconds)


def neighbour_messages(version: dict[str, Any], agent: int) -> list[Message]:
    """Context messages of the model's shape from each of ``agent``'s neighbours (zeros, every entry valid)."""
    shape = version["message_shape"]
    if shape is None:
        return []
    return [Message(j, agent, np.zeros(shape, np.float32), np.ones(shape[0], bool))
            for j in version["config"]["neighbours"][agent]]


def rest_cell(url: str, version: dict[str, Any], agents: list[AgentState], planner: dict[str, Any], mode: str,
              n: int, seconds: float) -> Any:
    """One connection (a PlannerHttpClient) per client thread."""
    clients = [PlannerHttpClient(url) for _ in range(n)]
    a = len(agents)
    messages = [neighbour_messages(version, i) for i in range(a)]

    def call(i: int) -> Any:
        if mode == "decentral":
            return clients[i].plan_agent(MODEL, i % a, agents[i % a], messages[i % a], {**planner, "seed": i})
        return clients[i].plan(MODEL, agents, {**planner, "seed": i}, plan_agents=[i % a])

    try:
        return closed_loop(call, n, seconds)
    finally:
        for c in clients:
            c.close()


def grpc_cell(target: str, version: dict[str, Any], agents: list[AgentState], planner: dict[str, Any], mode: str,
              n: int, seconds: float) -> Any:
    """One channel (a PlannerGrpcClient) shared by every client thread; brokered: one stream per agent."""
    from client.grpc import PlannerGrpcClient

    a = len(agents)
    messages = [neighbour_messages(version, i) for i in range(a)]
    with PlannerGrpcClient(target) as client:
        if mode == "brokered":
            return brokered_cell(client, agents, planner, n, seconds)

        def call(i: int) -> Any:
            if mode == "decentral":
                return client.plan_agent(MODEL, i % a, agents[i % a], messages[i % a], {**planner, "seed": i},
                                         timeout_s=30)
            return client.plan(MODEL, agents, {**planner, "seed": i}, plan_agents=[i % a], timeout_s=30)

        return closed_loop(call, n, seconds)


def brokered_cell(client: Any, agents: list[AgentState], planner: dict[str, Any], n: int, seconds: float) -> Any:
    """``n // len(agents)`` streaming sessions, one stream and thread per agent; the streams are cancelled once
    the time is up (an agent whose partner has stopped would wait for it)."""
    a = len(agents)
    tag = f"{os.getpid()}-{time.monotonic_ns()}"
    streams = [client.agent_stream(f"load-{tag}-{i // a}", MODEL, i % a, a, planner=planner, seed=i // a,
                                   timeout_s=seconds + 60) for i in range(n)]
    done = threading.Event()

    def stop_streams() -> None:
        done.wait(seconds + 3.0)
        for st in streams:
            st.cancel()

    watchdog = threading.Thread(target=stop_streams)
    watchdog.start()
    try:
        return closed_loop(lambda i: streams[i].step(agents[i % a].observation, None if streams[i].t == 0 else 0.5),
                           n, seconds)
    finally:
        done.set()
        watchdog.join()


def wire_bytes(url: str, target: str | None, version: dict[str, Any], agents: list[AgentState],
               planner: dict[str, Any]) -> dict[str, dict[str, int]]:
    """Request + answer bytes per agent and step, by transport and mode, from one real exchange each."""
    import httpx

    a = len(agents)
    out: dict[str, dict[str, int]] = {"rest": {}}
    seeded = {**planner, "seed": 0}
    joint = plan_body(MODEL, agents, seeded, [0])
    alone = agent_plan_body(MODEL, 0, agents[0], neighbour_messages(version, 0), seeded)
    with httpx.Client(base_url=url, timeout=60) as http:
        for mode, path, body in (("joint", "/v1/plan", joint), ("decentral", "/v1/plan/agent", alone)):
            answer = http.post(path, json=body)
            answer.raise_for_status()
            out["rest"][mode] = len(json.dumps(body, separators=(",", ":"))) + len(answer.content)
    if target is None or not grpc_available():
        return out
    import grpc

    from comat_wire.grpc import messages as convert
    from comat_wire.grpc._gen import planner_pb2 as pb
    from comat_wire.grpc._gen import planner_pb2_grpc as pb_grpc

    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.PlannerStub(channel)
        req = convert.plan_request(MODEL, agents, seeded, [0])
        out["grpc"] = {"joint": req.ByteSize() + stub.Plan(req, timeout=60).ByteSize()}
        areq = convert.agent_plan_request(MODEL, 0, agents[0], neighbour_messages(version, 0), seeded)
        out["grpc"]["decentral"] = areq.ByteSize() + stub.PlanAgent(areq, timeout=60).ByteSize()
        sizes: list[int] = []

        def one_agent(i: int) -> None:  # a session's streams step together: one thread per agent
            step = pb.StreamRequest(step=pb.StreamStep(t=0, observation=np.asarray(agents[i].observation,
                                                                                   np.float32).tolist()))
            opened = pb.StreamRequest(open=pb.StreamOpen(session_id=f"bytes-{os.getpid()}", model=MODEL, agent=i,
                                                         n_agents=a, planner=convert.planner_message(planner)))
            call = stub.PlanStream(iter([opened, step, pb.StreamRequest(close=pb.StreamClose())]), timeout=60)
            for reply in call:
                sizes.append(step.ByteSize() + reply.ByteSize())

        threads = [threading.Thread(target=one_agent, args=(i,)) for i in range(a)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        out["grpc"]["brokered"] = max(sizes)
    return out


@contextmanager
def started_server(*flags: str) -> Iterator[tuple[str, str | None]]:
    """``comat-serve`` with ``flags`` on free ports with a fresh registry (the bundled model), stopped with SIGTERM;
    yields its REST URL and gRPC target (the benchmarks that need a real server share it)."""
    with started_server_process(*flags) as (url, grpc, _):
        yield url, grpc


@contextmanager
def started_server_process(*flags: str) -> Iterator[tuple[str, str | None, subprocess.Popen[bytes]]]:
    """:func:`started_server`, also yielding the server's process (whose memory a benchmark reads); a later flag
    overrides an earlier one (``--grpc-port -1``: REST only)."""
    with tempfile.TemporaryDirectory(prefix="comat-serve-bench-") as tmp:
        port_file = Path(tmp) / "ports.json"
        cmd = [sys.executable, "-m", "service.main", "--home", str(Path(tmp) / "home"), "--http-port", "0",
               "--grpc-port", "0", "--port-file", str(port_file), "--log-level", "warning", *flags]
        proc = subprocess.Popen(cmd, cwd=REPO, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
        try:
            until = time.monotonic() + 120
            while not port_file.exists():
                if proc.poll() is not None or time.monotonic() > until:
                    raise SystemExit(f"comat-serve did not start (exit {proc.poll()})")
                time.sleep(0.1)
            ports = json.loads(port_file.read_text())
            grpc = f"127.0.0.1:{ports['grpc_port']}" if ports["grpc_port"] else None
            yield f"http://127.0.0.1:{ports['http_port']}", grpc, proc
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)


def grpc_available() -> bool:
    try:
        import client.grpc  # noqa: F401
    except ImportError as exc:
        print(f"note: gRPC skipped, client.grpc is not importable ({exc})")
        return False
    return True


def run_pass(args: argparse.Namespace, url: str, target: str | None, label: str) -> list[dict[str, Any]]:
    with PlannerHttpClient(url) as client:
        ref = client.model("halfcheetah-medium")["aliases"]["default"]
        version = client.version("halfcheetah-medium", ref)
    agents = request_agents(version)
    planner = {"beam_width": args.beam_width, "horizon": args.horizon}
    use_grpc = "grpc" in args.transports and target is not None and grpc_available()
    sizes = wire_bytes(url, target if use_grpc else None, version, agents, planner)
    cells: dict[str, Callable[..., Any]] = {
        "rest": lambda mode, n: rest_cell(url, version, agents, planner, mode, n, args.seconds)}
    if use_grpc:
        cells["grpc"] = lambda mode, n: grpc_cell(str(target), version, agents, planner, mode, n, args.seconds)
    rows = []
    for transport in [t for t in args.transports if t in cells]:
        for mode in args.modes:
            if mode == "brokered" and transport == "rest":
                continue  # the brokered sessions are gRPC streams
            for n in args.concurrency:
                if mode == "brokered" and n % len(agents):
                    continue  # whole episodes only
                row = {"batching": label, "transport": transport, "mode": mode, "concurrency": n,
                       "bytes_per_agent_step": sizes.get(transport, {}).get(mode), **cells[transport](mode, n)}
                print_row(row)
                rows.append(row)
    return rows


def print_row(row: dict[str, Any]) -> None:
    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    print(f"{row['batching']:>8} {row['transport']:>5} {row['mode']:>9} {row['concurrency']:>5} "
          f"{row['bytes_per_agent_step'] or '-':>7} {row['plans_per_s']:>9.1f} "
          f"{fmt(row['p50_ms']):>8} {fmt(row['p99_ms']):>8} {row['errors']:>6}", flush=True)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    global WARMUP_S
    args = parse_args(argv)
    WARMUP_S = args.warmup
    print(f"{'batching':>8} {'proto':>5} {'mode':>9} {'conc':>5} {'bytes':>7} {'plans/s':>9} {'p50 ms':>8} "
          f"{'p99 ms':>8} {'errors':>6}")
    rows: list[dict[str, Any]] = []
    if args.http_url:
        rows += run_pass(args, args.http_url, args.grpc_target, "server")
    else:
        for batching in (True, False):
            flags = ["--threads", str(args.server_threads), "--max-batch", str(args.max_batch), "--max-wait-ms",
                     str(args.max_wait_ms), "--batching" if batching else "--no-batching"]
            with started_server(*flags) as (url, target):
                rows += run_pass(args, url, target, "on" if batching else "off")
    result = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
