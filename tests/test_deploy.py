"""``deploy/compose.yaml`` and its proxy: a valid Compose file (``docker compose config`` where the compose plugin
works, the Compose Specification's JSON schema always), the topology ``docs/deploy.md`` describes (PostgreSQL, S3,
the bucket one-shot, two replicas from the repository's Dockerfile on one registry, nginx in front of both), and
the commands that page runs in the ``cli`` container, checked against the programs' own parsers."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML (in the dev extra) is not installed")

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "compose.yaml"
REPLICAS = ("replica-a", "replica-b")


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load(COMPOSE.read_text())  # YAML's merge keys (<<: *anchor) resolved
    return doc


def _defaulted(value: str) -> str:
    """A value with compose's ``${VAR:-default}`` interpolations replaced by their defaults (``$$``: a dollar)."""
    return re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", value).replace("$$", "$")


def _env(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment", {})
    assert isinstance(env, dict), "environment as a mapping"
    return {k: _defaulted(str(v)) for k, v in env.items()}


def test_the_compose_file_is_valid_against_the_compose_specification(compose: dict[str, Any]) -> None:
    import jsonschema_rs

    schema = json.loads((DEPLOY / "schema" / "compose-spec.json").read_text())
    validator = jsonschema_rs.validator_for(schema)
    errors = [f"{'/'.join(map(str, e.instance_path))}: {e.message}" for e in validator.iter_errors(compose)]
    assert not errors, "\n".join(errors)
    broken = {**compose, "services": {**compose["services"], "proxy": {**compose["services"]["proxy"], "portz": []}}}
    assert not validator.is_valid(broken)  # the schema does refuse what compose would


def _docker_compose() -> list[str] | None:
    docker = shutil.which("docker")
    if docker is None:
        return None
    try:
        works = subprocess.run([docker, "compose", "version"], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return None
    return [docker, "compose"] if works else None


def test_docker_compose_accepts_the_file() -> None:
    command = _docker_compose()
    if command is None:
        pytest.skip("no docker with the compose plugin here: the schema test above checks the file")
    done = subprocess.run([*command, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_two_replicas_from_the_dockerfile_share_one_registry(compose: dict[str, Any]) -> None:
    from service.settings import Settings

    services = compose["services"]
    assert set(services) == {"postgres", "s3", "bucket", *REPLICAS, "proxy", "cli"}
    db, s3 = _env(services["postgres"]), _env(services["s3"])
    envs = [_env(services[name]) for name in (*REPLICAS, "cli", "bucket")]
    for env in envs:
        index, blobs = urlsplit(env["COMAT_INDEX"]), urlsplit(env["COMAT_BLOBS"])
        assert (index.scheme, index.hostname, index.port, index.path) == ("postgresql", "postgres", 5432,
                                                                           f"/{db['POSTGRES_DB']}")
        assert (index.username, index.password) == (db["POSTGRES_USER"], db["POSTGRES_PASSWORD"])
        assert blobs.scheme == "s3" and blobs.netloc == "comat" and blobs.path.strip("/")
        assert env["AWS_ENDPOINT_URL"] == "http://s3:8333" and env["AWS_DEFAULT_REGION"]
        assert (env["AWS_ACCESS_KEY_ID"], env["AWS_SECRET_ACCESS_KEY"]) == (s3["S3_ACCESS_KEY"], s3["S3_SECRET_KEY"])
    for name in (*REPLICAS, "bucket", "cli"):
        build = services[name]["build"]
        context = (DEPLOY / build["context"]).resolve()
        assert context == ROOT and (context / build["dockerfile"]).is_file()
        assert services[name]["image"] == "comat:local"
    homes = set()
    for name in REPLICAS:
        replica = services[name]
        assert replica["command"][0] == "comat-serve" and "0.0.0.0" in replica["command"]
        settings = {k.removeprefix("COMAT_").lower() for k in _env(replica) if k.startswith("COMAT_")}
        assert settings <= set(Settings.model_fields), settings - set(Settings.model_fields)
        assert replica["depends_on"]["postgres"]["condition"] == "service_healthy"
        assert replica["depends_on"]["bucket"]["condition"] == "service_completed_successfully"
        assert "/readyz" in " ".join(replica["healthcheck"]["test"])
        (home,) = replica["volumes"]
        assert home.endswith(":/home/comat/.comat")  # COMAT_HOME in the image: each replica its own blob cache
        homes.add(home.split(":")[0])
    assert len(homes) == 2 and homes <= set(compose["volumes"])
    bucket = urlsplit(_env(services["bucket"])["COMAT_BLOBS"]).netloc
    assert f'create_bucket(Bucket="{bucket}")' in services["bucket"]["command"][-1]
    assert f"-s3.port={urlsplit(_env(services['cli'])['AWS_ENDPOINT_URL']).port}" in services["s3"]["command"][0]


def _nginx_blocks(text: str) -> dict[str, list[str]]:
    """``upstream NAME { ... }`` -> the server lines; ``server { ... }`` blocks by their listen port."""
    text = re.sub(r"#[^\n]*", "", text)
    out: dict[str, list[str]] = {}
    for name, body in re.findall(r"upstream\s+(\w+)\s*\{([^}]*)\}", text):
        out[name] = [s.split()[0] for s in re.findall(r"^\s*server\s+([^;]+);", body, re.M)]
    for body in re.findall(r"server\s*\{((?:[^{}]|\{[^{}]*\})*)\}", text):
        (port,) = re.findall(r"listen\s+(\d+)", body)
        out[f"listen {port}"] = [line.strip() for line in body.splitlines() if line.strip()]
    return out


def test_the_proxy_balances_rest_and_grpc_over_both_replicas(compose: dict[str, Any]) -> None:
    from service.settings import Settings

    services = compose["services"]
    proxy = services["proxy"]
    assert any(v.startswith("./nginx.conf:/etc/nginx/nginx.conf") for v in proxy["volumes"])
    blocks = _nginx_blocks((DEPLOY / "nginx.conf").read_text())
    http_port, grpc_port = Settings.model_fields["http_port"].default, Settings.model_fields["grpc_port"].default
    assert blocks["comat_rest"] == [f"{r}:{http_port}" for r in REPLICAS]
    assert blocks["comat_grpc"] == [f"{r}:{grpc_port}" for r in REPLICAS]
    rest, grpc = blocks[f"listen {http_port}"], blocks[f"listen {grpc_port}"]
    assert "proxy_pass http://comat_rest;" in rest
    assert "http2 on;" in grpc and "grpc_pass grpc://comat_grpc;" in grpc  # gRPC is HTTP/2 end to end
    assert sorted(proxy["ports"]) == sorted([f"{http_port}:{http_port}", f"{grpc_port}:{grpc_port}"])
    assert {services["proxy"]["depends_on"][r]["condition"] for r in REPLICAS} == {"service_healthy"}


def _cli_commands() -> list[list[str]]:
    """The programs ``docs/deploy.md`` runs in the ``cli`` container (``docker compose ... run --rm cli ...``)."""
    text = (ROOT / "docs" / "deploy.md").read_text()
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            words = shlex.split(line, comments=True)
            if words[:2] == ["docker", "compose"] and "cli" in words and words[words.index("cli") - 2:][:2] == [
                    "run", "--rm"]:
                out.append(words[words.index("cli") + 1:])
    return out


def test_the_deploy_page_runs_real_commands_in_the_cli_container() -> None:
    from comat_core.cli import build_parser
    from comat_eval.evaluate import build_parser as eval_parser

    commands = _cli_commands()
    assert {c[0] for c in commands} == {"comat", "comat-eval"} and len(commands) >= 5
    for argv in commands:
        parser = build_parser() if argv[0] == "comat" else eval_parser()
        parser.parse_args(argv[1:])  # exits (fails the test) on an unknown flag or a bad value
    evals = [c for c in commands if c[0] == "comat-eval"]
    assert any("proxy:50051" in c for c in evals) and any("replica-a:50051,replica-b:50051" in c for c in evals)
