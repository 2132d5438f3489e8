"""Service-test helpers: tiny models published into a real registry, and real servers started in-process.

Shared by the planning-service, REST, gRPC and evaluation tests: ``publish_tiny`` puts a tiny seeded COMAT into
an on-disk registry; ``make_agents`` builds a valid request for it; ``RestServer`` runs the FastAPI app on a real
uvicorn server on 127.0.0.1 and a free port in a background thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from helpers import tiny_config, tiny_model

from comat_core.artifact import save_artifact
from comat_core.config import EnvSpec, ModelConfig
from comat_core.episode import AgentState
from comat_core.planning.service import PlanningService
from comat_core.registry import ModelVersion, Registry
from comat_core.tokenizer import Tokenizer
from service.grpc.server import GrpcServer, serve_grpc


def tiny_spec(n_agents: int = 2, discrete: bool = False) -> EnvSpec:
    """The env spec of the tiny models: 3-dim observations, 2-dim continuous actions or 5 discrete ones."""
    return EnvSpec(
        name="tiny",
        n_agents=n_agents,
        obs_dim=3,
        act_dim=1 if discrete else 2,
        action_kind="discrete" if discrete else "continuous",
        n_actions=5 if discrete else 0,
    )


def tiny_artifact(path: Path, n_agents: int = 2, seed: int = 0, discrete: bool = False, **overrides: Any) -> Path:
    """Write a tiny seeded model (1 layer, 16 wide, T_p 2, T_h 1) with a fitted tokenizer to ``path``."""
    spec = tiny_spec(n_agents, discrete)
    cfg: ModelConfig = tiny_config(n_agents, act_dim=spec.act_dim, n_actions=spec.n_actions, **overrides)
    rng = np.random.default_rng(seed)
    cols = rng.normal(size=(300, n_agents, cfg.transition_dim))
    if discrete:
        cols[:, :, cfg.obs_dim] = rng.integers(0, spec.n_actions, size=(300, n_agents))
    tok = Tokenizer.fit(cols, cfg.obs_dim, cfg.act_dim, cfg.n_bins, n_actions=spec.n_actions)
    return save_artifact(path, tiny_model(cfg, seed), tok, spec, metrics={"val_loss": 1.0 + seed})


def publish_tiny(
    registry: Registry,
    tmp: Path,
    name: str = "tiny",
    seed: int = 0,
    aliases: tuple[str, ...] = ("default",),
    **kwargs: Any,
) -> ModelVersion:
    """Publish a tiny model (see :func:`tiny_artifact`) as the next version of ``name``."""
    path = tiny_artifact(tmp / f"{name}-{seed}-{len(list(tmp.glob('*')))}", seed=seed, **kwargs)
    return registry.publish(path, name, aliases=aliases)


def make_agents(n_agents: int = 2, h: int = 1, seed: int = 0, obs_dim: int = 3, act_dim: int = 2) -> list[AgentState]:
    """A valid continuous-action request: every agent with ``h`` history steps (h <= 2 for the tiny models)."""
    rng = np.random.default_rng(seed)
    return [
        AgentState(
            rng.normal(size=obs_dim).astype(np.float32),
            rng.normal(size=(h, obs_dim)).astype(np.float32),
            rng.uniform(-1, 1, size=(h, act_dim)).astype(np.float32),
            rng.normal(size=h).astype(np.float32),
        )
        for _ in range(n_agents)
    ]


def agents_json(agents: list[AgentState]) -> list[dict[str, Any]]:
    """The REST request's ``agents`` list for ``agents``."""
    return [
        {
            "observation": a.observation.tolist(),
            "history": {
                "observations": np.asarray(a.history_observations).tolist(),
                "actions": np.asarray(a.history_actions).tolist(),
                "rewards": np.asarray(a.history_rewards).tolist(),
            },
            "legal": None if a.legal is None else np.asarray(a.legal).tolist(),
        }
        for a in agents
    ]


