"""Native CPU kernels of the planner: a C library built when the package is installed, or on first use.

The beam search generates one token per row at a time; as torch ops every layer of that step is a handful of
dispatches and tiny batched products per beam. ``token_step.c``'s ``token_step`` runs one token's whole step for
every row in one call: the token and position embeddings, each block (layer norms, the qkv and output
projections, the incremental attention over the prefix, beam and expansion caches, the context aggregator's
attention, the MLP), the final norm and the decoder, with no allocation and the GIL released, so the agents of a
plan can be searched in parallel threads. ``token_run`` takes a step's observation tokens (each the argmax of
the logits before it) in one call, the rows a chunk at a time through all of them. The attention and
layer-norm entry points are exported on their own too, for the tests.

Where the library comes from, in order (:func:`load`; :func:`status` says which and why):

1. The installed library, ``_token_step<EXT_SUFFIX>`` beside this file, compiled by ``setup.py`` at install time
   (``pip install .`` or ``-e .``). It is used when it was built from these sources, and whatever its sources
   where no C compiler is at hand: it needs none at run time.
2. Otherwise (an edited checkout, or ``COMAT_KERNELS=build``) the same build at run time with ``$CC`` (default
   ``cc``) into ``$COMAT_KERNEL_CACHE`` (else ``$XDG_CACHE_HOME/comat/kernels`` or ``~/.cache/comat/kernels``),
   named by a hash of the sources and flags, so a second process loads it at once.
3. Where neither loads, or with ``COMAT_KERNELS=off``, :func:`load` returns None and the planner uses its
   pure-torch stepper (the same plans up to float rounding).

CPU dispatch. ``build.py`` compiles ``token_step.c`` once per CPU level (x86-64-v4 with AVX-512, v3 with AVX2 and
FMA, and the baseline; one level elsewhere) into the one library; ``dispatch.c`` reports which of them the running
CPU executes, and the binding calls the best (``COMAT_KERNEL_VARIANT=v3`` or ``base`` picks a lower one).

BLAS. The linear layers call two function pointers the binding passes in ``Model``: ``sgemm`` with the reference
BLAS Fortran interface (``sgemm_``, LP64: 32-bit integers, column-major, arguments by reference; Netlib BLAS
level 3), and, for bf16 models only, ``gemm_bf16`` with oneMKL's ``cblas_gemm_bf16bf16f32`` signature. By default
both come from the MKL that torch's CPU library carries, the BLAS torch's own linear layers run on, so the native
stepper's fp32 products are torch's; ``COMAT_BLAS=/path/to/libblas.so`` takes ``sgemm_`` from any LP64 BLAS
instead (OpenBLAS, ``libmkl_rt``; bf16 plans then need ``cblas_gemm_bf16bf16f32`` in the same library). A
provider is checked with a small product before use, so an ILP64 or broken library is refused, not called.

Interface. The C ``Model`` is mirrored below by hand, so the library is only called into once it reports the
interface version (``ABI``) and ``Model`` size this binding expects.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shlex
import shutil
import sysconfig
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from comat_core.planning.kernels import build

INSTALLED = Path(__file__).with_name("_token_step" + str(sysconfig.get_config_var("EXT_SUFFIX") or ".so"))
"""Where ``setup.py`` puts the library it compiles at install time."""
_lock = threading.Lock()
_state: dict[str, object] = {}

_p, _i, _f = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
_STEP_ARGS = [_i] * 6 + [_p] * 5 + [_i, _i] + [_p] * 3 + [_i, _i] + [_p] * 3 + [_i, _i, _i, _f]
_CONTEXT_ARGS = [_i] * 5 + [_p] * 5 + [_i, _i, _f]
_GATHER_ARGS = [_p, _p, _p] + [_i] * 13
_NORM_ARGS = [_i, _i, _i, _p, _p, _p, _p, _p, _f]
_TOKEN_ARGS = [_p] + [_i] * 7 + [_p]
_RUN_ARGS = [_p] + [_i] * 5 + [_p, _i]

ABI = 2  # COMAT_ABI in token_step.c: the entry points' arguments and the Model layout below
MAX_LAYERS = 64  # as in token_step.c
_layers = ctypes.c_void_p * MAX_LAYERS


class Model(ctypes.Structure):
    """The C ``Model`` of token_step.c: sizes, BLAS entry points and pointers to weights, caches, buffers."""

    _fields_ = [
        *((name, ctypes.c_int) for name in ("n_layer", "d", "heads", "vocab", "transition_dim", "bf16", "t0", "cap_p",
                                           "cap_b", "cap_e", "ctx_k", "acc_width")),
        ("eps", ctypes.c_float), ("scale", ctypes.c_float),
        *((name, ctypes.c_void_p) for name in ("sgemm", "gemm_bf16", "row_base", "tok_emb", "pos_emb")),
        *((name, _layers) for name in ("ln1_w", "ln1_b", "qkv_w", "qkv_b", "proj_w", "proj_b", "ln2_w", "ln2_b",
                                       "fc_w", "fc_b", "fc2_w", "fc2_b")),
        *((name, ctypes.c_void_p) for name in ("lnf_w", "lnf_b", "agg_ln_w", "agg_ln_b", "agg_qkv_w", "agg_qkv_b",
                                               "agg_proj_w", "agg_proj_b", "ck", "cv", "cbias", "dec_ln_w",
                                               "dec_ln_b", "dec_fc_w", "dec_fc_b", "head_w", "head_b")),
        ("pk", _layers), ("pv", _layers),
        ("pbias", ctypes.c_void_p), ("pos_bias", ctypes.c_void_p),
        *((name, _layers) for name in ("bk", "bv", "ek", "ev")),
        *((name, ctypes.c_void_p) for name in ("x", "h", "y", "qkv", "hidden", "acc", "logits")),
    ]


@dataclass(frozen=True)
class Kernels:
    """The loaded library's entry points (ctypes functions; each releases the GIL while it runs)."""

    step_attention: Callable[..., int]
    context_attention: Callable[..., int]
    gather: Callable[..., int]
    add_layer_norm: Callable[..., int]
    token_step: Callable[..., int]
    token_run: Callable[..., int]
    blas: tuple[int, int]
    """Addresses of ``sgemm_`` and ``cblas_gemm_bf16bf16f32`` (0 where the provider has none)."""
    path: Path
    variant: str
    """The CPU level whose code runs: 'v4', 'v3' or 'base'."""
    preferred: bool = True
    """Whether the planner takes the native stepper by default: at every level but x86-64's SSE2 baseline, and
    at the level ``COMAT_KERNEL_VARIANT`` asks for. On the baseline the 2-halfcheetah plan took 1.3x the time of
    the pure-torch stepper on one thread (``docs/planner.md``), so the planner plans in torch there unless asked
    (``Planner(native=True)``)."""


