"""What the benchmarks share: the plain matmul rate a step is set against, FLOP counts that include attention, and
how a benchmark writes its JSON.

``matmul_gflops`` times a plain (8192 x 128) @ (128 x 512) product on the current torch threads; a benchmark's
"ceiling" is its step's GFLOP/s as a share of that rate (measured on one thread, in the same run) times the
threads the step uses.

``count_flops`` counts with ``torch.utils.flop_counter.FlopCounterMode``, whose table has no entry for torch's
CPU flash attention (``_scaled_dot_product_flash_attention_for_cpu`` and its backward): without one, every
fused attention on the CPU would count 0. Here they count as torch counts the other SDPA kernels (forward: the
two products; backward: the recomputed scores and the four gradient products).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count


def matmul_gflops(dtype: torch.dtype, repeats: int = 20) -> float:
    a, b = torch.randn(8192, 128, dtype=dtype), torch.randn(128, 512, dtype=dtype)
    a @ b
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * 8192 * 128 * 512 * repeats / (time.perf_counter() - t) / 1e9


def _cpu_flash(query_shape: Any, key_shape: Any, value_shape: Any, *args: Any, **kwargs: Any) -> int:
    return int(sdpa_flop_count(query_shape, key_shape, value_shape))


def _cpu_flash_backward(grad_out_shape: Any, query_shape: Any, key_shape: Any, value_shape: Any, *args: Any,
                        **kwargs: Any) -> int:
    return int(sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape))


def flop_counter() -> FlopCounterMode:
    """A FlopCounterMode (no display) that also counts torch's CPU flash attention, forward and backward."""
    aten = torch.ops.aten
    return FlopCounterMode(display=False, custom_mapping={
        aten._scaled_dot_product_flash_attention_for_cpu: _cpu_flash,
        aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_flash_backward,
    })


def count_flops(fn: Callable[[], Any]) -> float:
    """FLOPs of the products (matrix products and attention) that ``fn()`` runs, forward and backward."""
    with flop_counter() as counter:
        fn()
    return float(counter.get_total_flops())


def write_json(path: Path, report: Any, indent: int = 1) -> None:
    """Write a benchmark's ``report`` as JSON to ``path`` (making its folder) and say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=indent) + "\n")
    print(f"wrote {path}")
