"""A model that answers NaN or infinity never reaches a caller: the planning service withholds the answer.

Publishing and loading refuse weights that are not finite, but finite weights can still overflow on the way to
an action (here: the bundled model with one MLP weight scaled by 1e36, every value finite), and weights can go
bad after loading (here: a registry whose loader fills one tensor with NaN). Either way every answer is checked
in the planning service, the one core under both transports: the request fails with NonFinitePlan naming the
model version, REST answers 500 ``non_finite_plan``, gRPC INTERNAL, both clients raise NonFinitePlan, and
``comat_non_finite_plans_total{model}`` counts it. A healthy model in the same service keeps answering.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from servers import comat_serve, make_agents, publish_tiny

from client.grpc import PlannerGrpcClient
from client.http import PlannerHttpClient
from comat_core.artifact import load_model_from_bytes
from comat_core.bundled import bundled_model_dir
from comat_core.episode import AgentState
from comat_core.planning.planner import AgentPlan
from comat_core.planning.service import BatchReport, PlanningService, ServiceConfig
from comat_core.planning.worker import non_finite
from comat_core.registry import Registry, open_registry
from comat_core.registry.local_blobs import LocalBlobStore
from comat_core.registry.sqlite_index import SQLiteIndex
from comat_wire.agents import Message
from comat_wire.errors import NonFinitePlan
from comat_wire.rest import plan_body
from service.metrics import Metrics

OVERFLOWING = "blocks.0.mlp.fc.weight"
PLANS = [{"mode": "greedy"}, {"beam_width": 8, "horizon": 1, "seed": 3}]


def bundled_agents(seed: int = 0) -> list[AgentState]:
    """A mid-episode step of the bundled 2-halfcheetah model: both agents with a full history."""
    rng = np.random.default_rng(seed)
    return [AgentState(rng.normal(0, 0.1, 12), rng.normal(0, 0.1, (3, 12)), rng.uniform(-1, 1, (3, 3)),
                       rng.uniform(0, 2, 3)) for _ in range(2)]


def overflowing_artifact(path: Path) -> Path:
    """The bundled artifact with one MLP weight scaled by 1e36: every weight finite (publishing and loading take
    it), yet the activations overflow to infinity and the plans to NaN."""
    with bundled_model_dir() as src:
        assert src is not None, "the bundled model is not installed"
        shutil.copytree(src, path)
    state = load_file(path / "model.safetensors")
    state[OVERFLOWING] = state[OVERFLOWING] * 1e36
    assert all(bool(torch.isfinite(t).all()) for t in state.values())
    save_file(state, path / "model.safetensors")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["weights_sha256"] = hashlib.sha256((path / "model.safetensors").read_bytes()).hexdigest()
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path


def nan_registry(home: Path, spoiled: set[str]) -> Registry:
    """A registry whose models with weights in ``spoiled`` (their sha256) load with one tensor (the decoder's
    head) filled with NaN, as weights that went bad in memory: the loader is the registry's own, plus the fill."""
    def load(manifest: dict[str, Any], weights: bytes, device: str) -> Any:
        loaded = load_model_from_bytes(manifest, weights, device)
        if manifest["weights_sha256"] in spoiled:
            with torch.no_grad():
                loaded.model.head_w.fill_(float("nan"))
        return loaded

    root = home / "registry"
    return Registry(SQLiteIndex(root / "index.sqlite"), LocalBlobStore(root / "blobs"), loader=load)


def test_an_answer_with_nan_or_infinity_is_found() -> None:
    ok = AgentPlan(0, np.array([0.1, -0.2], np.float32), 1.5)
    assert non_finite("m:1", [ok], None) is None
    assert non_finite("m:1", [AgentPlan(0, 3, 1.5)], None) is None  # a discrete action is an index
    assert "m:1" in str(non_finite("m:1", [ok, AgentPlan(1, np.array([np.nan, 0.0]), 1.0)], None))
    assert "predicted return" in str(non_finite("m:1", [AgentPlan(1, np.zeros(2), float("inf"))], None))
    bad = Message(1, 0, np.full((3, 4), np.inf, np.float32), np.ones(3, bool))
    assert "message from agent 1 to agent 0" in str(non_finite("m:1", [ok], [bad]))


@pytest.mark.parametrize("planner", PLANS, ids=["greedy", "beam"])
def test_nan_weights_fail_the_request_naming_the_model_and_are_counted(tmp_path: Path, planner: dict[str, Any]
                                                                       ) -> None:
    spoiled: set[str] = set()
    registry = nan_registry(tmp_path / "home", spoiled)
    with bundled_model_dir() as src:
        spoiled.add(registry.publish(src, "cheetah").weights_sha256)
    publish_tiny(registry, tmp_path)
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc:
        metrics = Metrics(svc)
        reports: list[BatchReport] = []
        svc.observers.append(reports.append)
        with pytest.raises(NonFinitePlan, match=r"cheetah:1: the model answered a non-finite"):
            svc.plan("cheetah", bundled_agents(), planner)
        assert [r.non_finite for r in reports] == [1]
        assert 'comat_non_finite_plans_total{model="cheetah:1"} 1.0' in metrics.render()[0].decode()
        # the other model of the same service is untouched, and its answers finite
        assert all(np.isfinite(a.action).all() for a in svc.plan("tiny", make_agents(), {"beam_width": 4}).agents)


def test_finite_weights_that_overflow_are_a_500_and_internal_on_a_real_server(tmp_path: Path) -> None:
    registry = open_registry(tmp_path / "home")
    version = registry.publish(overflowing_artifact(tmp_path / "overflowing"), "overflowing")
    with bundled_model_dir() as src:
        registry.publish(src, "cheetah")
    with comat_serve(tmp_path / "home", "--default-model", "overflowing") as ports:
        for planner in PLANS:
            response = httpx.post(f"{ports['url']}/v1/plan", json=plan_body(version.ref, bundled_agents(), planner),
                                  timeout=60)
            assert response.status_code == 500, response.text
            error = response.json()["error"]
            assert error["code"] == "non_finite_plan" and error["message"].startswith("overflowing:1: ")
        with PlannerHttpClient(ports["url"], timeout=60) as http, pytest.raises(NonFinitePlan, match="overflowing:1"):
            http.plan("overflowing", bundled_agents())
        with PlannerGrpcClient(ports["target"]) as client:
            with pytest.raises(NonFinitePlan, match="overflowing:1"):
                client.plan("overflowing", bundled_agents(), planner={"mode": "greedy"})
            assert np.isfinite(client.plan("cheetah", bundled_agents())["agents"][0]["action"]).all()
        text = httpx.get(f"{ports['url']}/metrics").text
    assert 'comat_non_finite_plans_total{model="overflowing:1"} 4.0' in text
    assert 'comat_errors_total{code="non_finite_plan",transport="rest"} 3.0' in text
    assert 'comat_errors_total{code="INTERNAL",transport="grpc"} 1.0' in text
