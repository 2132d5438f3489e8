"""How the native kernel library is compiled: once when the package is installed (``setup.py``), again into a cache
at run time only where no installed library matches the sources.

The standard library alone, so ``setup.py`` can load this file before anything is installed. One library holds
``token_step.c`` compiled once per CPU level of the architecture (:data:`VARIANTS`), each with its entry points
named ``comat_<variant>_<name>``, and ``dispatch.c``, compiled for the baseline, which says at run time which
levels the CPU executes (``comat_cpu_runs``). No ``-march=native``: a library built on one machine runs on any
other of its architecture, at the best level that machine has.
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
import tempfile
from pathlib import Path

HERE = Path(__file__).parent
SOURCES = (HERE / "token_step.c", HERE / "dispatch.c")
COMMON = ["-O3", "-ffp-contract=fast", "-fopenmp-simd", "-fno-math-errno", "-fPIC", "-std=c11", "-Wall", "-Wextra",
          "-Wno-psabi"]
"""Every level's flags. ``-Wno-psabi``: below AVX-512 GCC notes that the 64-byte vector helpers would pass their
values differently across a call; they are always inlined, so no call of the library passes one."""

_X86_64 = {"x86_64", "amd64"}


def variants(machine: str | None = None) -> list[tuple[str, list[str]]]:
    """(name, flags) of each compiled level, best first; every list ends with the baseline ``base``."""
    if (machine or platform.machine()).lower() in _X86_64:
        # 256-bit loops on v4, as GCC tunes for Intel's AVX-512 cores: the same code as -march=native gave there
        return [("v4", ["-march=x86-64-v4", "-mprefer-vector-width=256"]), ("v3", ["-march=x86-64-v3"]),
                ("base", ["-march=x86-64"])]
    return [("base", [])]


def source_hash() -> str:
    """What a built library is the product of: the sources, the flags and the levels (not the CPU)."""
    h = hashlib.sha256()
    for path in SOURCES:
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(" ".join(COMMON).encode() + repr(variants()).encode())
    return h.hexdigest()[:16]


def _run_all(commands: list[list[str]]) -> None:
    """Run the compiler commands side by side (one per CPU level); raise with the first failure's output."""
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for cmd in commands]
    failures = []
    for cmd, proc in zip(commands, procs, strict=True):
        _, err = proc.communicate()
        if proc.returncode != 0:
            failures.append(f"{cmd[0]} failed: {err.strip()[-2000:]}")
    if failures:
        raise RuntimeError(failures[0])


def compile_library(compiler: list[str], out: Path) -> Path:
    """Compile and link the library at ``out`` with ``compiler`` (a command, e.g. ``["cc"]``). The file appears
    atomically: a concurrent reader sees the old one or the new one, never a partial library."""
    out.parent.mkdir(parents=True, exist_ok=True)
    stamp = f'-DCOMAT_SOURCE_HASH="{source_hash()}"'
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".build-") as tmp:
        commands, objects = [], []
        for name, flags in variants():
            objects.append(str(Path(tmp) / f"token_step_{name}.o"))
            commands.append([*compiler, *COMMON, *flags, f"-DCOMAT_VARIANT={name}", stamp, "-c", str(SOURCES[0]),
                             "-o", objects[-1]])
        objects.append(str(Path(tmp) / "dispatch.o"))
        commands.append([*compiler, *COMMON, stamp, "-c", str(SOURCES[1]), "-o", objects[-1]])
        _run_all(commands)
        lib = Path(tmp) / out.name
        _run_all([[*compiler, "-shared", *objects, "-o", str(lib), "-lm"]])
        lib.replace(out)
    return out
