"""The clients a robot or a game bot runs load neither torch nor MuJoCo, and their own small install works."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import venv
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from servers import comat_serve, publish_tiny

from comat_core.registry import open_registry

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "mujoco", "gymnasium", "comat_core", "comat_eval", "service", "fastapi", "pydantic")
LIGHT = ("client", "comat_wire")
"""The packages a robot runs: every module in them imports with the client-only install."""
IMPORT_LIGHT = textwrap.dedent('''
    import importlib, pkgutil
    light = []
    for package in %r:
        root = importlib.import_module(package)
        light += [package, *(m.name for m in pkgutil.walk_packages(root.__path__, package + "."))]
    for name in light:
        importlib.import_module(name)
''') % (LIGHT,)


def test_every_light_module_imports_neither_torch_nor_mujoco_nor_the_server() -> None:
    code = IMPORT_LIGHT + f"import json, sys\nprint(json.dumps([light, [m for m in {HEAVY!r} if m in sys.modules]]))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    light, heavy = json.loads(out.stdout.strip().splitlines()[-1])
    assert {"client.agent", "client.grpc", "client.http", "comat_wire.models", "comat_wire.grpc.messages"} <= set(light)
    assert heavy == [], out.stdout + out.stderr


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``comat-serve`` (this environment) on free ports over a registry holding the tiny model."""
    root = tmp_path_factory.mktemp("client-install")
    publish_tiny(open_registry(root / "home"), root)
    with comat_serve(root / "home", "--default-model", "tiny", "--no-batching") as ports:
        yield ports


CLIENT_SCRIPT = IMPORT_LIGHT + textwrap.dedent('''
    import json, sys
    import numpy as np
    from client.grpc import PlannerGrpcClient
    from client.http import PlannerHttpClient
    from comat_wire.agents import AgentState
    from comat_wire.errors import InvalidRequest
    from comat_wire.models import ModelShape, resolve_remote

    http_port, grpc_port = int(sys.argv[1]), int(sys.argv[2])
    rng = np.random.default_rng(0)
    agents = [AgentState(rng.normal(size=3), rng.normal(size=(1, 3)), rng.uniform(-1, 1, (1, 2)),
                         rng.normal(size=1)) for _ in range(2)]
    planner = {"beam_width": 4, "horizon": 1, "seed": 3, "precision": "fp32"}
    with PlannerHttpClient(f"http://127.0.0.1:{http_port}") as http:
        pinned = f"tiny:{resolve_remote(http.model('tiny'), 'tiny')}"
        rest = http.plan(pinned, agents, planner=planner)
        try:
            http.plan("tiny", agents[:1], planner=planner)
            refused = None
        except InvalidRequest as exc:
            refused = exc.field
    grpc_client = PlannerGrpcClient(f"127.0.0.1:{grpc_port}")
    shape = ModelShape.from_dict(grpc_client.model("tiny")["versions"][0]["shape"])
    unary = grpc_client.plan("tiny", agents, planner=planner)
    grpc_client.close()
    try:
        import torch  # noqa: F401
        has_torch = True
    except ModuleNotFoundError:
        has_torch = False
    print(json.dumps({"rest": [a["action"] for a in rest["agents"]], "grpc": [a["action"] for a in unary["agents"]],
                      "refused": refused, "has_torch": has_torch, "light": light, "pinned": pinned,
                      "shape": [shape.n_agents, shape.obs_dim, shape.act_dim]}))
''')


@pytest.mark.slow
def test_the_client_only_install_plans_over_rest_and_grpc(server: dict[str, Any], tmp_path: Path) -> None:
    """A fresh virtual environment with only client/requirements.txt imports every light module and plans against
    a real comat-serve."""
    env_dir = tmp_path / "client-env"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", "-r",
                    str(REPO / "client" / "requirements.txt")], check=True, timeout=600)
    script = tmp_path / "plan.py"
    script.write_text(CLIENT_SCRIPT)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONPATH"] = str(REPO)  # the code only: what `pip install --no-deps .` adds
    out = subprocess.run([str(python), str(script), str(server["http_port"]), str(server["grpc_port"])],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["has_torch"] is False  # so every light module imported without it
    assert "client.agent" in got["light"] and "comat_wire.models" in got["light"]
    assert got["pinned"] == "tiny:1" and got["shape"] == [2, 3, 2]
    assert got["rest"] == got["grpc"] and len(got["rest"]) == 2 and len(got["rest"][0]) == 2
    assert got["refused"] == "agents"
