"""Registry latency: publish, resolve + load, and a server's cached second load, for a 128-wide 4-layer model.

Usage: ``python bench/registry.py [--repeats 7] [--out bench/results/registry.json]``. Each figure is the
median over the repeats; every cold load uses a fresh ``Registry`` (empty model cache) on a fresh home.
"""

from __future__ import annotations

import os

# Before torch starts its OpenMP runtime: spinning threads on small shared machines distort small timings.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from comat_core.artifact import save_artifact
from comat_core.config import EnvSpec, ModelConfig
from comat_core.model import COMAT
from comat_core.registry import open_registry
from comat_core.tokenizer import Tokenizer

torch.set_num_threads(1)


def build_artifact(out: Path, seed: int) -> Path:
    """A 2-halfcheetah COMAT artifact, 128 wide, 4 layers, 4 heads, random weights."""
    spec = EnvSpec(name="2-halfcheetah", n_agents=2, obs_dim=12, act_dim=3)
    config = ModelConfig.for_env(spec, n_embd=128, n_layer=4, n_head=4)
    torch.manual_seed(seed)
    columns = np.random.default_rng(seed).standard_normal((4096, 2, config.transition_dim)).astype(np.float32)
    tokenizer = Tokenizer.fit(columns, obs_dim=12, act_dim=3, n_bins=config.n_bins)
    return save_artifact(out, COMAT(config), tokenizer, spec, metrics={"val_loss": 0.0})


def timed(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(work: Path, repeats: int) -> dict[str, list[float]]:
    """Seconds per repeat for each operation."""
    art = build_artifact(work / "artifact", seed=0)
    times: dict[str, list[float]] = {k: [] for k in ("publish", "republish", "resolve", "load", "cached")}
    for i in range(repeats):
        reg = open_registry(work / f"home{i}")
        times["publish"].append(timed(lambda reg=reg: reg.publish(art, "bench", aliases=["production"])))
        times["republish"].append(timed(lambda reg=reg: reg.publish(art, "bench")))
        fresh = open_registry(work / f"home{i}")  # what a newly started server sees: an empty cache
        times["resolve"].append(timed(lambda fresh=fresh: fresh.resolve("bench@production")))
        times["load"].append(timed(lambda fresh=fresh: fresh.load("bench@production")))
        times["cached"].append(timed(lambda fresh=fresh: fresh.load("bench@production")))
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path("bench/results/registry.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        times = measure(work, args.repeats)
        size = (work / "artifact" / "model.safetensors").stat().st_size
    labels = {
        "publish": "publish (new content)",
        "republish": "publish (identical content)",
        "resolve": "resolve name@alias",
        "load": "resolve + load (cold cache)",
        "cached": "resolve + load (cached)",
    }
    table = Table(
        title=f"registry, 128 wide x 4 layers, weights {size / 1e6:.1f} MB, median of {args.repeats}"
    )
    for col in ("operation", "median ms", "min ms", "max ms"):
        table.add_column(col, justify="left" if col == "operation" else "right")
    result: dict[str, Any] = {"weights_bytes": size, "repeats": args.repeats, "median_ms": {}, "all_ms": {}}
    for key, label in labels.items():
        ms = [t * 1e3 for t in times[key]]
        result["median_ms"][key] = statistics.median(ms)
        result["all_ms"][key] = ms
        table.add_row(label, f"{statistics.median(ms):.3f}", f"{min(ms):.3f}", f"{max(ms):.3f}")
    result["machine"] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
    }
    Console().print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
