"""The docs that run: every command and Python block of README.md and docs/*.md is checked by the suite.

Shell commands are checked against the argument parser of the program they call, without doing the work, so a
renamed flag, a bad choice or a missing module or script fails here rather than for a reader. Repository paths
the docs name (scripts, images, source files) must exist. Python blocks that need no live server run in a
temporary registry holding the bundled model under the names the docs use.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import importlib
import importlib.util
import inspect
import io
import re
import shlex
import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import mktestdocs
import pytest
from servers import comat_serve

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_LANGS = ("bash", "sh")


@dataclass(frozen=True)
class Block:
    path: Path
    line: int  # 1-based line of the block's first content line
    lang: str
    source: str

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def _blocks(lang: str) -> list[Block]:
    """The ``lang`` code blocks of every doc, each with the line it starts on."""
    out = []
    for path in DOCS:
        text = path.read_text()
        lines = text.splitlines()
        start = 0
        for source in mktestdocs.grab_code_blocks(text, lang=lang):
            fence = next(i for i in range(start, len(lines)) if lines[i].strip() == f"```{lang}")
            out.append(Block(path, fence + 2, lang, source))
            start = fence + 1
    return out


# -- shell commands --


@dataclass(frozen=True)
class Command:
    where: str
    text: str
    argv: tuple[str, ...]


_OPTIONAL = re.compile(r"\[(--[\w-]+)\]")  # "[--flag]": an optional flag, written as the flag itself
_SEQ = re.compile(r"\$\(seq (\d+) (\d+)\)")  # "$(seq A B)": two of its numbers are enough for the parser
_FOR = re.compile(r"^for (\w+) in (\S+)")


def _logical_lines(block: Block) -> Iterator[tuple[int, str]]:
    """The block's lines with backslash continuations joined, each with the line number it starts on."""
    pending, first = "", 0
    for i, raw in enumerate(block.source.splitlines()):
        if not pending:
            first = block.line + i
        if raw.rstrip().endswith("\\"):
            pending += raw.rstrip()[:-1] + " "
            continue
        yield first, pending + raw
        pending = ""
    if pending:
        yield first, pending


def _commands() -> list[Command]:
    out = []
    for block in [b for lang in SHELL_LANGS for b in _blocks(lang)]:
        loop_vars: dict[str, str] = {}
        for line_no, line in _logical_lines(block):
            line = line.strip()
            if not line or line.startswith("#") or line.startswith("make ") or line == "done":
                continue
            if m := _FOR.match(line):
                loop_vars[m.group(1)] = m.group(2)
                continue
            line = _SEQ.sub(r"\1 \2", _OPTIONAL.sub(r"\1", line))
            for var, value in loop_vars.items():
                line = line.replace(f"${var}", value)
            try:
                tokens = shlex.split(line, comments=True)
            except ValueError:  # a quoted string spanning lines (a JSON body): not a command we check
                continue
            for part in _split_chain(tokens):
                while part and re.match(r"^[A-Z_][A-Z0-9_]*=", part[0]):
                    part = part[1:]  # VAR=value before the command
                if part and _is_checked(part):
                    out.append(Command(f"{block.path.relative_to(ROOT)}:{line_no}", shlex.join(part), tuple(part)))
    return out


def _split_chain(tokens: list[str]) -> Iterator[list[str]]:
    part: list[str] = []
    for tok in tokens:
        if tok in ("&&", "||", ";", "&"):
            yield part
            part = []
        else:
            part.append(tok.rstrip(";"))
    yield part


def _is_checked(argv: list[str]) -> bool:
    head = argv[0]
    if head in ("comat", "comat-eval", "comat-serve"):
        return True
    if head == "torchrun":
        return "-m" in argv and argv[argv.index("-m") + 1] == "comat_core.cli"
    if head == "python" and len(argv) > 1:
        return argv[1] == "-m" or argv[1].startswith(("bench/", "scripts/"))
    return False


class _Parsed(Exception):
    """Raised by the patched ``parse_args`` once the documented arguments parsed: stop before any work."""


