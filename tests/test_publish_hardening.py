"""Artifacts a hostile user publishes, and bodies a hostile client writes: each is refused, naming what is wrong.

Real things throughout: copies of the bundled artifact, a registry on disk, the ``comat`` entry point and the
REST app on a real uvicorn server.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import safetensors.torch
import torch
from servers import publish_tiny, rest_server

from comat_core.artifact import check_artifact, load_artifact
from comat_core.bundled import bundled_model_dir
from comat_core.cli import main
from comat_core.config import ModelConfig
from comat_core.errors import ArtifactError
from comat_core.manifest import MANIFEST_FILE, WEIGHTS_FILE, parse_manifest, read_manifest
from comat_core.model import COMAT
from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.registry import NewVersion, Registry, open_registry
from service.rest.deps import AppOptions

TENSOR = "aggregator.kv_ctx.bias"
ADMIN = "publish-hardening-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}


@pytest.fixture
def art(tmp_path: Path) -> Path:
    """A copy of the bundled artifact (halfcheetah-medium) to spoil."""
    with bundled_model_dir() as path:
        assert path is not None, "the bundled artifact is not shipped"
        return Path(shutil.copytree(path, tmp_path / "art"))


def rehash(art: Path) -> None:
    """Make the manifest's ``weights_sha256`` match the weights again, as a hostile user would."""
    manifest = json.loads((art / MANIFEST_FILE).read_text())
    manifest["weights_sha256"] = hashlib.sha256((art / WEIGHTS_FILE).read_bytes()).hexdigest()
    (art / MANIFEST_FILE).write_text(json.dumps(manifest))


def fill(art: Path, tensor: str, value: float) -> None:
    """Fill one tensor of the weights with ``value`` and fix the manifest's hash."""
    state = safetensors.torch.load_file(art / WEIGHTS_FILE)
    state[tensor].fill_(value)
    safetensors.torch.save_file(state, art / WEIGHTS_FILE)
    rehash(art)


def edit(art: Path, change: Callable[[dict[str, Any]], None]) -> None:
    """Change the manifest in place; Python's json writes NaN and Infinity as bare literals."""
    manifest = json.loads((art / MANIFEST_FILE).read_text())
    change(manifest)
    (art / MANIFEST_FILE).write_text(json.dumps(manifest))


def publish(capsys: pytest.CaptureFixture[str], art: Path, home: Path) -> tuple[int, str]:
    """``comat registry publish ART --name x``: the exit code and stderr."""
    code = main(["registry", "publish", str(art), "--name", "x", "--home", str(home)])
    return code, capsys.readouterr().err


