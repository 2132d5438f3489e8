"""Training throughput of COMAT: tokens/s of a full optimizer step at the paper's size.

One step is forward + backward + gradient clipping + AdamW, exactly as ``comat train`` runs it, on batch 256 of
9-step windows (T_p 5, current step, T_h 3) of a 2-agent team with 12-dim observations and 3-dim actions
(2-halfcheetah's shape), n_embd 128, 4 layers, 4 heads, 100 bins. tokens = batch x n_agents x block_size.
Measured for fp32 and bf16 (autocast) with 1 and 2 torch threads: warm-up steps, then the median of timed steps.

    python bench/train_throughput.py [--steps 3] [--warmup 1] [--out bench/results/train_throughput.json]
"""

from __future__ import annotations

import os

# Before torch starts OpenMP: spinning worker threads on a shared machine distort every timing.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from comat_core.config import ModelConfig, TrainConfig
from comat_core.model import COMAT
from comat_core.train import autocast, make_optimizer
from comat_core.windows import column_weights

REFERENCE_TOKENS_PER_S = 4200.0
"""The original Trajectory Transformer's training step of this size on the same kind of machine."""


def bench_config() -> ModelConfig:
    return ModelConfig(n_agents=2, obs_dim=12, act_dim=3, n_bins=100, context_len=5, horizon=3,
                       n_embd=128, n_layer=4, n_head=4, dropout=0.1, context="attention")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def time_steps(config: ModelConfig, precision: str, threads: int, batch: int, warmup: int, steps: int,
               seed: int = 0) -> list[float]:
    """Seconds of each timed optimizer step (after ``warmup`` untimed ones)."""
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    train_cfg = TrainConfig(batch_size=batch, precision=precision, max_steps=1)  # type: ignore[arg-type]
    model = COMAT(config).train()
    optimizer = make_optimizer(model, train_cfg)
    weights = column_weights(config)
    device = torch.device("cpu")
    tokens = torch.randint(0, config.n_bins, (batch, config.n_agents, config.block_size))  # (B, A, L)
    step_valid = torch.ones(batch, config.window_steps, dtype=torch.bool)  # (B, S)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        with autocast(train_cfg, device):
            _, loss = model(tokens, step_valid, weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
        optimizer.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return times


def run(args: argparse.Namespace) -> dict[str, Any]:
    config = bench_config()
    tokens_per_step = args.batch * config.n_agents * config.block_size
    rows = []
    for precision in args.precision:
        for threads in args.threads:
            times = time_steps(config, precision, threads, args.batch, args.warmup, args.steps)
            median = statistics.median(times)
            rows.append({
                "precision": precision,
                "threads": threads,
                "step_s_median": median,
                "step_s_all": times,
                "tokens_per_s": tokens_per_step / median,
                "vs_reference": tokens_per_step / median / REFERENCE_TOKENS_PER_S,
            })
            print(f"  {precision:>5} {threads:>3} thr  {median * 1000:8.0f} ms/step  "
                  f"{tokens_per_step / median:10,.0f} tok/s", flush=True)
    return {
        "benchmark": "train_throughput",
        "model_config": config.to_dict(),
        "batch_size": args.batch,
        "block_size": config.block_size,
        "tokens_per_step": tokens_per_step,
        "warmup": args.warmup,
        "steps": args.steps,
        "reference_tokens_per_s": REFERENCE_TOKENS_PER_S,
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version(), "torch": torch.__version__},
        "results": rows,
    }


def print_table(report: dict[str, Any]) -> None:
    m = report["machine"]
    print(f"\ntraining throughput, batch {report['batch_size']} x {report['model_config']['n_agents']} agents x "
          f"{report['block_size']} tokens ({m['cpu']}, {m['cores']} cores, torch {m['torch']})")
    print(f"{'precision':>9} {'threads':>7} {'ms/step':>9} {'tokens/s':>10} {'vs TT':>6}")
    for r in report["results"]:
        print(f"{r['precision']:>9} {r['threads']:>7} {r['step_s_median'] * 1000:>9.0f} {r['tokens_per_s']:>10,.0f} "
              f"{r['vs_reference']:>5.1f}x")
    print(f"(TT reference: {report['reference_tokens_per_s']:,.0f} tokens/s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per configuration (median reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps before timing")
    parser.add_argument("--batch", type=int, default=256, help="windows per step")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to try")
    parser.add_argument("--precision", nargs="+", choices=["fp32", "bf16"], default=["fp32", "bf16"])
    parser.add_argument("--out", type=Path, default=Path("bench/results/train_throughput.json"))
    args = parser.parse_args()
    report = run(args)
    print_table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
