"""Replicas that share one registry: two real ``comat-serve`` processes, each with its own ``COMAT_HOME`` (so its own
local blob cache), on one PostgreSQL index and one S3 bucket (the servers of ``tests/backends.py``), reached
through TCP gates the tests can shut, as a database or an object store that goes away.

A model published through the CLI is served by both; an alias moved through one replica is followed by the other
from its next request on; a decentralized episode whose agents alternate over both replicas plays exactly the
in-process plan; and an outage of either store answers 503 / UNAVAILABLE (never 500), shows in readiness, and heals
by itself once the store is back. This is the topology of ``deploy/compose.yaml`` without Docker
(``docs/deploy.md``).
"""

from __future__ import annotations

import contextlib
import json
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest
from backends import Gate, PostgresServer, S3Server
from grpc_health.v1 import health_pb2, health_pb2_grpc
from servers import agents_json, comat_serve, make_agents, publish_tiny, tiny_artifact

from client.grpc import PlannerGrpcClient
from comat_core.errors import RegistryUnavailable
from comat_core.registry import Registry, open_registry

ADMIN = "admin-" + uuid.uuid4().hex[:8]
FAST = {"beam_width": 2, "horizon": 1}
HEAL_S = 60.0
"""How long a poll loop waits for a replica to heal (it takes one request once the store answers)."""


class Shared:
    """One shared registry: a fresh database and S3 prefix, each behind a :class:`Gate` for the replicas. The test
    itself reaches both directly (``registry``, ``cli``), so it can publish while a replica's way is shut."""

    def __init__(self, pg: PostgresServer, s3: S3Server, tmp: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        self.tmp = tmp
        self.pg, self.s3 = pg, s3
        self.direct_index = pg.create_database()
        self.blobs = f"s3://{s3.bucket}/r-{uuid.uuid4().hex[:12]}"
        self.pg_gate = Gate(("127.0.0.1", pg.port))
        self.s3_gate = Gate(("127.0.0.1", int(s3.endpoint.rsplit(":", 1)[1])))
        self.index = self.direct_index.replace(f":{pg.port}/", f":{self.pg_gate.port}/")
        self.registry: Registry = open_registry(tmp / "publisher", index=self.direct_index, blobs=self.blobs)
        # what the replicas (child processes) get: the S3 endpoint through its gate
        monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{self.s3_gate.port}")
        self.monkeypatch = monkeypatch

    def cli(self, *argv: str) -> None:
        """``comat registry ...`` against the shared registry, by its --index and --blobs flags (direct)."""
        from comat_core import cli

        self.monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", ("comat_core.cli.registry",))
        with self.monkeypatch.context() as env:  # the CLI talks to S3 directly, not through the gate
            env.setenv("AWS_ENDPOINT_URL", self.s3.endpoint)
            assert cli.main(["registry", *argv, "--index", self.direct_index, "--blobs", self.blobs]) == 0

    def replica(self, name: str, *flags: str) -> contextlib.AbstractContextManager[dict[str, Any]]:
        """``comat-serve`` on the shared registry through the gates, with its own home (its own blob cache)."""
        return comat_serve(self.tmp / name / "home", "--index", self.index, "--blobs", self.blobs,
                           "--admin-token", ADMIN, "--registry-timeout-s", "1", *flags)

    def close(self) -> None:
        self.pg_gate.stop()
        self.s3_gate.stop()
        self.registry.index.close()


@pytest.fixture
def shared(postgres_server: PostgresServer, s3_env: S3Server, tmp_path: Path,
           monkeypatch: pytest.MonkeyPatch) -> Iterator[Shared]:
    registry = Shared(postgres_server, s3_env, tmp_path, monkeypatch)
    try:
        yield registry
    finally:
        registry.close()


@contextlib.contextmanager
def both(shared: Shared, *flags: str) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    """Replicas ``a`` and ``b``, started side by side (each start waits for its port file), both stopped on exit."""
    servers = [shared.replica(name, *flags) for name in ("a", "b")]
    with contextlib.ExitStack() as stack:
        with ThreadPoolExecutor(2) as pool:
            starts = [pool.submit(server.__enter__) for server in servers]
        started = []
        for server, start in zip(servers, starts, strict=True):
            if start.exception() is None:
                started.append(start.result())
                stack.push(server)  # stopped on the way out, whatever happens
        for start in starts:
            if (error := start.exception()) is not None:
                raise error
        yield started[0], started[1]


def rest_plan(replica: dict[str, Any], model: str) -> httpx.Response:
    body = {"model": model, "agents": agents_json(make_agents()), "planner": FAST}
    return httpx.post(f"{replica['url']}/v1/plan", json=body, timeout=30)


def grpc_plan(replica: dict[str, Any], model: str) -> dict[str, Any]:
    with PlannerGrpcClient(replica["target"]) as client:
        return client.plan(model, make_agents(), planner=FAST, timeout_s=30)


def grpc_health(replica: dict[str, Any]) -> int:
    with grpc.insecure_channel(replica["target"]) as channel:
        return int(health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=30).status)