def _parse_through_main(main: Callable[..., Any], args: list[str], prog: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run ``main`` with ``ArgumentParser.parse_args`` parsing for real and then stopping the program."""
    real = argparse.ArgumentParser.parse_args

    def parse_then_stop(self: argparse.ArgumentParser, *a: Any, **kw: Any) -> Any:
        real(self, *a, **kw)
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    monkeypatch.setattr(sys, "argv", [prog, *args])
    takes_argv = bool(inspect.signature(main).parameters)
    with pytest.raises(_Parsed):
        main(args) if takes_argv else main()


def _check_module(module: Any, args: list[str], prog: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if hasattr(module, "build_parser"):
        module.build_parser().parse_args(args)
    elif hasattr(module, "main"):
        _parse_through_main(module.main, args, prog, monkeypatch)
    else:
        pytest.fail(f"{prog}: neither build_parser nor main to check the arguments against")


def _load_script(path: str) -> Any:
    file = ROOT / path
    assert file.is_file(), f"{path}: no such script"
    spec = importlib.util.spec_from_file_location(f"_doc_script_{file.stem}", file)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _check_argv(argv: tuple[str, ...], monkeypatch: pytest.MonkeyPatch) -> None:
    head, args = argv[0], list(argv[1:])
    if head == "torchrun":
        head, args = "comat", args[args.index("-m") + 2 :]
    if head == "comat":
        from comat_core.cli import build_parser

        build_parser().parse_args(args)
    elif head == "comat-eval":
        from comat_eval.evaluate import build_parser as eval_parser

        eval_parser().parse_args(args)
    elif head == "comat-serve":
        from service.main import load_settings

        load_settings(args)  # the parser, then the settings' own validation
    elif args[0] == "-m":
        name, rest = args[1], args[2:]
        module = importlib.import_module(name)
        if hasattr(module, "__path__"):  # a package: python -m runs its __main__
            module = importlib.import_module(f"{name}.__main__")
        _check_module(module, rest, f"python -m {name}", monkeypatch)
    else:
        monkeypatch.syspath_prepend(str((ROOT / args[0]).parent))
        _check_module(_load_script(args[0]), args[1:], args[0], monkeypatch)


COMMANDS = _commands()


@pytest.mark.parametrize("cmd", COMMANDS, ids=[c.where for c in COMMANDS])
def test_documented_command_parses(cmd: Command, monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            _check_argv(cmd.argv, monkeypatch)
    except SystemExit as exc:
        pytest.fail(f"{cmd.where}: `{cmd.text}` is rejected (exit {exc.code}):\n{err.getvalue()}")


def test_no_command_hides_in_an_untagged_block() -> None:
    """Commands go in ```bash blocks, where the checks above see them (a bare ``` block is not checked)."""
    hidden = []
    for path in DOCS:
        text = path.read_text()
        tagged = [b for lang in (*SHELL_LANGS, "python", "json") for b in mktestdocs.grab_code_blocks(text, lang)]
        untagged = list(mktestdocs.grab_code_blocks(text, lang=""))
        for b in tagged:
            untagged.remove(b)
        hidden += [f"{path.relative_to(ROOT)}: {line.strip()}" for b in untagged for line in b.splitlines()
                   if re.match(r"\s*([A-Z_]+=\S+ )?(comat|python |torchrun)", line)]
    assert not hidden, "commands in blocks without a language tag:\n" + "\n".join(hidden)


def test_every_documented_program_is_checked() -> None:
    """The extraction itself works: the docs' main programs all appear among the checked commands."""
    heads = {c.argv[0] if c.argv[0] != "python" else c.argv[1] for c in COMMANDS}
    assert {"comat", "comat-eval", "comat-serve", "torchrun", "-m", "bench/learning_curve.py"} <= heads
    assert len(COMMANDS) > 50


# -- repository paths --

_REPO_DIRS = ("bench", "scripts", "comat_core", "comat_eval", "comat_lab", "comat_wire", "service", "client",
              "proto", "docs", "tests", "requirements")
_PATH = re.compile(rf"(?<![\w./-])((?:{'|'.join(_REPO_DIRS)})/[\w./-]*\w)")
_IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)")
_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s#]+)(?:#[^)]*)?\)")


OUTPUTS = ROOT / "bench" / "results"
"""Where the benchmarks write their JSON: ignored by git, so never a path a clone must hold."""


def _named_paths() -> list[tuple[str, Path]]:
    """(where, path) for every repository path a doc names: in its text, its code blocks, images and links."""
    out = []
    for doc in DOCS:
        for i, line in enumerate(doc.read_text().splitlines(), 1):
            where = f"{doc.relative_to(ROOT)}:{i}"
            for m in _IMAGE.finditer(line):
                out.append((where, (doc.parent / m.group(1)).resolve()))
            for m in _LINK.finditer(line):
                if not re.match(r"^[a-z]+:", m.group(1)):  # not http:, mailto:
                    out.append((where, (doc.parent / m.group(1)).resolve()))
            for m in _PATH.finditer(line):
                path = ROOT / m.group(1).rstrip(".")
                if path == OUTPUTS or path.is_relative_to(OUTPUTS):
                    continue  # what the benchmarks write (a fresh clone has none of it)
                if line[m.end():m.end() + 1] == "<":
                    path = path.parent  # a name pattern ("_token_step<EXT_SUFFIX>")
                out.append((where, path))
    return out


NAMED_PATHS = _named_paths()


def test_named_repository_paths_exist() -> None:
    missing = [f"{where}: {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}"
               for where, path in NAMED_PATHS if not path.exists()]
    assert not missing, "paths the docs name that do not exist:\n" + "\n".join(missing)
    assert len(NAMED_PATHS) > 20