def cache_dir() -> Path:
    if os.environ.get("COMAT_KERNEL_CACHE"):
        return Path(os.environ["COMAT_KERNEL_CACHE"])
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "comat" / "kernels"


def _build(compiler: list[str]) -> Path:
    key = hashlib.sha256(f"{build.source_hash()}\0{shlex.join(compiler)}".encode()).hexdigest()[:16]
    out = cache_dir() / f"token_step-{key}.so"
    return out if out.exists() else build.compile_library(compiler, out)


def _sgemm_works(address: int) -> bool:
    """One 2 x 2 product through the reference interface: an ILP64 or broken ``sgemm_`` gives another answer."""
    ptr, ref = ctypes.POINTER, ctypes.byref
    fn = ctypes.CFUNCTYPE(None, ctypes.c_char_p, ctypes.c_char_p, *[ptr(ctypes.c_int)] * 3, ptr(ctypes.c_float),
                          ptr(ctypes.c_float), ptr(ctypes.c_int), ptr(ctypes.c_float), ptr(ctypes.c_int),
                          ptr(ctypes.c_float), ptr(ctypes.c_float), ptr(ctypes.c_int))(address)
    two, one, zero = ctypes.c_int(2), ctypes.c_float(1.0), ctypes.c_float(0.0)
    a, b, c = (ctypes.c_float * 4)(1, 2, 3, 4), (ctypes.c_float * 4)(5, 6, 7, 8), (ctypes.c_float * 4)()
    fn(b"N", b"N", ref(two), ref(two), ref(two), ref(one), a, ref(two), b, ref(two), ref(zero), c, ref(two))
    return list(c) == [23.0, 34.0, 31.0, 46.0]  # column-major [[1, 3], [2, 4]] @ [[5, 7], [6, 8]]