def block_worker(service: Any, model: str = "tiny") -> threading.Event:
    """Hold ``model``'s planning worker just after its next batch until the returned event is set.

    Submits one request and parks the worker in a batch observer, so later requests stay queued.
    """
    release = threading.Event()
    entered = threading.Event()

    def hold(report: Any) -> None:
        if not release.is_set():
            entered.set()
            release.wait(10)

    service.observers.append(hold)
    service.submit(model, make_agents(), {"beam_width": 2, "horizon": 1})
    if not entered.wait(10):
        raise RuntimeError("the planning worker never took the blocking request")
    return release


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class RestServer:
    """The REST app on a real uvicorn server on 127.0.0.1 and a free port, in a background thread."""

    def __init__(self, service: Any, options: Any = None) -> None:
        import uvicorn

        from service.rest.app import create_app

        self.service = service
        self.app = create_app(service, options)
        self.port = free_port()
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self._run, name="rest-server", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _run(self) -> None:
        asyncio.run(self.server.serve())

    def start(self, timeout: float = 10.0) -> RestServer:
        self.thread.start()
        until = time.monotonic() + timeout
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > until:
                raise RuntimeError(f"the REST server did not start on port {self.port}")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10.0)


@contextlib.contextmanager
def rest_server(service: Any, options: Any = None) -> Iterator[RestServer]:
    """A started :class:`RestServer` (``options``: a ``service.rest.deps.AppOptions``), stopped on exit."""
    server = RestServer(service, options).start()
    try:
        yield server
    finally:
        server.stop()


@contextlib.contextmanager
def comat_serve(home: Path, *flags: str, timeout: float = 60.0) -> Iterator[dict[str, Any]]:
    """``comat-serve`` as a subprocess of this environment on free ports over registry ``home``; yields
    ``{"http_port", "grpc_port", "url", "target", "port_file", "proc"}`` once it is ready, and stops it with
    SIGTERM (the caller may check ``proc.returncode`` afterwards)."""
    import json
    import os
    import signal
    import subprocess
    import sys

    port_file = home.parent / f"ports-{free_port()}.json"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "COMAT_HOME": str(home)}
    cmd = [sys.executable, "-m", "service.main", "--http-port", "0", "--grpc-port", "0", "--port-file",
           str(port_file), "--home", str(home), "--threads", "1", "--log-level", "warning", *flags]
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(cmd, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    until = time.monotonic() + timeout
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > until:
            proc.kill()
            raise AssertionError(f"comat-serve did not get ready:\n{proc.communicate()[0]}")
        time.sleep(0.05)
    ports = json.loads(port_file.read_text())
    try:
        yield {**ports, "url": f"http://127.0.0.1:{ports['http_port']}",
               "target": f"127.0.0.1:{ports['grpc_port']}", "port_file": port_file, "proc": proc}
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)


class GrpcTestServer:
    """``serve_grpc`` on its own event loop in a background thread."""

    def __init__(self, service: PlanningService, **kwargs: Any) -> None:
        self.service = service
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="grpc-server", daemon=True)
        self.thread.start()
        self.started: GrpcServer = self.call(serve_grpc(service, "127.0.0.1", 0, **kwargs))

    def call(self, coro: Any, timeout: float = 10.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.started.port}"

    def session_ids(self) -> list[str]:
        async def ids() -> list[str]:
            return list(self.started.sessions.sessions)

        return list(self.call(ids()))

    def wait_sessions(self, expected: list[str], timeout: float = 5.0) -> None:
        until = time.monotonic() + timeout
        while sorted(self.session_ids()) != sorted(expected):
            assert time.monotonic() < until, f"sessions {self.session_ids()}, expected {expected}"
            time.sleep(0.01)

    def wait_gone(self, session: str, timeout: float = 5.0) -> None:
        until = time.monotonic() + timeout
        while session in self.session_ids():
            assert time.monotonic() < until, f"session {session} outlived its streams"
            time.sleep(0.01)

    def stop(self) -> None:
        self.call(self.started.stop(0))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10.0)
        self.loop.close()
        self.loop.close()