def refused(capsys: pytest.CaptureFixture[str], art: Path, home: Path, *needles: str) -> str:
    code, err = publish(capsys, art, home)
    assert code == 2, err
    assert err.startswith("comat: error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    assert open_registry(home).list_models() == []
    return err


# -- non-finite weights --


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")], ids=["nan", "inf", "-inf"])
def test_publish_refuses_non_finite_weights_naming_the_tensor(
    capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path, value: float
) -> None:
    fill(art, TENSOR, value)
    refused(capsys, art, tmp_path / "home", TENSOR, "not finite")
    with pytest.raises(ArtifactError, match=TENSOR):
        check_artifact(read_manifest(art), art / WEIGHTS_FILE)


def test_loading_refuses_non_finite_weights(art: Path, tmp_path: Path) -> None:
    """Also what a registry written before publish checked the weights holds: load and verify refuse it."""
    fill(art, TENSOR, float("nan"))
    with pytest.raises(ArtifactError, match=TENSOR):
        load_artifact(art)
    registry = open_registry(tmp_path / "home")
    weights_sha, weights_size = registry.blobs.put_file(art / WEIGHTS_FILE)
    manifest_sha = registry.blobs.put_bytes((art / MANIFEST_FILE).read_bytes())
    new = NewVersion(name="old", weights_sha256=weights_sha, manifest_sha256=manifest_sha, weights_size=weights_size,
                     created_at=time.time(), aliases=(), tags={}, metrics={})
    registry.index.record_version(new, lambda: True)
    with pytest.raises(ArtifactError, match=TENSOR):
        registry.load("old")
    assert any(TENSOR in problem for problem in registry.verify())


def test_the_bundled_artifact_still_publishes_and_loads(
    capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path
) -> None:
    code, err = publish(capsys, art, tmp_path / "home")
    assert code == 0, err
    assert open_registry(tmp_path / "home").load("x").config.n_embd == 64


# -- non-finite manifest values --


def _edges_nan(m: dict[str, Any]) -> None:
    m["tokenizer"]["edges"][1][4][7] = float("nan")


@pytest.mark.parametrize(("change", "field"), [
    (_edges_nan, "tokenizer.edges[1][4][7]"),
    (lambda m: m["env_spec"].update(action_high=float("inf")), "env_spec.action_high"),
    (lambda m: m["env_spec"].update(action_low=float("-inf")), "env_spec.action_low"),
    (lambda m: m["model_config"].update(dropout=float("nan")), "model_config.dropout"),
    (lambda m: m["train_config"].update(learning_rate=float("inf")), "train_config.learning_rate"),
    (lambda m: m["train_config"]["betas"].__setitem__(1, float("nan")), "train_config.betas[1]"),
    (lambda m: m["dataset"].update(extra=float("nan")), "dataset.extra"),
], ids=["edges", "action_high", "action_low", "dropout", "learning_rate", "betas", "dataset"])
def test_publish_refuses_non_finite_manifest_values_naming_the_field(
    capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path, change: Callable[[dict[str, Any]], None],
    field: str,
) -> None:
    edit(art, change)
    refused(capsys, art, tmp_path / "home", f"{field}: must be finite")


def test_json_overflow_to_infinity_is_refused(capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path) -> None:
    """1e400 is a valid JSON number that Python reads as infinity."""
    text = (art / MANIFEST_FILE).read_text().replace('"action_high": 1.0', '"action_high": 1e400')
    assert "1e400" in text
    (art / MANIFEST_FILE).write_text(text)
    refused(capsys, art, tmp_path / "home", "env_spec.action_high: must be finite")


def test_loading_refuses_non_finite_model_values(art: Path) -> None:
    edit(art, _edges_nan)
    with pytest.raises(ArtifactError, match=r"tokenizer\.edges\[1\]\[4\]\[7\]: must be finite"):
        load_artifact(art)


# -- huge and deeply nested manifests --


@pytest.mark.parametrize("n_embd", [40_000, 1_000_000_000, 2**62])
def test_a_huge_model_config_is_refused_before_anything_is_built(
    capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path, n_embd: int
) -> None:
    edit(art, lambda m: m["model_config"].update(n_embd=n_embd))
    refused(capsys, art, tmp_path / "home", "parameters, at most")


@pytest.mark.parametrize(("n_agents", "neighbours"), [(10**12, [[1], [0]]), (5000, [])], ids=["1e12", "5000"])
def test_a_huge_agent_count_is_refused_before_any_config_is_built(
    capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path, n_agents: int, neighbours: list[list[int]]
) -> None:
    """Without neighbours a config builds the default adjacency, one entry per agent: the count is bounded first."""
    def huge(m: dict[str, Any]) -> None:
        for section in ("model_config", "env_spec"):
            m[section].update(n_agents=n_agents, neighbours=neighbours)

    edit(art, huge)
    refused(capsys, art, tmp_path / "home", "model_config.n_agents: at most 1024")


@pytest.mark.parametrize("config", [
    dict(n_agents=2, obs_dim=12, act_dim=3, n_embd=64, n_head=4, n_layer=2, context_len=3, horizon=2),
    dict(n_agents=3, obs_dim=4, act_dim=2, n_embd=16, n_head=2, n_layer=1, context="mlp"),
    dict(n_agents=3, obs_dim=4, act_dim=2, n_embd=16, n_head=2, n_layer=3, context="none", context_len=0),
    dict(n_agents=4, obs_dim=5, act_dim=1, n_actions=150, n_bins=20, n_embd=8, n_head=1, n_layer=1),
    dict(n_agents=1, obs_dim=2, act_dim=1, n_embd=8, n_head=2, n_layer=1),
    dict(n_agents=1, obs_dim=2, act_dim=1, n_embd=8, n_head=2, n_layer=1, context="mlp"),
    dict(n_agents=4, obs_dim=2, act_dim=1, n_embd=8, n_head=2, n_layer=1, context="mlp",
         neighbours=[[1, 2, 3], [0], [0], [0]]),
], ids=["bundled", "mlp", "mat", "discrete", "one-agent", "one-agent-mlp", "star-mlp"])
def test_the_parameter_count_is_the_models(config: dict[str, Any]) -> None:
    from comat_core.manifest import parameter_count

    cfg = ModelConfig.from_dict(config)
    with torch.device("meta"):
        expected = sum(t.numel() for t in COMAT(cfg).state_dict().values())
    assert parameter_count(cfg) == expected


@pytest.mark.parametrize("text", [
    "[" * 100_000 + "]" * 100_000,
    '{"a":' * 100_000 + "1" + "}" * 100_000,
], ids=["lists", "objects"])
def test_a_deeply_nested_manifest_is_refused(
    capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path, text: str
) -> None:
    (art / MANIFEST_FILE).write_text(text)
    refused(capsys, art, tmp_path / "home", "nested")
    with pytest.raises(ArtifactError, match="nested"):  # the registry's blobs are parsed the same way
        parse_manifest(text.encode(), "x:1")


def test_nesting_that_json_reads_is_bounded_too(capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path) -> None:
    """Nesting below the interpreter's recursion limit parses, and is refused before anything walks it."""
    deep: Any = 0
    for _ in range(500):
        deep = [deep]
    edit(art, lambda m: m["dataset"].update(deep=deep))
    refused(capsys, art, tmp_path / "home", "dataset.deep", "nested deeper than")


def test_a_number_too_long_to_read_is_refused(capsys: pytest.CaptureFixture[str], art: Path, tmp_path: Path) -> None:
    text = (art / MANIFEST_FILE).read_text().replace('"n_embd": 64', '"n_embd": ' + "6" * 5000)
    assert "6" * 5000 in text
    (art / MANIFEST_FILE).write_text(text)
    refused(capsys, art, tmp_path / "home", "not valid JSON")


# -- strict REST write bodies --


@pytest.fixture
def registry(tmp_path: Path) -> Registry:
    reg = open_registry(tmp_path / "home")
    publish_tiny(reg, tmp_path)
    publish_tiny(reg, tmp_path, seed=1, aliases=())
    return reg


@pytest.fixture
def http(registry: Registry) -> Iterator[httpx.Client]:
    service = PlanningService(registry, ServiceConfig(max_wait_ms=10.0, max_agents=8))
    try:
        with (rest_server(service, AppOptions(default_model="tiny", admin_token=ADMIN)) as server,
              httpx.Client(base_url=server.url, timeout=10.0) as client):
            yield client
    finally:
        service.close()


@pytest.mark.parametrize("version", ["2", 2.0, True, "two", None], ids=["string", "float", "bool", "word", "null"])
def test_alias_bodies_are_strictly_typed(http: httpx.Client, registry: Registry, version: Any) -> None:
    response = http.put("/v1/models/tiny/aliases/default", json={"version": version}, headers=AUTH)
    assert response.status_code == 422, response.text
    err = response.json()["error"]
    assert err["code"] == "invalid_request" and err["field"] == "version", err
    assert registry.resolve("tiny@default").version == 1  # not moved


def test_alias_bodies_with_an_integer_still_move_the_alias(http: httpx.Client, registry: Registry) -> None:
    response = http.put("/v1/models/tiny/aliases/default", json={"version": 2}, headers=AUTH)
    assert response.status_code == 200, response.text
    assert registry.resolve("tiny@default").version == 2
