"""What the machine can do fast: the CPU's model and flags, and the precision chosen from them.

bf16 pays only where the hardware multiplies it natively: a GPU, or a CPU with AMX (``amx_bf16``) or AVX-512
BF16 (``avx512_bf16``). Elsewhere bf16 is emulated and runs several times slower than fp32, so ``"auto"``
chooses fp32 there.

Attention is the exception: torch's CPU flash attention takes its fast bf16 path (packed operands for AMX
tiles) only where the CPU has AMX, so under bf16 autocast a CPU without AMX runs attention in fp32
(:func:`bf16_attention`): on an AVX-512 BF16 CPU without AMX the bf16 backward took three times the fp32 one.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path
from typing import Literal

import torch

Precision = Literal["auto", "fp32", "bf16"]
BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.lru_cache(maxsize=1)
def cpu_info() -> tuple[str, frozenset[str]]:
    """The CPU's model name and its flags (empty where /proc/cpuinfo is not readable)."""
    model, flags = platform.processor() or platform.machine(), frozenset[str]()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model in ("", platform.machine(), platform.processor()):
                model = value.strip()
            elif key.strip() in ("flags", "Features") and not flags:
                flags = frozenset(value.split())
    except OSError:
        pass
    return model, flags


def cpu_bf16() -> list[str]:
    """The flags that make bf16 fast on this CPU (empty: none)."""
    return [f for f in BF16_FLAGS if f in cpu_info()[1]]


def bf16_attention(device: torch.device | str = "cpu") -> bool:
    """Whether attention should run in bf16 when the rest of the model does: on a GPU, or on a CPU with AMX
    (``amx_bf16``), where torch's flash attention packs bf16 operands for AMX tiles; elsewhere its bf16 path is
    slower than fp32 (measured: the backward of a training step 3x), so attention runs in fp32 there."""
    if torch.device(device).type != "cpu":
        return True
    return "amx_bf16" in cpu_info()[1]


@functools.lru_cache(maxsize=1)
def l2_cache_bytes(default: int = 1 << 20) -> int:
    """The first CPU's level-2 cache in bytes (from sysfs; ``default`` where the system does not say)."""
    try:
        for index in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
            if (index / "level").read_text().strip() == "2":
                size = (index / "size").read_text().strip().upper()
                scale = {"K": 1 << 10, "M": 1 << 20}.get(size[-1:], 1)
                return int(size.rstrip("KM")) * scale
    except (OSError, ValueError):
        pass
    return default


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> Literal["fp32", "bf16"]:
    """``"auto"`` -> bf16 on a GPU or a CPU with bf16 hardware, fp32 elsewhere; other values pass through."""
    if precision in ("fp32", "bf16"):
        return precision  # type: ignore[return-value]
    if precision != "auto":
        raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
    if torch.device(device).type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_bf16() else "fp32"


def describe() -> str:
    """One line for benchmark headers: the CPU and what decided the precision."""
    model, _ = cpu_info()
    fast = cpu_bf16()
    flags = ", ".join(fast) if fast else "none"
    return f"{model}; bf16 hardware: {flags} -> auto precision {resolve_precision('auto')}"
