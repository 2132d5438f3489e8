"""End to end: train a tiny model on real data, publish it, serve it with ``comat-serve``, evaluate over the wire.

The server is a real ``comat-serve`` process on free ports; ``comat-eval`` plays short 2-halfcheetah episodes
over REST, over gRPC with one stream per agent (each in its own thread) and over gRPC unary, and the seeded
protocol makes every transport, and the in-process planner, give the same returns for the same seeds.

The server runs with ``--no-batching``. The planner keeps its products at least 16 rows tall so their rounding
does not depend on what shares a planner call, but this test's beam of 4 searches fewer rows than that, and
CPU kernels elsewhere may round differently. With one request per planner call every transport performs the
same arithmetic, so equal seeds give equal returns on any machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from servers import comat_serve
from test_evaluate import EPISODE_FIELDS, RESULT_FIELDS, train_tiny_halfcheetah

from comat_core.registry import open_registry
from comat_eval.evaluate import main as eval_main

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
EVAL_ARGS = ["--model", "tiny-hc", "--seeds", "5", "6", "--max-steps", "5", "--beam-width", "4", "--horizon", "1",
             "--no-progress"]


def train_tiny_smax(out: Path) -> Path:
    """A tiny COMAT on four real 5m_vs_6m battles of SMAX's scripted heuristic, which attacks from the first
    steps on: a model that copies it for a few dozen steps already takes enemy health."""
    import numpy as np

    from comat_core.config import ModelConfig, TrainConfig
    from comat_core.data.build import assemble, run_episode, smax_actor
    from comat_core.envs import make_env
    from comat_core.training.train import train

    with make_env("5m_vs_6m") as env:
        battles = [run_episode(env, smax_actor(0.0), i, np.random.default_rng(i)) for i in range(4)]
        dataset = assemble(env.spec, "good", battles, 0, {"smax-heuristic": 4}, 0.0)
    model_cfg = ModelConfig.for_env(dataset.env_spec(), n_embd=16, n_layer=1, n_head=2, n_bins=11,
                                    context_len=2, horizon=1, dropout=0.0)
    train_cfg = TrainConfig(batch_size=16, max_steps=60, eval_every=60, checkpoint_every=60, eval_batches=1,
                            learning_rate=3e-3, precision="fp32")
    return train(dataset, model_cfg, train_cfg, out, progress=False, resume=False).artifact_dir


def _script(name: str, module: str) -> list[str]:
    script = Path(sys.executable).with_name(name)
    return [str(script)] if script.exists() else [sys.executable, "-m", module]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``comat-serve`` on free ports over a registry holding the tiny trained model as tiny-hc@default."""
    root = tmp_path_factory.mktemp("e2e")
    home = root / "home"
    registry = open_registry(home)
    registry.publish(train_tiny_halfcheetah(root / "run"), "tiny-hc", aliases=("default",))
    registry.publish(train_tiny_smax(root / "run-smax"), "tiny-smax")
    with comat_serve(home, "--default-model", "tiny-hc", "--no-batching") as served:
        yield {"home": home, "port_file": served["port_file"],
               "ports": {k: served[k] for k in ("http_port", "grpc_port")}}
    assert served["proc"].returncode == 0


def evaluate_over(transport: str, server: dict[str, Any], out: Path) -> dict[str, Any]:
    code = eval_main(["--transport", transport, "--port-file", str(server["port_file"]), *EVAL_ARGS,
                      "--out", str(out)])
    assert code == 0
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def returns(result: dict[str, Any]) -> list[float]:
    return [e["return"] for e in result["episodes"]]


def test_rest_and_grpc_streams_play_complete_episodes_with_equal_returns(
    server: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    results = {t: evaluate_over(t, server, tmp_path / f"{t}.json") for t in ("rest", "grpc", "grpc-unary")}
    for transport, result in results.items():
        assert set(result) >= RESULT_FIELDS
        assert (result["transport"], result["model"]) == (transport, {"name": "tiny-hc", "version": 1})
        assert [set(e) for e in result["episodes"]] == [EPISODE_FIELDS] * 2
        assert [(e["seed"], e["length"]) for e in result["episodes"]] == [(5, 5), (6, 5)]
        assert result["latency_ms"]["n"] == 2 * 5 * 2 and result["latency_ms"]["p50"] > 0
    assert returns(results["rest"]) == returns(results["grpc"]) == returns(results["grpc-unary"])

    again = evaluate_over("grpc", server, tmp_path / "again.json")  # the same seeds twice: the same returns
    assert returns(again) == returns(results["grpc"])

    monkeypatch.setenv("COMAT_HOME", str(server["home"]))  # in-process, on the server's registry
    local = evaluate_over("local", server, tmp_path / "local.json")
    assert returns(local) == returns(results["rest"])


@pytest.mark.smax
def test_a_smax_battle_over_rest_and_grpc_streams_keeps_to_the_legal_actions(
    server: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SMAXEnv refuses an illegal action, so a battle that plays to its end got only legal ones, over every
    transport, and the same seeds give the same returns as in-process."""
    # cdf 0.4 draws from the likely actions that hold 60% of the mass (the sampling of cdf 0.6 before it took the
    # Trajectory Transformer's meaning): with the narrower default, this 60-step model's 40 steps took no health
    args = ["--model", "tiny-smax", "--env", "5m_vs_6m", "--seeds", "5", "6", "--max-steps", "40",
            "--beam-width", "4", "--horizon", "1", "--cdf-act", "0.4", "--no-progress"]
    results = {}
    for transport in ("rest", "grpc", "local"):
        if transport == "local":
            monkeypatch.setenv("COMAT_HOME", str(server["home"]))
        out = tmp_path / f"{transport}.json"
        assert eval_main(["--transport", transport, "--port-file", str(server["port_file"]), *args,
                          "--out", str(out)]) == 0
        results[transport] = json.loads(out.read_text())
    for result in results.values():
        assert result["env"] == "5m_vs_6m" and result["n_episodes"] == 2
        for e in result["episodes"]:
            assert 1 <= e["length"] <= 40 and (e["win"] is None) == e["capped"], e
            # on SMAC's scale where the battle ended (5m_vs_6m's enemies are marines)
            assert (e["smac_return"] is None) == e["capped"] and 0 <= (e["smac_return"] or 0) <= 20, e
    assert returns(results["rest"]) == returns(results["grpc"]) == returns(results["local"])
    assert max(returns(results["rest"])) > 0  # the battles were fought: enemy health was taken


def test_the_comat_eval_command_over_grpc_streams(server: dict[str, Any], tmp_path: Path) -> None:
    """The installed entry point, as ``make demo`` runs it: one gRPC stream per agent, JSON on stdout."""
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
    cmd = [*_script("comat-eval", "comat_eval.evaluate"), "--transport", "grpc", "--port-file",
           str(server["port_file"]), *EVAL_ARGS, "--plot", str(tmp_path / "returns.png")]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["transport"] == "grpc" and result["n_episodes"] == 2
    assert "tiny-hc:1 via grpc: return" in proc.stderr
    assert (tmp_path / "returns.png").read_bytes()[:4] == b"\x89PNG"


def test_an_unknown_model_on_the_server_is_a_clear_error(server: dict[str, Any],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    for transport in ("rest", "grpc"):
        code = eval_main(["--transport", transport, "--port-file", str(server["port_file"]), "--model", "nope",
                          "--episodes", "1", "--no-progress"])
        assert code == 2
        assert "nope" in capsys.readouterr().err
