"""``comat registry``: output, exit codes and error messages, in process and as a real process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_registry import make_artifact

from comat_core import cli
from comat_core.registry import open_registry

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _only_registry_commands(monkeypatch: pytest.MonkeyPatch) -> None:
    # Isolates these tests from the other subcommands' modules.
    monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", ("comat_core.cli.registry",))


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli.main(["registry", *argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def home(tmp_path: Path) -> str:
    reg = open_registry(tmp_path / "home")
    reg.publish(make_artifact(tmp_path / "a", 0), "m", aliases=["production"])
    reg.publish(make_artifact(tmp_path / "b", 1), "m")
    return str(tmp_path / "home")


def test_publish_list_show(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    home = str(tmp_path / "h")
    art = make_artifact(tmp_path / "art")
    code, out, _ = run(
        capsys, "publish", str(art), "--name", "m", "--alias", "staging", "--tag", "k=v", "--home", home
    )
    assert code == 0 and "published m:1" in out and "@staging" in out
    code, out, _ = run(capsys, "publish", str(art), "--name", "m", "--home", home)
    assert code == 0 and "m:1 already holds this content" in out
    code, out, _ = run(capsys, "list", "--home", home)
    assert code == 0 and "m" in out and "@staging=1" in out
    code, out, _ = run(capsys, "show", "m@staging", "--home", home)
    assert code == 0 and "tiny (2 agents" in out and "k=v" in out
    code, out, _ = run(capsys, "show", "m:1", "--json", "--home", home)
    assert code == 0 and json.loads(out)["manifest"]["format"] == "comat.artifact/1"


def test_empty_registry_lists_a_hint(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, _ = run(capsys, "list", "--home", str(tmp_path / "empty"))
    assert code == 0 and "empty" in out


def test_home_defaults_to_comat_home(capsys: pytest.CaptureFixture[str], home: str, monkeypatch) -> None:
    monkeypatch.setenv("COMAT_HOME", home)
    code, out, _ = run(capsys, "show", "m")
    assert code == 0 and "versions of m" in out and "m:2" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["show", "nope"], "no model named 'nope'"),
        (["show", "m:9"], "model 'm' has no version 9 (versions: 1, 2)"),
        (["show", "m@canary"], "model 'm' has no alias 'canary' (aliases: production)"),
        (["show", "m::1"], "invalid model reference 'm::1'"),
        (["alias", "m", "production", "9"], "model 'm' has no version 9"),
        (["alias", "m", "canary", "--remove"], "model 'm' has no alias 'canary'"),
        (["delete", "m:1"], "refusing to delete m:1: m@production point(s) to it"),
        (["delete", "m"], "delete needs an exact version"),
        (["delete", "m:7"], "model 'm' has no version 7"),
        (["tag", "nope:1", "k=v"], "no model named 'nope'"),
        (["publish", "/nonexistent-artifact", "--name", "m"], "not an artifact directory"),
    ],
)
def test_user_errors_exit_2(
    capsys: pytest.CaptureFixture[str], home: str, argv: list[str], message: str
) -> None:
    code, out, err = run(capsys, *argv, "--home", home)
    assert code == 2
    assert err.startswith("comat: error: ") and message in err
    assert out == ""


def test_malformed_tag_is_a_usage_error(capsys: pytest.CaptureFixture[str], home: str) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["registry", "tag", "m:1", "no-equals-sign", "--home", home])
    assert exc.value.code == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err


def test_alias_tag_delete(capsys: pytest.CaptureFixture[str], home: str) -> None:
    assert run(capsys, "alias", "m", "production", "2", "--home", home)[:2] == (0, "m@production -> m:2\n")
    assert run(capsys, "tag", "m:1", "stage=old", "owner=ops", "--home", home)[0] == 0
    assert open_registry(home).resolve("m:1").tags == {"owner": "ops", "stage": "old"}
    assert run(capsys, "delete", "m:1", "--home", home)[:2] == (0, "deleted m:1\n")
    assert [v.version for v in open_registry(home).versions("m")] == [2]


def test_verify_exit_codes(capsys: pytest.CaptureFixture[str], home: str) -> None:
    code, out, _ = run(capsys, "verify", "--home", home)
    assert code == 0 and "registry OK: 2 version(s)" in out
    blob = Path(home) / "registry" / "blobs" / open_registry(home).resolve("m:2").weights_sha256
    blob.write_bytes(b"garbage")
    code, out, err = run(capsys, "verify", "--home", home)
    assert code == 1 and "m:2: weights blob" in out and "corrupt" in out and "1 problem(s)" in err


def test_real_process_exit_code_and_stderr(home: str) -> None:
    script = (
        "import sys; import comat_core.cli as c; c.SUBCOMMAND_MODULES = ('comat_core.cli.registry',); "
        "sys.exit(c.main(sys.argv[1:]))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, "registry", "show", "m@canary", "--home", home],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == "comat: error: model 'm' has no alias 'canary' (aliases: production)"
