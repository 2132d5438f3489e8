"""The docs that run: every command and Python block of README.md and docs/*.md is checked by the suite.

Shell commands are checked twice. Each is parsed by the argument parser of the program it calls, so a renamed
flag, a bad choice or a missing module or script fails here rather than for a reader; and each is run for real,
only smaller (``COMAT_TINY=1``, ``comat_core/tiny.py``), in document order, checking its exit code, its output and
the files it writes. The few that cannot run here are listed with the reason (``SKIPPED``); ``pytest -s`` prints
every command with how it ran, or why not. Repository paths the docs name (scripts, images, source files) must
exist. Python blocks that need no live server run in a temporary registry holding the bundled model under the
names the docs use; those that talk to a server run against a real ``comat-serve``.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import importlib
import importlib.metadata
import importlib.util
import inspect
import io
import json
import os
import re
import resource
import runpy
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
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


def _blocks_in(path: Path, lang: str) -> list[Block]:
    """The ``lang`` code blocks of one doc, each with the line it starts on."""
    out = []
    text = path.read_text()
    lines = text.splitlines()
    start = 0
    for source in mktestdocs.grab_code_blocks(text, lang=lang):
        fence = next(i for i in range(start, len(lines)) if lines[i].strip() == f"```{lang}")
        out.append(Block(path, fence + 2, lang, source))
        start = fence + 1
    return out


def _blocks(lang: str) -> list[Block]:
    """The ``lang`` code blocks of every doc."""
    return [b for path in DOCS for b in _blocks_in(path, lang)]


def _blocks_of(path: Path) -> list[Block]:
    """The shell blocks of one doc, in document order."""
    return sorted((b for lang in SHELL_LANGS for b in _blocks_in(path, lang)), key=lambda b: b.line)


# -- shell commands --


@dataclass(frozen=True)
class Step:
    """One command of a shell block, as it runs: loops unrolled, ``$(seq A B)`` and ``[--flag]`` written out."""

    where: str  # doc:line of the command's first line
    doc: str
    section: str  # the heading the block sits under
    argv: tuple[str, ...]
    env: tuple[tuple[str, str], ...] = ()  # VAR=value before the command
    background: bool = False  # a trailing "&"

    @property
    def text(self) -> str:
        words = [*(f"{k}={v}" for k, v in self.env), shlex.join(self.argv)]
        return " ".join([*words, "&"] if self.background else words)


_OPTIONAL = re.compile(r"\[(--[\w-]+)\]")  # "[--flag]": an optional flag, written as the flag itself
_SEQ = re.compile(r"\$\(seq (\d+) (\d+)\)")
_FOR = re.compile(r"^for (\w+) in (.+?); do$")
_ASSIGN = re.compile(r"^([A-Z_][A-Z0-9_]*)=(.*)$")


def _logical_lines(block: Block) -> Iterator[tuple[int, str]]:
    """The block's lines with backslash continuations and quoted strings over several lines joined, each with
    the line number it starts on."""
    pending, first = "", 0
    for i, raw in enumerate(block.source.splitlines()):
        if not pending:
            first = block.line + i
        line = raw.rstrip()
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        pending += line
        try:
            shlex.split(pending, comments=True)
        except ValueError:  # a quoted string spanning lines (a JSON body)
            pending += "\n"
            continue
        yield first, pending
        pending = ""
    if pending:
        yield first, pending


def _headings(path: Path) -> list[tuple[int, str]]:
    """(line, title) of every Markdown heading of ``path`` outside code blocks."""
    out, fenced = [], False
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"^#+ (.*)", line)):
            out.append((i, m.group(1).strip()))
    return out


def _steps_of(block: Block) -> list[Step]:
    doc = str(block.path.relative_to(ROOT))
    section = next((title for line, title in reversed(_headings(block.path)) if line < block.line), "")
    out: list[Step] = []
    loop: tuple[str, list[str], list[tuple[int, str]]] | None = None
    for line_no, line in _logical_lines(block):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if m := _FOR.match(line):
            assert loop is None, f"{doc}:{line_no}: nested loops are not unrolled here"
            loop = (m.group(1), m.group(2).split(), [])
        elif line == "done":
            assert loop is not None, f"{doc}:{line_no}: done without for"
            var, values, body = loop
            loop = None
            out += [s for value in values for n, text in body
                    for s in _parse_line(doc, section, n, text.replace(f"${var}", value))]
        elif loop is not None:
            loop[2].append((line_no, line))
        else:
            out += _parse_line(doc, section, line_no, line)
    assert loop is None, f"{doc}: a loop without done"
    return out


def _parse_line(doc: str, section: str, line_no: int, line: str) -> list[Step]:
    line = _SEQ.sub(lambda m: " ".join(map(str, range(int(m[1]), int(m[2]) + 1))), _OPTIONAL.sub(r"\1", line))
    out, part = [], []
    for tok in [*shlex.split(line, comments=True), ";"]:
        if tok not in ("&&", "||", ";", "&"):
            part.append(tok.rstrip(";"))
            continue
        env = []
        while part and (m := _ASSIGN.match(part[0])):
            env.append((m[1], m[2]))
            part = part[1:]
        if part:
            out.append(Step(f"{doc}:{line_no}", doc, section, tuple(part), tuple(env), tok == "&"))
        part = []
    return out


STEPS = [s for path in DOCS for b in _blocks_of(path) for s in _steps_of(b)]
"""Every command of every shell block, in document order."""


@dataclass(frozen=True)
class Command:
    where: str
    text: str
    argv: tuple[str, ...]


def _commands() -> list[Command]:
    return [Command(s.where, shlex.join(s.argv), s.argv) for s in STEPS if _is_checked(list(s.argv))]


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


# -- shell commands, executed --
#
# Every command of the shell blocks runs for real, only smaller: with COMAT_TINY=1 each program shrinks its sizes
# (comat_core/tiny.py: a few episodes of a few steps, 3 training steps of a 16-wide model, the first seed or
# two), so the documented command line itself runs in seconds. The commands of a doc run in document order in one
# working directory with its own COMAT_HOME, so a later command finds what an earlier one made (data/hc-medium.h5,
# runs/hc, a published model). `comat`, `comat-eval`, `python -m ...` and `python bench/...` run in this process
# through their installed entry points, modules and scripts, as the shell would start them; `torchrun` and
# `comat-serve` run as processes of their own. A server keeps running from its line to the next server's line or
# the end of its block (the reader runs it in a terminal of its own). The SMAX commands of a doc form a group of
# their own (marked `smax` and `slow`: each SMAX program compiles its jitted step first).

SKIPPED: dict[str, str] = {
    "make demo": "the set-up: it plays `python -m comat_eval.demo`, which tests/test_demo.py runs",
    "make test": "the set-up: ruff, mypy and this suite",
    "pip install": "installs packages from the network into the environment this suite runs in",
    "docker ": "builds and runs the Docker image: a Docker daemon, the network and minutes",
    "grpcurl ": "grpcurl (a Go program) is not installed here; tests/test_grpc.py checks health and reflection",
    "python scripts/train_bundled_model.py": "writes the shipped model under comat_core/assets/models (its --dest "
    "default), which the other tests plan with",
    "python bench/train_throughput.py --tt-dir ../trajectory-transformer": "needs a checkout of "
    "jannerm/trajectory-transformer beside the repository",
}
"""Commands the suite does not run (matched by how the command starts), each with why; they are still parsed."""

PENDING: dict[str, str] = {
    "docs/registry.md": "the registry CLI's page is being rewritten with the registry; executed once that lands",
    "docs/deploy.md": "a new page, being written with the registry's deployment; executed once it lands",
    "docs/datasets.md#Constant columns": "being written with the tokenizer's constant columns; executed once it "
    "lands",
}
"""Whole docs or sections (doc#heading) whose commands are parsed but not yet executed."""

CUDA_ONLY = "--device cuda"
PLACEHOLDERS: dict[str, dict[str, str]] = {
    # "D: a dataset the experiment built under runs/exp-smax-bc10k/datasets"
    "docs/results.md": {"D": "runs/exp-smax-bc10k/datasets/5m_vs_6m-good-*ep.h5"},
}
"""Words a doc uses for a path the reader fills in: the path (a glob, resolved when the command runs)."""

SETUP: dict[str, tuple[str, ...]] = {
    # what `make demo` leaves in COMAT_HOME (README's set-up): the bundled model as halfcheetah-medium, which
    # comat-eval --local publishes as make demo does where the registry lacks it (docs/evaluation.md's first line)
    "README.md": ("comat-eval --local --model halfcheetah-medium --episodes 1",),
    # the BC-MLP directory the page evaluates, made by README's commands
    "docs/evaluation.md": ("comat data build 2-halfcheetah medium --episodes 100 --out data/hc-medium.h5",
                           "comat train --method bc-mlp --preset cpu --dataset data/hc-medium.h5 --out runs/hc-bc"),
    # the page's recipe trains on the dataset its last section builds
    "docs/training.md": ("comat data build 2-halfcheetah medium --episodes 1000 --out data/hc-medium-1000.h5",),
}
"""What a doc's commands expect to exist already, made first by these (documented) commands."""

EXPECT: dict[str, str] = {
    "comat data build": r"wrote \S+ \(\d+ transitions",
    "comat data info": r"sha256\s+[0-9a-f]{64}",
    "comat train": r'"artifact": ',
    "torchrun comat train": r'"artifact": ',
    "comat registry list": r"halfcheetah",
    "comat registry show": r"aliases",
    "comat registry publish": r"published \S+:\d+",
    "comat experiment": r"done\W+\d+/\d+ cells",
    "comat-eval": r'"return_mean": ',
    "comat-serve": r'"event": "ready"',
    "python -m comat_eval.demo": r'"behaviour_return"',
    "python -m comat_lab.behaviour.train_mujoco": r"COMAT_TINY: ",
    "python -m comat_lab.behaviour.train_smax": r"MAPPO|win rate",
    "python -m comat_lab.offline_rl": r"td3bc seed \d+, [\d,]+ steps \([\d.]+ min of training\): -?[\d,]+ ± ",
    "python bench/learning.py": r"wrote \S+",
    "python bench/learning_curve.py": r"wrote \S+",
    "python bench/serve_load.py": r"wrote \S+",
    "python bench/train_throughput.py": r"wrote \S+",
}
"""Per program, what its output (stdout and stderr) shows when it did its work; files are checked as well."""

SMAX = re.compile(r"5m_vs_6m|3s5z_vs_3s6z|smax|--env (3m|8m|2s3z)\b")
BIN = Path(sys.executable).parent
IN_A_PROCESS = ("--frames",)
"""Flags whose commands run as a process of their own: MuJoCo picks its GL platform when first imported."""


def _program(argv: tuple[str, ...]) -> str:
    head = argv[0]
    if head == "comat":
        return " ".join(argv[:3] if argv[1:2] in (("data",), ("registry",)) else argv[:2])
    if head == "torchrun":
        return "torchrun " + _program(("comat", *argv[argv.index("-m") + 2 :]))
    if head == "python":
        return " ".join(argv[:3]) if argv[1] == "-m" else f"python {argv[1]}"
    return head


def _with_placeholders(step: Step) -> Step:
    words = PLACEHOLDERS.get(step.doc, {})
    return replace(step, argv=tuple(words.get(a, a) for a in step.argv))


def _plan(step: Step) -> tuple[str, str]:
    """How the suite treats a step: ("run" | "process" | "serve", how), ("skip" | "pending", why) or
    ("unknown", what to do about it)."""
    if step.doc in PENDING:
        return "pending", PENDING[step.doc]
    if (why := PENDING.get(f"{step.doc}#{step.section}")) is not None:
        return "pending", why
    text = shlex.join(step.argv)
    if (why := next((w for start, w in SKIPPED.items() if text.startswith(start)), None)) is not None:
        return "skip", why
    if CUDA_ONLY in text:
        import torch

        if not torch.cuda.is_available():
            return "skip", "needs a CUDA GPU (--device cuda)"
    if step.argv[0] == "comat-serve":
        return "serve", "a server process, stopped with SIGTERM"
    if step.argv[0] == "torchrun" or any(f in step.argv for f in IN_A_PROCESS):
        return "process", "a process of its own"
    if step.argv[0] in ("comat", "comat-eval", "python"):
        return "run", "in the group's process"
    return "unknown", f"{step.argv[0]} is no program of this repository: run it here, or say in SKIPPED why not"


def _setup_steps(doc: str) -> list[Step]:
    return [replace(s, where=f"{doc} set-up {i + 1}") for i, line in enumerate(SETUP.get(doc, ()))
            for s in _parse_line(doc, "set-up", 0, line)]


RUN_KINDS = ("run", "process", "serve")
EXECUTED = [s for s in map(_with_placeholders, STEPS) if _plan(s)[0] in RUN_KINDS]


def _group_of(step: Step) -> str:
    return f"{step.doc}[SMAX]" if SMAX.search(shlex.join(step.argv)) else step.doc


GROUPS = list(dict.fromkeys(_group_of(s) for s in EXECUTED))
SLOW_GROUPS = ("README.md", "docs/evaluation.md", "docs/service.md")
"""Groups of tens of seconds besides the SMAX ones (real servers, torchrun): marked slow, as the SMAX groups are
(`make test` and CI run them; `pytest -m 'not slow'` leaves them out of a quick run)."""
NO_MUJOCO_GROUPS = ("docs/service.md",)


def _marks(group: str) -> list[Any]:
    if group.endswith("[SMAX]"):
        return [pytest.mark.smax, pytest.mark.slow]
    return [*([pytest.mark.slow] if group in SLOW_GROUPS else []),
            *([pytest.mark.mujoco] if group not in NO_MUJOCO_GROUPS else [])]


def test_every_shell_command_is_executed_or_skipped_for_a_reason() -> None:
    """The plan: each documented command with how it runs or why it does not (``pytest -s`` prints it)."""
    print("\ndocumented shell commands:")
    for step in map(_with_placeholders, STEPS):
        kind, how = _plan(step)
        print(f"  {kind:<7} {step.where:<22} {step.text}" + (f"\n          ({how})" if kind not in RUN_KINDS else ""))
        assert kind != "unknown", f"{step.where}: `{step.text}`: {how}"
        if kind in RUN_KINDS:
            assert _program(step.argv) in EXPECT, f"{step.where}: nothing says what `{step.text}` should output"
    assert len(EXECUTED) >= 80
    assert {"run", "process", "serve"} <= {_plan(s)[0] for s in EXECUTED}
    heads = {_program(s.argv) for s in EXECUTED}
    assert {"comat data build", "comat train", "torchrun comat train", "comat-eval", "comat-serve",
            "comat experiment", "python -m comat_lab.behaviour.train_smax", "python bench/learning.py"} <= heads


class _Parser(Exception):
    """Raised by the patched ``parse_args`` with the parser a program built."""

    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.parser = parser


def _parser_of(program: str, monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    """The argument parser of ``program`` as comat_core.tiny names it (``comat train``, ``bench/learning.py``)."""
    words = program.split()
    if words[0] == "comat":
        from comat_core.cli import build_parser

        parser = build_parser()
        for word in words[1:]:
            sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
            parser = sub.choices[word]
        return parser
    if words[0] == "comat-eval":
        from comat_eval.evaluate import build_parser as eval_parser

        return eval_parser()

    def capture(self: argparse.ArgumentParser, *a: Any, **kw: Any) -> Any:
        raise _Parser(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    if words[0] == "python":
        main = importlib.import_module(words[2]).main
    else:
        monkeypatch.syspath_prepend(str((ROOT / words[0]).parent))
        main = _load_script(words[0]).main
    with pytest.raises(_Parser) as caught:
        main([]) if inspect.signature(main).parameters else main()
    return caught.value.parser


def test_tiny_rules_name_real_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every setting a COMAT_TINY rule shrinks is a flag of its program (a renamed flag fails here)."""
    from comat_core import tiny

    for program, rules in tiny.RULES.items():
        dests = {a.dest for a in _parser_of(program, monkeypatch)._actions}
        assert set(rules) <= dests, f"{program}: no flag for {sorted(set(rules) - dests)}"


def test_tiny_shrinks_only_when_asked(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from comat_core import tiny
    from comat_eval.evaluate import build_parser as eval_parser

    given = ["--episodes", "100", "--beam-width", "64", "--out", "bench/results/eval.json"]
    for value in ("", "0"):
        monkeypatch.setenv(tiny.ENV_VAR, value)
        assert vars(tiny.shrink(eval_parser().parse_args(given), "comat-eval")) == vars(eval_parser().parse_args(given))
    monkeypatch.setenv(tiny.ENV_VAR, "1")
    small = tiny.shrink(eval_parser().parse_args([*given, "--seeds", "5", "6", "7"]), "comat-eval")
    assert (small.episodes, small.seeds, small.max_steps, small.beam_width) == (2, [5, 6], 3, 4)
    assert "COMAT_TINY: --episodes 100 -> 2" in capsys.readouterr().err
    results = tiny.off_results()
    assert results(Path("bench/results/learning.json"), None) == Path("runs/tiny-results/learning.json")
    assert results(Path("runs/mine.json"), None) == Path("runs/mine.json")
    assert tiny.shrink_settings({"n_embd": 128, "n_layer": 4, "context_len": 5}, tiny.MODEL) == {
        "n_embd": 16, "n_layer": 1, "n_head": 2, "context_len": 5}


def _flag(argv: tuple[str, ...], name: str, default: str | None = None) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else default


def _expected_files(step: Step) -> list[str]:
    """Files and folders the command must leave behind."""
    argv, program = step.argv, _program(step.argv)
    out = [v for f in ("--out", "--plot", "--frames", "--run-dir", "--export-dir", "--workdir")
           if (v := _flag(argv, f)) is not None and program not in ("comat train", "torchrun comat train")]
    if program in ("comat train", "torchrun comat train"):
        out.append(f"{_flag(argv, '--out')}/{'bc_mlp.json' if 'bc-mlp' in argv else 'manifest.json'}")
    elif program == "comat experiment":
        out.append(f"{_flag(argv, '--out', 'runs/experiment-' + (_flag(argv, '--scale', 'cpu') or ''))}/results.md")
    elif program == "python -m comat_lab.behaviour.train_mujoco":
        run = _flag(argv, "--run-dir", "runs/behaviour/HalfCheetah-v5")
        out += [f"{run}/log.jsonl", f"{run}/tiny-export/{_flag(argv, '--name', '2-halfcheetah')}-medium.json"]
    elif program == "python -m comat_lab.behaviour.train_smax":
        run, game = _flag(argv, "--run-dir"), _flag(argv, "--map")
        export = _flag(argv, "--export-dir", f"{run}/tiny-export")
        out.append(f"{export}/{game}-team.json" if "--export" in argv else f"{run}/curve.jsonl")
    elif program == "python bench/learning_curve.py":
        out.append(f"{_flag(argv, '--run')}/learning_curve.json")
    return out


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("", port))
        except OSError:
            return False
    return True


class _Server:
    """A documented ``comat-serve`` line as a process of its own, ready once it logs its ready event."""

    def __init__(self, step: Step, env: dict[str, str], cwd: Path) -> None:
        import httpx

        ports = [_flag(step.argv, "--http-port", "8000"), _flag(step.argv, "--grpc-port", "50051")]
        taken = [p for p in ports if p and int(p) > 0 and not _port_free(int(p))]
        assert not taken, f"{step.where}: `{step.text}` listens on port(s) {taken}, which something here holds"
        self.step, self.log = step, cwd / f"comat-serve-{step.where.rsplit(':', 1)[-1]}.log"
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen([str(BIN / "comat-serve"), *step.argv[1:]], cwd=cwd, env=env, stdout=log,
                                         stderr=subprocess.STDOUT)
        until = time.monotonic() + 120
        while (ready := self._ready()) is None:
            assert self.proc.poll() is None and time.monotonic() < until, \
                f"{step.where}: `{step.text}` did not get ready:\n{self.log.read_text()[-3000:]}"
            time.sleep(0.1)
        health = httpx.get(f"http://127.0.0.1:{ready['http_port']}/healthz", timeout=10)
        assert health.status_code == 200, f"{step.where}: /healthz answered {health.status_code}"

    def _ready(self) -> dict[str, Any] | None:
        for line in self.log.read_text().splitlines():
            if '"event": "ready"' in line:
                return dict(json.loads(line))
        return None

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(60)
        output = self.log.read_text()
        assert rc == 0, f"{self.step.where}: `{self.step.text}` exited {rc} on SIGTERM:\n{output[-3000:]}"
        return output


def _call(argv: tuple[str, ...]) -> Any:
    """Start ``argv`` in this process as the shell would: an installed entry point, ``python -m`` a module,
    ``python path`` a script of the repository."""
    head = argv[0]
    if head != "python":
        (entry,) = importlib.metadata.entry_points(group="console_scripts", name=head)
        sys.argv = list(argv)
        return entry.load()()
    if argv[1] == "-m":
        sys.argv = [argv[2], *argv[3:]]
        runpy.run_module(argv[2], run_name="__main__", alter_sys=True)
        return 0
    script = ROOT / argv[1]
    assert script.is_file(), f"{argv[1]}: no such script"
    sys.argv = [str(script), *argv[2:]]
    sys.path.insert(0, str(script.parent))
    runpy.run_path(str(script), run_name="__main__")
    return 0


def _run_here(step: Step, env: dict[str, str], cwd: Path) -> tuple[int, str]:
    """Run ``step`` in this process; everything it changes (environment, directory, argv, torch threads) is
    put back."""
    import torch

    output = io.StringIO()
    saved = dict(os.environ), os.getcwd(), sys.argv[:], sys.path[:], torch.get_num_threads()
    os.environ.update(env)
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(output), contextlib.redirect_stderr(output), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*found in sys.modules", category=RuntimeWarning)
            code = _call(step.argv)
    except SystemExit as exc:
        code = exc.code
    finally:
        os.environ.clear()
        os.environ.update(saved[0])
        os.chdir(saved[1])
        sys.argv[:], sys.path[:] = saved[2], saved[3]
        torch.set_num_threads(saved[4])
    if isinstance(code, str):
        output.write(code)
    return (code if isinstance(code, int) else 0 if code is None else 1), output.getvalue()


def _run_child(step: Step, env: dict[str, str], cwd: Path) -> tuple[int, str]:
    exe = sys.executable if step.argv[0] == "python" else str(BIN / step.argv[0])
    proc = subprocess.run([exe, *step.argv[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    return proc.returncode, proc.stdout + proc.stderr


def _resolve(step: Step, cwd: Path) -> Step:
    """Placeholders' globs, matched in the working directory."""
    def one(arg: str) -> str:
        if "*" not in arg:
            return arg
        found = sorted(cwd.glob(arg))
        assert len(found) == 1, f"{step.where}: {arg} matches {[str(f) for f in found]}"
        return str(found[0].relative_to(cwd))

    return replace(step, argv=tuple(map(one, step.argv)))


def _cpu_s() -> float:
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _run_group(group: str, root: Path) -> None:
    """Run the group's commands in ``root/work`` over ``root/home``, printing a line per command as it ends;
    raises AssertionError at the first command that fails or does not show its work."""
    cwd, home = root / "work", root / "home"
    cwd.mkdir()
    env = {"COMAT_HOME": str(home), "COMAT_TINY": "1", "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1",
           "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    doc = group.removesuffix("[SMAX]")
    steps = [*(_setup_steps(doc) if group == doc else []), *(s for s in EXECUTED if _group_of(s) == group)]
    server: _Server | None = None
    start_wall, start_cpu = time.perf_counter(), _cpu_s()
    print(f"{group}: {len(steps)} commands (COMAT_TINY=1)", flush=True)
    try:
        for step in steps:
            step = _resolve(step, cwd)
            kind, _ = _plan(step)
            step_env = {**os.environ, **env, **dict(step.env)} if kind != "run" else {**env, **dict(step.env)}
            t0, c0 = time.perf_counter(), _cpu_s()
            if kind == "serve":
                if server is not None:
                    server.stop()
                server = _Server(step, step_env, cwd)
                code, output = 0, server.log.read_text()
            else:
                code, output = (_run_here if kind == "run" else _run_child)(step, step_env, cwd)
            print(f"  {time.perf_counter() - t0:6.1f} s {_cpu_s() - c0:6.1f} cpu  {kind:<7} {step.where:<22} "
                  f"{step.text}", flush=True)
            assert code == 0, f"{step.where}: `{step.text}` exited {code}:\n{output[-4000:]}"
            assert re.search(EXPECT[_program(step.argv)], output), \
                f"{step.where}: `{step.text}` did not print /{EXPECT[_program(step.argv)]}/:\n{output[-4000:]}"
            missing = [f for f in _expected_files(step) if not (cwd / f).exists()]
            assert not missing, f"{step.where}: `{step.text}` left no {missing}:\n{output[-4000:]}"
    finally:
        if server is not None:
            server.stop()
    print(f"{group}: {len(steps)} commands in {time.perf_counter() - start_wall:.1f} s, "
          f"{_cpu_s() - start_cpu:.1f} s of CPU", flush=True)


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One JAX compilation cache for every group's process: a SMAX program the docs run twice compiles once."""
    return tmp_path_factory.mktemp("jax-cache")


@pytest.mark.timeout(900)
@pytest.mark.parametrize("group", [pytest.param(g, marks=_marks(g), id=g) for g in GROUPS])
def test_documented_commands_run(group: str, tmp_path: Path, jax_cache: Path) -> None:
    """Each command of the group runs (COMAT_TINY=1), exits 0, prints what it should and writes its files.

    The group runs in a Python process of its own (this file as a script), so what the programs change in their
    process (modules, JAX's compiled code, torch's threads) stays out of the test session."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(jax_cache)}
    wall, cpu = time.perf_counter(), _cpu_s()
    proc = subprocess.run([sys.executable, __file__, group, str(tmp_path)], env=env, capture_output=True, text=True,
                          timeout=880)
    print(f"\n{proc.stdout}{group}: {time.perf_counter() - wall:.1f} s, {_cpu_s() - cpu:.1f} s of CPU with the "
          "process's start")
    assert proc.returncode == 0, f"{group}:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"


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


if __name__ == "__main__":  # one group of documented commands: python tests/test_docs.py GROUP DIR
    import torch

    torch.set_num_threads(1)
    _run_group(sys.argv[1], Path(sys.argv[2]))