def _blas() -> tuple[int, int]:
    """``sgemm_`` and ``cblas_gemm_bf16bf16f32`` of ``$COMAT_BLAS``, else of the MKL in torch's CPU library."""
    if os.environ.get("COMAT_BLAS"):
        lib, where = ctypes.CDLL(os.environ["COMAT_BLAS"]), f"COMAT_BLAS={os.environ['COMAT_BLAS']}"
    else:
        import torch  # the library is loaded with torch; asking for it again gives the same handle

        lib, where = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so")), "torch's CPU library"
    addresses = [ctypes.cast(getattr(lib, name), ctypes.c_void_p).value or 0 if hasattr(lib, name) else 0
                 for name in ("sgemm_", "cblas_gemm_bf16bf16f32")]
    if not addresses[0]:
        raise OSError(f"{where} has no sgemm_")
    if not _sgemm_works(addresses[0]):
        raise OSError(f"the sgemm_ of {where} does not follow the LP64 reference interface")
    return addresses[0], addresses[1]


def _levels(lib: ctypes.CDLL) -> tuple[list[str], list[str]]:
    """The CPU levels the library holds, and those of them this CPU runs, best first."""
    lib.comat_cpu_runs.argtypes, lib.comat_cpu_runs.restype = [ctypes.c_char_p], ctypes.c_int
    held = [name for name, _ in build.variants() if hasattr(lib, f"comat_{name}_token_step")]
    return held, [name for name in held if lib.comat_cpu_runs(name.encode())]


def _variant(lib: ctypes.CDLL) -> str:
    """The best CPU level that this CPU runs and the library holds (or the one ``COMAT_KERNEL_VARIANT`` names)."""
    held, runs = _levels(lib)
    wanted = os.environ.get("COMAT_KERNEL_VARIANT")
    if wanted:
        if wanted not in runs:
            raise OSError(f"COMAT_KERNEL_VARIANT={wanted}: this CPU runs {', '.join(runs) or 'none'} of the "
                          f"library's levels {', '.join(held)}")
        return wanted
    if not runs:
        raise OSError(f"this CPU runs none of the library's levels ({', '.join(held) or 'none'})")
    return runs[0]


def _open(path: Path) -> Kernels:
    lib = ctypes.CDLL(str(path))
    variant = _variant(lib)
    for name in ("abi_version", "model_size"):
        fn = getattr(lib, f"comat_{variant}_{name}")
        fn.argtypes, fn.restype = [], ctypes.c_int
    abi, size = getattr(lib, f"comat_{variant}_abi_version")(), getattr(lib, f"comat_{variant}_model_size")()
    if abi != ABI or size != ctypes.sizeof(Model):
        raise OSError(f"{path.name} speaks interface {abi} with a {size}-byte Model; this binding expects "
                      f"interface {ABI} and {ctypes.sizeof(Model)} bytes")
    functions = {}
    for name, argtypes in (("step_attention", _STEP_ARGS), ("context_attention", _CONTEXT_ARGS),
                           ("gather", _GATHER_ARGS), ("add_layer_norm", _NORM_ARGS), ("token_step", _TOKEN_ARGS),
                           ("token_run", _RUN_ARGS)):
        fn = getattr(lib, f"comat_{variant}_{name}")
        fn.argtypes, fn.restype = argtypes, ctypes.c_int
        functions[name] = fn
    preferred = preferred_at(variant) or bool(os.environ.get("COMAT_KERNEL_VARIANT"))
    return Kernels(**functions, blas=_blas(), path=path, variant=variant, preferred=preferred)


