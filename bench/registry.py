"""Registry latency on each backend side by side: publish, resolve, cold and cached loads, and a new replica's start.

Usage: ``python bench/registry.py [--repeats 7] [--starts 3] [--backends local postgres+s3]
[--out bench/results/registry.json]``. The model is a 2-halfcheetah COMAT 128 wide with 4 layers. ``local`` is the
embedded registry (SQLite and a directory); ``postgres+s3`` is a PostgreSQL index and an S3 bucket (SeaweedFS),
both started here by the test suite's own start functions (``tests/backends.py``, which needs the ``dev`` extra and
PostgreSQL's server binaries) on 127.0.0.1 and free ports, and stopped at the end; a backend that cannot start is
left out with the reason. Each figure is the median over the repeats, every repeat on a fresh registry (a new
database and prefix), every cold load through a fresh ``Registry`` on a fresh home (an empty model cache and, on
S3, an empty blob cache):

- publish: new content; republish: identical content (found, not stored again);
- resolve (first): ``name@alias`` in a fresh ``Registry``; resolve (cached): the same again, which is what every
  plan pays (one check of the index's generation);
- load (cold): resolve, read and verify both blobs (on S3: download them into the fresh cache), build the model;
- load (blob cache): a fresh ``Registry`` on the home a cold load filled (a replica restarted: no S3 read);
- load (cached): the same ``Registry`` again (the in-memory model cache);
- replica start to first plan: ``comat-serve`` started with a fresh ``COMAT_HOME`` on the registry until its
  first ``POST /v1/plan`` answers 200 (process start, torch, the registry, loading the model, one plan).
"""

from __future__ import annotations

import os

# Before torch starts its OpenMP runtime: spinning threads on small shared machines distort small timings.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import contextlib
import json
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import write_json  # bench/, beside this script
from rich.console import Console
from rich.table import Table

from comat_core.artifact import save_artifact
from comat_core.config import EnvSpec, ModelConfig
from comat_core.model import COMAT
from comat_core.registry import Registry, open_registry
from comat_core.tokenizer import Tokenizer

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
BACKENDS = ("local", "postgres+s3")
LABELS = {
    "publish": "publish (new content)",
    "republish": "publish (identical content)",
    "resolve": "resolve name@alias (first)",
    "resolve_cached": "resolve name@alias (cached: per plan)",
    "load": "resolve + load (cold)",
    "load_blob_cache": "resolve + load (blob cache, fresh Registry)",
    "cached": "resolve + load (in memory)",
    "replica_first_plan": "replica start to first plan",
}


def build_artifact(out: Path, seed: int) -> Path:
    """A 2-halfcheetah COMAT artifact, 128 wide, 4 layers, 4 heads, random weights."""
    spec = EnvSpec(name="2-halfcheetah", n_agents=2, obs_dim=12, act_dim=3)
    config = ModelConfig.for_env(spec, n_embd=128, n_layer=4, n_head=4)
    torch.manual_seed(seed)
    columns = np.random.default_rng(seed).standard_normal((4096, 2, config.transition_dim)).astype(np.float32)
    tokenizer = Tokenizer.fit(columns, obs_dim=12, act_dim=3, n_bins=config.n_bins)
    return save_artifact(out, COMAT(config), tokenizer, spec, metrics={"val_loss": 0.0})