def ready(replica: dict[str, Any]) -> httpx.Response:
    return httpx.get(f"{replica['url']}/readyz", timeout=30)


def until(check: Callable[[], bool], what: str, timeout_s: float = HEAL_S) -> None:
    """Poll ``check`` until it holds (a deadline, never a fixed sleep, decides the failure)."""
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s:.0f} s"
        time.sleep(0.1)  # poll interval


def test_a_model_published_once_is_served_by_both_and_an_alias_moved_on_one_is_followed_by_the_other(
    shared: Shared,
) -> None:
    first = tiny_artifact(shared.tmp / "art1", seed=0)
    shared.cli("publish", str(first), "--name", "tiny", "--alias", "default")
    with both(shared, "--default-model", "tiny") as (a, b):
        for replica in (a, b):
            answer = rest_plan(replica, "tiny")
            assert answer.status_code == 200 and answer.json()["model"] == {"name": "tiny", "version": 1}
            assert grpc_plan(replica, "tiny")["model"]["version"] == 1
            found = ready(replica)
            assert found.status_code == 200 and found.json() == {
                "status": "ready", "detail": "tiny:1", "registry": {"index": "reachable", "blobs": "reachable"}}
            assert grpc_health(replica) == health_pb2.HealthCheckResponse.SERVING
        # each replica fetched the weights from S3 into its own cache
        weights = shared.registry.resolve("tiny:1").weights_sha256
        assert all((shared.tmp / name / "home" / "blob-cache" / weights).is_file() for name in ("a", "b"))

        second = tiny_artifact(shared.tmp / "art2", seed=1)
        shared.cli("publish", str(second), "--name", "tiny")  # while both serve: no restart, no reload
        assert [rest_plan(r, "tiny:2").json()["model"]["version"] for r in (a, b)] == [2, 2]
        assert [rest_plan(r, "tiny").json()["model"]["version"] for r in (a, b)] == [1, 1]

        moved = httpx.put(f"{a['url']}/v1/models/tiny/aliases/default", json={"version": 2}, timeout=30,
                          headers={"Authorization": f"Bearer {ADMIN}"})
        assert moved.status_code == 200
        # the bound is the next request: every resolution checks the index's generation, so the first plan b
        # starts after the move returned already plans with the new target, over either transport
        assert rest_plan(b, "tiny").json()["model"]["version"] == 2
        assert grpc_plan(b, "tiny")["model"]["version"] == 2
        assert ready(b).json()["detail"] == "tiny:2"
        shared.registry.set_alias("tiny", "default", 1)  # and back, from outside both replicas
        assert [rest_plan(r, "tiny@default").json()["model"]["version"] for r in (b, a)] == [1, 1]


def _plan_ok(replica: dict[str, Any], model: str, seen: list[int]) -> bool:
    """One REST plan: True when it succeeded; anything but 200 or 503 fails the test."""
    answer = rest_plan(replica, model)
    seen.append(answer.status_code)
    assert answer.status_code in (200, 503), answer.text
    return answer.status_code == 200


