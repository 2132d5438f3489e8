"""Training throughput of COMAT: tokens/s of a full optimizer step at the paper's size.

One step is forward + backward + gradient clipping + AdamW, exactly as ``comat train`` runs it, on batch 256 of
9-step windows (T_p 5, current step, T_h 3) of a 2-agent team with 12-dim observations and 3-dim actions
(2-halfcheetah's shape), n_embd 128, 4 layers, 4 heads, 100 bins. tokens = batch x n_agents x block_size.
Measured for fp32 and bf16 (autocast) with 1 and 2 torch threads: warm-up steps, then the median of timed steps.

With ``--tt-dir`` (a checkout of jannerm/trajectory-transformer beside the project, never part of it) the
Trajectory Transformer's own GPT training step is timed in the same run on the same shape: one sequence per
agent window (batch x agents sequences of block_size - 1 input tokens, 17 columns, 100 bins, n_embd 128,
4 layers, 4 heads, its dropout 0.1 and action weight 5), forward + backward + clipping + AdamW, fp32.

    python bench/train_throughput.py [--steps 3] [--warmup 1] [--tt-dir ../tt] [--out FILE.json]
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
from comat_core.hardware import cpu_bf16, cpu_info, describe, resolve_precision
from comat_core.model import COMAT
from comat_core.training.train import autocast, make_optimizer
from comat_core.training.windows import column_weights


def bench_config(dropout: float = 0.1) -> ModelConfig:
    return ModelConfig(n_agents=2, obs_dim=12, act_dim=3, n_bins=100, context_len=5, horizon=3,
                       n_embd=128, n_layer=4, n_head=4, dropout=dropout, context="attention")


def time_tt_steps(tt_dir: Path, config: ModelConfig, threads: int, batch: int, warmup: int, steps: int,
                  seed: int = 0) -> list[float]:
    """Seconds of each timed training step of the Trajectory Transformer's GPT on the same windows."""
    from types import SimpleNamespace

    import trajectory_transformer  # bench/, beside this script

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    length = config.block_size - 1
    model = trajectory_transformer.gpt(tt_dir, config, dropout=0.1).train()
    optimizer = model.configure_optimizers(SimpleNamespace(weight_decay=0.1, learning_rate=6e-4, betas=(0.9, 0.95)))
    rows = batch * config.n_agents
    seq = torch.randint(0, config.n_bins, (rows, config.block_size))
    x, y = seq[:, :-1].contiguous(), seq[:, 1:].contiguous()  # as its DataLoader hands them over
    mask = torch.ones(rows, length)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        _, loss = model(x, y, mask)
        model.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return times


def time_steps(config: ModelConfig, precision: str, threads: int, batch: int, warmup: int, steps: int,
               seed: int = 0) -> list[float]:
    """Seconds of each timed optimizer step (after ``warmup`` untimed ones), as ``comat train`` runs it."""
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    train_cfg = TrainConfig(batch_size=batch, precision=precision, max_steps=1)  # type: ignore[arg-type]
    model = COMAT(config).train()
    optimizer = make_optimizer(model, train_cfg)
    weights = column_weights(config, action=5.0)
    device = torch.device("cpu")
    tokens = torch.randint(0, config.n_bins, (batch, config.n_agents, config.block_size))  # (B, A, L)
    step_valid = torch.ones(batch, config.window_steps, dtype=torch.bool)  # (B, S)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        with autocast(train_cfg, device):
            _, loss = model(tokens, step_valid, weights, all_logits=False)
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
    rows: list[dict[str, Any]] = []

    def add(name: str, precision: str, dropout: float | None, threads: int, times: list[float]) -> None:
        median = statistics.median(times)
        rows.append({"model": name, "precision": precision, "dropout": dropout, "threads": threads,
                     "step_s_median": median, "step_s_all": times, "tokens_per_s": tokens_per_step / median})
        print(f"  {name:<6} {precision:>5} drop {dropout if dropout is not None else '-':<4} {threads:>2} thr "
              f"{median * 1000:8.0f} ms/step {tokens_per_step / median:10,.0f} tok/s", flush=True)

    for threads in args.threads:
        if args.tt_dir is not None:
            add("TT", "fp32", 0.1, threads, time_tt_steps(args.tt_dir, config, threads, args.batch, args.warmup,
                                                          args.steps))
        for dropout in args.dropout:
            for precision in args.precision:
                times = time_steps(bench_config(dropout), resolve_precision(precision), threads, args.batch,
                                   args.warmup, args.steps)
                add("COMAT", resolve_precision(precision), dropout, threads, times)
    for row in rows:
        tt = [r for r in rows if r["model"] == "TT" and r["threads"] == row["threads"]]
        row["vs_tt"] = row["tokens_per_s"] / tt[0]["tokens_per_s"] if tt else None
    model, flags = cpu_info()
    return {
        "benchmark": "train_throughput",
        "model_config": config.to_dict(),
        "batch_size": args.batch,
        "block_size": config.block_size,
        "tokens_per_step": tokens_per_step,
        "warmup": args.warmup,
        "steps": args.steps,
        "machine": {"cpu": model, "bf16_flags": cpu_bf16(), "auto_precision": resolve_precision("auto"),
                    "avx512f": "avx512f" in flags, "cores": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version(), "torch": torch.__version__},
        "results": rows,
    }


def print_table(report: dict[str, Any]) -> None:
    m = report["machine"]
    print(f"\ntraining throughput, batch {report['batch_size']} x {report['model_config']['n_agents']} agents x "
          f"{report['block_size']} tokens, n_embd 128, 4 layers, T_p 5, T_h 3 ({m['cpu']}, {m['cores']} cores, "
          f"bf16 hardware: {', '.join(m['bf16_flags']) or 'none'}, auto precision {m['auto_precision']}, "
          f"torch {m['torch']})")
    print(f"{'model':<6} {'precision':>9} {'dropout':>7} {'threads':>7} {'ms/step':>9} {'tokens/s':>10} {'vs TT':>6}")
    for r in report["results"]:
        vs = f"{r['vs_tt']:>5.2f}x" if r["vs_tt"] is not None else f"{'-':>6}"
        drop = "-" if r["dropout"] is None else f"{r['dropout']:g}"
        print(f"{r['model']:<6} {r['precision']:>9} {drop:>7} {r['threads']:>7} {r['step_s_median'] * 1000:>9.0f} "
              f"{r['tokens_per_s']:>10,.0f} {vs}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per configuration (median reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps before timing")
    parser.add_argument("--batch", type=int, default=256, help="windows per step")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to try")
    parser.add_argument("--precision", nargs="+", choices=["auto", "fp32", "bf16"], default=["fp32", "bf16"])
    parser.add_argument("--dropout", type=float, nargs="+", default=[0.1, 0.0], help="dropout rates to try")
    parser.add_argument("--tt-dir", type=Path, default=None,
                        help="a checkout of jannerm/trajectory-transformer: time its GPT's step in the same run")
    parser.add_argument("--out", type=Path, default=Path("bench/results/train_throughput.json"))
    args = parser.parse_args()
    print(describe())
    report = run(args)
    print_table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