def preferred_at(variant: str, machine: str | None = None) -> bool:
    """Whether the planner takes the library by default at this CPU level: everywhere but x86-64's SSE2 baseline,
    where it is slower than the torch stepper. On other architectures the baseline is the only level; it is taken
    there, not measured against torch."""
    levels = [name for name, _ in build.variants(machine)]
    return variant != "base" or len(levels) == 1


def built_from(path: Path) -> str:
    """The source hash a library reports (:func:`build.source_hash` of the sources it was compiled from)."""
    lib = ctypes.CDLL(str(path))
    lib.comat_source_hash.argtypes, lib.comat_source_hash.restype = [], ctypes.c_char_p
    return (lib.comat_source_hash() or b"").decode()


def _installed(compiler: list[str] | None) -> tuple[Kernels | None, str, bool]:
    """(kernels, why, final): the installed library when it matches these sources, or when there is no compiler
    to build them; ``final`` where building here could give nothing better (it is these sources, refused)."""
    if not INSTALLED.exists():
        return None, "no installed library", False
    try:
        current = built_from(INSTALLED) == build.source_hash()
    except (OSError, AttributeError) as exc:
        return None, f"installed library unreadable: {exc}", False
    if not current and compiler is not None:
        return None, "the installed library was built from other sources", False
    try:
        kernels = _open(INSTALLED)
    except OSError as exc:
        return None, f"installed library refused: {exc}", current
    note = "" if current else ", built from other sources (no C compiler here to rebuild them)"
    return kernels, f"loaded installed {INSTALLED.name} ({kernels.variant}{note})", True


def runnable() -> list[str]:
    """The CPU levels of the loaded library that this CPU runs, best first ([] where none loaded)."""
    kernels = load()
    if kernels is None:
        return []
    return _levels(ctypes.CDLL(str(kernels.path)))[1]


def load() -> Kernels | None:
    """The kernels, once per process: installed, else built here; None where neither loads (see :func:`status`)."""
    with _lock:
        if "kernels" in _state:
            return _state["kernels"]  # type: ignore[return-value]
        _state["kernels"], _state["reason"] = _load()
        return _state["kernels"]  # type: ignore[return-value]


def _load() -> tuple[Kernels | None, str]:
    mode = os.environ.get("COMAT_KERNELS", "auto").lower()
    if mode in ("0", "off", "false", "no"):
        return None, "disabled by COMAT_KERNELS"
    compiler = shlex.split(os.environ.get("CC") or "cc")
    if not compiler or shutil.which(compiler[0]) is None:
        have: list[str] | None = None
        missing = f"no C compiler ({os.environ.get('CC') or 'cc'!r} not found; set CC)"
    else:
        have, missing = compiler, ""
    why = "COMAT_KERNELS=build"
    if mode != "build":
        kernels, why, final = _installed(have)
        if kernels is not None or final:
            return kernels, why
    if have is None:
        return None, f"{why}; {missing}"
    try:
        kernels = _open(_build(have))
    except (OSError, RuntimeError) as exc:
        return None, f"{why}; build failed: {exc}"
    return kernels, f"loaded {kernels.path.name} ({kernels.variant}), built here: {why}"


def status() -> str:
    """Why :func:`load` gave what it gave ('loaded installed …', 'loaded … built here', 'disabled …', '… no C
    compiler …', '… build failed …')."""
    load()
    return str(_state["reason"])


def reset() -> None:
    """Forget the loaded state so that the next :func:`load` looks again (environment changes, tests)."""
    with _lock:
        _state.clear()