def test_a_registry_outage_answers_503_and_unavailable_and_heals_by_itself(shared: Shared) -> None:
    publish_tiny(shared.registry, shared.tmp, seed=0)
    with shared.replica("a", "--default-model", "tiny") as a:
        assert rest_plan(a, "tiny").status_code == 200  # tiny:1 is loaded now

        # the index goes away: every plan needs it (the reference is resolved there), so every plan is refused
        shared.pg_gate.shut()
        refused = rest_plan(a, "tiny")
        assert refused.status_code == 503, refused.text
        error = refused.json()["error"]
        assert error["code"] == "registry_unavailable" and "cannot be reached" in error["message"]
        assert shared.pg.password not in refused.text and ":***@" in error["message"]
        with pytest.raises(RegistryUnavailable):
            grpc_plan(a, "tiny")
        down = ready(a)
        assert down.status_code == 503 and down.json()["status"] == "unavailable"
        assert down.json()["registry"]["index"].startswith("unreachable: ") and shared.pg.password not in down.text
        assert grpc_health(a) == health_pb2.HealthCheckResponse.NOT_SERVING
        shared.pg_gate.open()
        seen: list[int] = []
        until(lambda: _plan_ok(a, "tiny", seen), "plans after the index came back")
        assert ready(a).json()["status"] == "ready" and grpc_health(a) == health_pb2.HealthCheckResponse.SERVING

        # the blob store goes away: versions in memory still plan, a version not loaded yet is refused
        publish_tiny(shared.registry, shared.tmp, seed=1, aliases=())
        shared.s3_gate.shut()
        refused = rest_plan(a, "tiny:2")
        assert refused.status_code == 503 and refused.json()["error"]["code"] == "registry_unavailable", refused.text
        assert "blob store" in refused.json()["error"]["message"]
        assert shared.s3.secret_key not in refused.text
        with pytest.raises(RegistryUnavailable):
            grpc_plan(a, "tiny:2")
        assert rest_plan(a, "tiny:1").status_code == 200 and grpc_plan(a, "tiny:1")["model"]["version"] == 1
        degraded = ready(a)
        assert degraded.status_code == 200, degraded.text
        assert degraded.json()["status"] == "degraded" and degraded.json()["registry"]["index"] == "reachable"
        assert degraded.json()["registry"]["blobs"].startswith("unreachable: ")
        assert grpc_health(a) == health_pb2.HealthCheckResponse.SERVING
        shared.s3_gate.open()
        until(lambda: _plan_ok(a, "tiny:2", seen), "plans after the blob store came back")
        assert ready(a).json()["status"] == "ready"


@pytest.fixture(scope="module")
def halfcheetah_artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from test_evaluate import train_tiny_halfcheetah

    return train_tiny_halfcheetah(tmp_path_factory.mktemp("tiny-halfcheetah"))


def _served(replica: dict[str, Any], route: str) -> float:
    """How many ``route`` calls the replica answered OK over gRPC (its Prometheus metrics)."""
    text = httpx.get(f"{replica['url']}/metrics", timeout=30).text
    needle = f'comat_request_duration_seconds_count{{code="OK",route="{route}",transport="grpc"}} '
    line = next((ln for ln in text.splitlines() if ln.startswith(needle)), None)
    return 0.0 if line is None else float(line.split()[-1])


@pytest.mark.mujoco
@pytest.mark.slow
def test_a_decentral_episode_alternating_over_both_replicas_plays_the_local_plan(
    shared: Shared, halfcheetah_artifact: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    """``comat-eval --transport decentral --target A,B``: every agent a process of its own, its calls going
    round-robin over the two replicas; the returns are exactly those of ``comat-eval --local`` on the same
    registry."""
    from comat_eval.evaluate import main

    shared.cli("publish", str(halfcheetah_artifact), "--name", "tiny-hc", "--alias", "default")
    capsys.readouterr()
    common = ["--model", "tiny-hc", "--env", "2-halfcheetah", "--seeds", "0", "--max-steps", "4",
              "--beam-width", "4", "--horizon", "1", "--precision", "fp32", "--no-progress"]
    with shared.monkeypatch.context() as env:
        env.setenv("AWS_ENDPOINT_URL", shared.s3.endpoint)
        assert main(["--local", *common, "--index", shared.direct_index, "--blobs", shared.blobs]) == 0
    local = json.loads(capsys.readouterr().out)
    with both(shared, "--default-model", "tiny-hc", "--no-batching") as (a, b):
        assert main(["--transport", "decentral", "--target", f"{a['target']},{b['target']}", *common]) == 0
        apart = json.loads(capsys.readouterr().out)
        calls = [_served(r, "PlanAgent") for r in (a, b)]
    assert (local["transport"], apart["transport"]) == ("local", "decentral")
    assert local["model"] == apart["model"] == {"name": "tiny-hc", "version": 1}
    assert [e["return"] for e in apart["episodes"]] == [e["return"] for e in local["episodes"]]
    assert [e["length"] for e in apart["episodes"]] == [4]
    assert all(n > 0 for n in calls) and sum(calls) >= 2 * 4, calls  # both replicas planned agents' steps