# -- Python blocks --

TWO_OBS = "import numpy as np\nobservations = [np.zeros(12, np.float32), np.zeros(12, np.float32)]\n"
PRELUDES: dict[str, str] = {
    "from comat_core.registry import open_registry\nfrom comat_core.planning.planner": TWO_OBS,
}
"""Per block (keyed by its opening), what it leaves to the reader: the observations of a first step."""

NEEDS_SERVER = ("PlannerGrpcClient(", "PlannerHttpClient(")
"""Blocks that talk to a server at a documented host:port: run against a real ``comat-serve`` on free ports."""
DOCUMENTED_ADDRESSES = {"grpc": "127.0.0.1:50051", "http": "http://planner:8000"}

SERVER_PRELUDES: dict[str, str] = {
    # the other agent of the 2-agent episode session steps alongside, as the second process of a deployment would
    "from client.grpc import PlannerGrpcClient": """\
import threading
import numpy as np
from client.grpc import PlannerGrpcClient as _Client
observation = next_observation = np.zeros(12, np.float32)
r0 = 0.0
def _other_agent():
    with _Client("127.0.0.1:50051") as c:
        s = c.agent_stream("episode-42", "halfcheetah-medium@default", agent=1, n_agents=2,
                           planner={"beam_width": 16}, seed=7)
        s.step(observation)
        s.step(next_observation, reward=r0)
        s.close()
threading.Thread(target=_other_agent, daemon=True).start()
""",
    "from client.http import PlannerHttpClient": "import numpy as np\nobs_0 = obs_1 = np.zeros(12, np.float32)\n",
}

NOT_RUN = ("grpc_planner(",)
"""Blocks shown as a fragment of a deployment (replica addresses, the reader's channel): imports checked only."""

PY_BLOCKS = _blocks("python")
RUNNABLE = [b for b in PY_BLOCKS if not any(s in b.source for s in NEEDS_SERVER + NOT_RUN)]
SERVED = [b for b in PY_BLOCKS if any(s in b.source for s in NEEDS_SERVER)]
FRAGMENTS = [b for b in PY_BLOCKS if any(s in b.source for s in NOT_RUN)]


@pytest.fixture
def doc_registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A COMAT_HOME holding the bundled model under the docs' names, with ``runs/hc`` a run directory in cwd."""
    from comat_core.bundled import bundled_model_dir, publish_bundled
    from comat_core.registry import open_registry

    home = tmp_path / "home"
    monkeypatch.setenv("COMAT_HOME", str(home))
    monkeypatch.chdir(tmp_path)
    reg = open_registry()
    assert publish_bundled(reg) is not None, "the bundled model is not shipped"
    with bundled_model_dir() as path:
        assert path is not None
        reg.publish(path, "halfcheetah", aliases=["staging"])
        shutil.copytree(path, tmp_path / "runs" / "hc")
    return home


@pytest.mark.parametrize("block", RUNNABLE, ids=[b.where for b in RUNNABLE])
def test_python_block_runs(block: Block, doc_registry: Path) -> None:
    prelude = next((p for key, p in PRELUDES.items() if block.source.startswith(key)), "")
    doc = SimpleNamespace(__doc__=f"```python\n{prelude}{block.source}```\n")
    mktestdocs.check_docstring(doc, lang="python")


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """A real ``comat-serve`` on free ports over an empty registry (so it publishes the bundled model)."""
    root = tmp_path_factory.mktemp("docs-serve")
    home = root / "home"
    with comat_serve(home, "--no-batching") as served:
        yield {"grpc": served["target"], "http": served["url"]}
    assert served["proc"].returncode == 0


@pytest.mark.timeout(120)
@pytest.mark.parametrize("block", SERVED, ids=[b.where for b in SERVED])
def test_python_block_runs_against_a_server(block: Block, served: dict[str, str]) -> None:
    prelude = next((p for key, p in SERVER_PRELUDES.items() if block.source.startswith(key)), "")
    source = prelude + block.source
    for kind, documented in DOCUMENTED_ADDRESSES.items():
        source = source.replace(documented, served[kind])
    doc = SimpleNamespace(__doc__=f"```python\n{source}```\n")
    mktestdocs.check_docstring(doc, lang="python")


@pytest.mark.parametrize("block", FRAGMENTS, ids=[b.where for b in FRAGMENTS])
def test_python_fragment_imports(block: Block) -> None:
    """A fragment that is not run still compiles, and every name it imports exists."""
    tree = ast.parse(block.source)
    imports: list[ast.stmt] = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert imports
    exec(compile(ast.Module(body=imports, type_ignores=[]), block.where, "exec"), {})


def test_python_blocks_are_all_accounted_for() -> None:
    assert len(RUNNABLE) >= 2 and len(SERVED) >= 2
    assert len(RUNNABLE) + len(SERVED) + len(FRAGMENTS) == len(PY_BLOCKS)
