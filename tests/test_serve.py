"""``comat-serve`` as a real process: first start publishes the bundled model, plans over REST, stops on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from client.http import PlannerHttpClient
from comat_core.episode import AgentState

REPO = Path(__file__).resolve().parents[1]


def serve_command() -> list[str]:
    script = Path(sys.executable).with_name("comat-serve")
    return [str(script)] if script.exists() else [sys.executable, "-m", "service.main"]


def start(home: Path, port_file: Path, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "COMAT_HOME": str(home)}
    args = ["--http-port", "0", "--grpc-port", "0", "--threads", "1", "--port-file", str(port_file), *extra]
    return subprocess.Popen(
        [*serve_command(), *args], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def wait_ready(proc: subprocess.Popen[str], port_file: Path, timeout: float = 60.0) -> dict[str, int]:
    until = time.monotonic() + timeout
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > until:
            proc.kill()
            out = proc.communicate()[0]
            raise AssertionError(f"comat-serve did not get ready (exit {proc.returncode}):\n{out}")
        time.sleep(0.05)
    info: dict[str, int] = json.loads(port_file.read_text())
    return info


def stop(proc: subprocess.Popen[str]) -> tuple[int, str]:
    """SIGTERM, and the exit status and output once it has exited."""
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=60)[0]  # only so that a server that never stops fails the test
    return proc.returncode, out


def events(out: str) -> list[dict[str, object]]:
    """The JSON log lines of a run."""
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def test_first_start_serves_the_bundled_model_and_stops_on_sigterm(tmp_path: Path) -> None:
    home, port_file = tmp_path / "home", tmp_path / "ports.json"
    proc = start(home, port_file)
    try:
        info = wait_ready(proc, port_file)
        assert info["event"] == "ready" and info["http_port"] > 0 and info["grpc_port"] > 0
        with PlannerHttpClient(f"http://127.0.0.1:{info['http_port']}") as client:
            assert client.ready()
            (model,) = client.models()
            assert (model["name"], model["aliases"]) == ("halfcheetah-medium", {"default": 1})
            spec = client.version("halfcheetah-medium", 1)["env_spec"]
            assert (spec["name"], spec["n_agents"]) == ("2-halfcheetah", 2)
            agents = [AgentState.start(np.zeros(spec["obs_dim"]), act_dim=spec["act_dim"]) for _ in range(2)]
            plan = client.plan("halfcheetah-medium@default", agents, {"beam_width": 4, "horizon": 1, "seed": 0})
        assert plan["model"] == {"name": "halfcheetah-medium", "version": 1}
        assert [len(a["action"]) for a in plan["agents"]] == [spec["act_dim"]] * 2
        assert all(
            spec["action_low"] - 1e-6 <= x <= spec["action_high"] + 1e-6 for a in plan["agents"] for x in a["action"]
        )
    finally:
        code, out = stop(proc)
    assert code == 0, out
    logged = [e for e in events(out) if e["logger"] == "comat.serve"]
    names = [e["event"] for e in logged]
    assert "published the bundled model" in names
    assert names[-3:] == ["ready", "stopping", "stopped"]  # nothing between: both servers stopped without an error
    assert logged[-2]["reason"] == "signal"  # by SIGTERM, not because a server ended by itself

    port_file.unlink()
    proc = start(home, port_file, "--grpc-port", "-1")  # a second start keeps the registry as it is
    try:
        info = wait_ready(proc, port_file)
        assert info["grpc_port"] is None
        with PlannerHttpClient(f"http://127.0.0.1:{info['http_port']}") as client:
            assert [m["n_versions"] for m in client.models()] == [1]
    finally:
        code, out = stop(proc)
    assert code == 0, out
    assert "published the bundled model" not in out


@pytest.mark.parametrize("flags", [["--http-port", "70000"], ["--log-level", "loud"], ["--max-batch", "0"]])
def test_bad_flags_are_refused(flags: list[str]) -> None:
    out = subprocess.run([*serve_command(), *flags], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert "comat-serve: error" in out.stderr
