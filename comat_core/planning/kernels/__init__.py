"""Native CPU kernels of the planner, compiled on first use with the machine's C compiler.

The beam search generates one token per row at a time; as torch ops every layer of that step is a handful of
dispatches and tiny batched products per beam. ``token_step.c``'s ``comat_token_step`` runs one token's whole
step for every row in one call: the token and position embeddings, each block (layer norms, the qkv and output
projections, the incremental attention over the prefix, beam and expansion caches, the context aggregator's
attention, the MLP), the final norm and the decoder, with no allocation and the GIL released, so the agents of a
plan can be searched in parallel threads. Its linear layers call the BLAS that torch ships (MKL's ``sgemm_`` and,
for bf16, ``cblas_gemm_bf16bf16f32``, looked up in ``libtorch_cpu``); the attention and layer-norm entry points
are exported on their own too, for the tests. The C ``Model`` is mirrored below by hand, so a library is only
called into once it reports the interface version (``ABI``) and ``Model`` size this binding expects.

The library is built with ``$CC`` (default ``cc``) for this CPU (``-march=native``) into a cache directory
(``$COMAT_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/comat/kernels`` or ``~/.cache/comat/kernels``) named by a hash
of the source, the flags and the CPU, so a second process loads it at once. Where there is no compiler, or with
``COMAT_KERNELS=off``, :func:`load` returns None and the planner uses its pure-torch stepper (same results up to
float rounding); :func:`status` says why.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

_SOURCE = Path(__file__).with_name("token_step.c")
_FLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-fopenmp-simd", "-fno-math-errno", "-fPIC", "-shared",
          "-std=c11"]
_lock = threading.Lock()
_state: dict[str, object] = {}

_p, _i, _f = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
_STEP_ARGS = [_i] * 6 + [_p] * 5 + [_i, _i] + [_p] * 3 + [_i, _i] + [_p] * 3 + [_i, _i, _i, _f]
_CONTEXT_ARGS = [_i] * 5 + [_p] * 5 + [_i, _i, _f]
_GATHER_ARGS = [_p, _p, _p] + [_i] * 13
_NORM_ARGS = [_i, _i, _i, _p, _p, _p, _p, _p, _f]
_TOKEN_ARGS = [_p] + [_i] * 7 + [_p]

ABI = 1  # COMAT_ABI in token_step.c: the entry points' arguments and the Model layout below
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
    blas: tuple[int, int]
    """Addresses of torch's MKL ``sgemm_`` and ``cblas_gemm_bf16bf16f32``."""
    path: Path


def _cpu_id() -> str:
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor()
    lines = [ln for ln in info.splitlines() if ln.startswith(("model name", "flags"))]
    return "\n".join(sorted(set(lines)))


def cache_dir() -> Path:
    if os.environ.get("COMAT_KERNEL_CACHE"):
        return Path(os.environ["COMAT_KERNEL_CACHE"])
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "comat" / "kernels"


def _build(compiler: str) -> Path:
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(b"\0".join([source, " ".join(_FLAGS).encode(), compiler.encode(), _cpu_id().encode()]))
    out = cache_dir() / f"token_step-{key.hexdigest()[:16]}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        proc = subprocess.run([compiler, *_FLAGS, str(_SOURCE), "-o", tmp, "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} failed: {proc.stderr.strip()[-2000:]}")
        os.replace(tmp, out)  # atomic: a concurrent builder loads either file, never a partial one
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def _blas() -> tuple[int, int]:
    """The matrix products of the MKL that torch's CPU library carries (its own linear layers use them)."""
    import torch  # the library is loaded with torch; asking for it again gives the same handle

    lib = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
    names = ("sgemm_", "cblas_gemm_bf16bf16f32")
    try:
        addresses = [ctypes.cast(getattr(lib, name), ctypes.c_void_p).value for name in names]
    except AttributeError as exc:
        raise OSError(f"torch's CPU library has no {exc.args[0]}") from None
    return addresses[0] or 0, addresses[1] or 0


def _open(path: Path) -> Kernels:
    lib = ctypes.CDLL(str(path))
    for name in ("comat_abi_version", "comat_model_size"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = [], ctypes.c_int
    abi, size = lib.comat_abi_version(), lib.comat_model_size()
    if abi != ABI or size != ctypes.sizeof(Model):
        raise OSError(f"{path.name} speaks interface {abi} with a {size}-byte Model; this binding expects "
                      f"interface {ABI} and {ctypes.sizeof(Model)} bytes")
    functions = {}
    for name, argtypes in (("step_attention", _STEP_ARGS), ("context_attention", _CONTEXT_ARGS),
                           ("gather", _GATHER_ARGS), ("add_layer_norm", _NORM_ARGS), ("token_step", _TOKEN_ARGS)):
        fn = getattr(lib, f"comat_{name}")
        fn.argtypes, fn.restype = argtypes, ctypes.c_int
        functions[name] = fn
    return Kernels(**functions, blas=_blas(), path=path)


def load() -> Kernels | None:
    """The kernels, built if needed (once per process); None where they cannot be (see :func:`status`)."""
    with _lock:
        if "kernels" in _state:
            return _state["kernels"]  # type: ignore[return-value]
        kernels: Kernels | None = None
        if os.environ.get("COMAT_KERNELS", "auto").lower() in ("0", "off", "false", "no"):
            _state["reason"] = "disabled by COMAT_KERNELS"
        else:
            compiler = os.environ.get("CC", "cc")
            if shutil.which(compiler) is None:
                _state["reason"] = f"no C compiler ({compiler!r} not found; set CC)"
            else:
                try:
                    kernels = _open(_build(compiler))
                    _state["reason"] = f"loaded {kernels.path.name}"
                except (OSError, RuntimeError) as exc:
                    _state["reason"] = f"build failed: {exc}"
        _state["kernels"] = kernels
        return kernels


def status() -> str:
    """Why :func:`load` gave what it gave ('loaded …', 'disabled …', 'no C compiler …', 'build failed …')."""
    load()
    return str(_state["reason"])


def reset() -> None:
    """Forget the loaded state so that the next :func:`load` looks again (environment changes, tests)."""
    with _lock:
        _state.clear()