def timed(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


@dataclass
class Backend:
    """How to open a fresh registry on one backend, and what ``comat-serve`` needs to reach it."""

    name: str
    fresh: Callable[[], dict[str, str]]
    """A new empty registry: its ``--index`` and ``--blobs`` (empty for the embedded one)."""
    env: dict[str, str] = field(default_factory=dict)
    """Variables a process on it needs (the S3 endpoint and credentials)."""

    def open(self, home: Path, urls: dict[str, str]) -> Registry:
        return open_registry(home, index=urls.get("index"), blobs=urls.get("blobs"))


@contextlib.contextmanager
def backends(names: list[str], console: Console) -> Iterator[tuple[list[Backend], dict[str, str]]]:
    """The backends asked for that can run here (servers started for them), and why the others are left out."""
    out, skipped = [], {}
    with contextlib.ExitStack() as stack:
        for name in names:
            if name == "local":
                out.append(Backend("local", dict))
                continue
            try:
                out.append(stack.enter_context(_postgres_s3()))
            except BaseException as exc:  # a missing server binary is reported (pytest's skip is a BaseException)
                if isinstance(exc, KeyboardInterrupt):
                    raise
                skipped[name] = f"{type(exc).__name__}: {exc}"
                console.print(f"[yellow]{name}: left out ({skipped[name]})[/yellow]")
        yield out, skipped


@contextlib.contextmanager
def _postgres_s3() -> Iterator[Backend]:
    sys.path.insert(0, str(ROOT / "tests"))
    from backends import _stop, start_postgres, start_s3, stop_s3  # the suite's own start logic: no copy here

    pg = start_postgres()
    try:
        s3 = start_s3()
        try:
            saved = {k: os.environ.get(k) for k in s3.env()}
            os.environ.update(s3.env())
            try:
                yield Backend("postgres+s3", lambda: {"index": pg.create_database(),
                                                      "blobs": f"s3://{s3.bucket}/bench-{uuid.uuid4().hex[:12]}"},
                              s3.env())
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
        finally:
            stop_s3(s3)
    finally:
        _stop(pg.proc, signal.SIGINT)


def measure(work: Path, art: Path, repeats: int, backend: Backend) -> dict[str, list[float]]:
    """Seconds per repeat for each registry operation on ``backend``."""
    times: dict[str, list[float]] = {k: [] for k in LABELS if k != "replica_first_plan"}
    for i in range(repeats):
        urls = backend.fresh()
        home = work / f"{backend.name}-home{i}"
        reg = backend.open(home, urls)
        times["publish"].append(timed(lambda reg=reg: reg.publish(art, "bench", aliases=["production"])))
        times["republish"].append(timed(lambda reg=reg: reg.publish(art, "bench")))
        # what a newly started replica sees: its own home (an empty blob cache where there is one), an empty cache
        replica_home = home if backend.name == "local" else work / f"{backend.name}-replica{i}"
        fresh = backend.open(replica_home, urls)
        times["resolve"].append(timed(lambda fresh=fresh: fresh.resolve("bench@production")))
        times["resolve_cached"].append(timed(lambda fresh=fresh: fresh.resolve("bench@production")))
        times["load"].append(timed(lambda fresh=fresh: fresh.load("bench@production")))
        times["cached"].append(timed(lambda fresh=fresh: fresh.load("bench@production")))
        restarted = backend.open(replica_home, urls)
        times["load_blob_cache"].append(timed(lambda r=restarted: r.load("bench@production")))
        for r in (reg, fresh, restarted):
            r.index.close()
    return times


def _plan_body() -> dict[str, Any]:
    rng = np.random.default_rng(0)
    agent = {"observation": rng.normal(size=12).tolist(), "history": {"observations": [], "actions": [], "rewards": []}}
    return {"model": "bench@production", "agents": [agent, agent], "planner": {"beam_width": 4, "horizon": 1}}


def replica_first_plan(work: Path, art: Path, starts: int, backend: Backend) -> list[float]:
    """Seconds from starting ``comat-serve`` with a fresh ``COMAT_HOME`` on a registry holding the model to its
    first successful plan, once per start."""
    import httpx

    urls = backend.fresh()
    if backend.name == "local":  # the embedded registry lives in the home: the replicas share that one
        shared_home = work / "local-serve-home"
        backend.open(shared_home, urls).publish(art, "bench", aliases=["production"])
    else:
        publisher = backend.open(work / "publisher", urls)
        publisher.publish(art, "bench", aliases=["production"])
        publisher.index.close()
    body = _plan_body()
    out = []
    for i in range(starts):
        home = shared_home if backend.name == "local" else work / f"{backend.name}-serve{i}"
        port_file = work / f"ports-{backend.name}-{i}.json"
        flags = [f"--{k}={v}" for k, v in urls.items()]
        cmd = [sys.executable, "-m", "service.main", "--http-port", "0", "--grpc-port", "0", "--port-file",
               str(port_file), "--home", str(home), "--threads", "1", "--log-level", "warning",
               "--default-model", "bench@production", *flags]
        env = {**os.environ, **backend.env, "OMP_WAIT_POLICY": "PASSIVE", "COMAT_HOME": str(home)}
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            while not port_file.exists():
                if proc.poll() is not None or time.perf_counter() - start > 300:
                    raise RuntimeError(f"comat-serve did not start: {proc.communicate()[1].decode()[-2000:]}")
                time.sleep(0.01)  # poll interval
            url = f"http://127.0.0.1:{json.loads(port_file.read_text())['http_port']}/v1/plan"
            answer = httpx.post(url, json=body, timeout=120)
            out.append(time.perf_counter() - start)
            if answer.status_code != 200:
                raise RuntimeError(f"the first plan answered {answer.status_code}: {answer.text[:500]}")
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=60)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--starts", type=int, default=3, help="replica starts timed per backend (0: none)")
    parser.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS))
    parser.add_argument("--out", type=Path, default=Path("bench/results/registry.json"))
    args = parser.parse_args()
    console = Console(width=150)
    result: dict[str, Any] = {"repeats": args.repeats, "starts": args.starts, "backends": {}}
    with tempfile.TemporaryDirectory() as tmp, backends(args.backends, console) as (found, skipped):
        work = Path(tmp)
        art = build_artifact(work / "artifact", seed=0)
        result["weights_bytes"] = (art / "model.safetensors").stat().st_size
        result["left_out"] = skipped
        for backend in found:
            times = measure(work, art, args.repeats, backend)
            if args.starts:
                times["replica_first_plan"] = replica_first_plan(work, art, args.starts, backend)
            ms = {key: [t * 1e3 for t in values] for key, values in times.items()}
            result["backends"][backend.name] = {"median_ms": {k: statistics.median(v) for k, v in ms.items()},
                                                "all_ms": ms}
    names = list(result["backends"])
    table = Table(title=f"registry, 128 wide x 4 layers, weights {result['weights_bytes'] / 1e6:.1f} MB, median of "
                  f"{args.repeats} ({args.starts} replica starts), ms")
    table.add_column("operation")
    for name in names:
        table.add_column(f"{name} median", justify="right")
        table.add_column(f"{name} min-max", justify="right")
    for key, label in LABELS.items():
        cells = []
        for name in names:
            values = result["backends"][name]["all_ms"].get(key)
            cells += ([f"{statistics.median(values):.2f}", f"{min(values):.2f}-{max(values):.2f}"] if values
                      else ["-", "-"])
        table.add_row(label, *cells)
    result["machine"] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
    }
    console.print(table)
    write_json(args.out, result, indent=2)


if __name__ == "__main__":
    main()
