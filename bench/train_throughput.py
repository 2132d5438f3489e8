"""Training throughput of COMAT: tokens/s of a full optimizer step at the paper's size.

One step is forward + backward + gradient clipping + AdamW, exactly as ``comat train`` runs it, on batch 256 of
9-step windows (T_p 5, current step, T_h 3) of a 2-agent team with 12-dim observations and 3-dim actions
(2-halfcheetah's shape), n_embd 128, 4 layers, 4 heads, 100 bins (``--shapes paper``), and on the CPU recipe's
shape (``--shapes cpu``: ``comat train --preset cpu``'s model, n_embd 64, 2 layers, T_p 3, T_h 2, at its batch of
64 windows, or ``--batch`` where smaller). tokens = batch x n_agents x block_size. Measured for fp32 and bf16
(autocast) with 1 and 2 torch threads, dropout 0.1 and 0, and with dropout > 0 for each ``--dropout-impl``:
``fast`` (``comat_core.model.dropout``, the project's default) and ``torch`` (``nn.Dropout``'s masks and SDPA's
own dropout). Every configuration of a shape and thread count builds its model first; then one warm-up step
each and ``--steps`` timed steps taken in turn (one step of each configuration, then the next round), so that
a shared machine's slow minutes fall on all of them alike; medians are reported.

Beside tokens/s: the step's GFLOP (forward and backward of every matrix product and of the attention, as
``torch.utils.flop_counter`` counts them, with torch's CPU flash attention counted as its other SDPA kernels
are: ``bench/_common.py``; the same count for every configuration of a shape, AdamW and elementwise work not
included), GFLOP/s, and "ceiling": that rate as a share of a plain fp32 (8192 x 128) @ (128 x 512) matmul's
rate on one thread (measured once a round between the steps; the median), times the step's threads. With
dropout > 0, "drop share" is dropout's part of the step: (t_drop - t_nodrop) / t_drop of the medians, against the
dropout-0 row of the same shape, threads and precision; "paired" is the median of the same ratio taken round by
round, each step against the dropout-0 step of its own round. ``--profile N`` ends with a torch.profiler table
(the top N ops by self CPU time) of one step of the paper's shape, fast dropout 0.1, fp32, one thread.

With ``--tt-dir`` (a checkout of jannerm/trajectory-transformer beside the project, never part of it) the
Trajectory Transformer's own GPT training step is timed in the same run on the same shape: one sequence per
agent window (batch x agents sequences of block_size - 1 input tokens, 17 columns, 100 bins, n_embd 128,
4 layers, 4 heads, its dropout 0.1 and action weight 5), forward + backward + clipping + AdamW, fp32.

    python bench/train_throughput.py [--steps 3] [--warmup 1] [--shapes paper cpu] [--precision fp32]
                                     [--dropout 0.1 0] [--dropout-impl fast torch] [--profile 15]
                                     [--tt-dir ../tt] [--out FILE.json]
"""

from __future__ import annotations

import os

# Before torch starts OpenMP: spinning worker threads on a shared machine distort every timing.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from _common import count_flops, matmul_gflops, write_json  # bench/, beside this script

from comat_core import tiny
from comat_core.config import ModelConfig, TrainConfig
from comat_core.hardware import cpu_bf16, cpu_info, describe, resolve_precision
from comat_core.model import COMAT
from comat_core.model.dropout import IMPLEMENTATIONS, use_implementation
from comat_core.training.recipes import RECIPES
from comat_core.training.train import autocast, make_optimizer
from comat_core.training.windows import column_weights


def bench_config(dropout: float = 0.1) -> ModelConfig:
    return ModelConfig(n_agents=2, obs_dim=12, act_dim=3, n_bins=100, context_len=5, horizon=3,
                       n_embd=128, n_layer=4, n_head=4, dropout=dropout, context="attention")


def cpu_config(dropout: float = 0.0) -> ModelConfig:
    """The CPU recipe's model (``comat train --preset cpu``) on the same 2-halfcheetah shape."""
    return bench_config(dropout).replace(**{**RECIPES["cpu"].model, "dropout": dropout})


SHAPES = {"paper": bench_config, "cpu": cpu_config}
"""Model shapes by name: config(dropout) -> ModelConfig."""


def shape_batch(shape: str, batch: int) -> int:
    """Windows per step: ``--batch`` for the paper's shape; the CPU recipe's 64 (or ``--batch`` if smaller)."""
    return batch if shape == "paper" else min(batch, int(RECIPES["cpu"].train["batch_size"]))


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


class Stepper:
    """One configuration's model, optimizer and batch; ``step()`` takes one optimizer step as ``comat train`` runs
    it and returns its seconds."""

    def __init__(self, config: ModelConfig, precision: str, batch: int, impl: str = "fast", seed: int = 0,
                 action_weight: float = 5.0) -> None:
        torch.manual_seed(seed)
        self.config, self.impl = config, impl
        self.train_cfg = TrainConfig(batch_size=batch, precision=precision, max_steps=1)  # type: ignore[arg-type]
        self.model = COMAT(config).train()
        self.optimizer = make_optimizer(self.model, self.train_cfg)
        self.weights = column_weights(config, action=action_weight)
        self.tokens = torch.randint(0, config.n_bins, (batch, config.n_agents, config.block_size))  # (B, A, L)
        self.step_valid = torch.ones(batch, config.window_steps, dtype=torch.bool)  # (B, S)

    def forward_backward(self) -> None:
        with use_implementation(self.impl), autocast(self.train_cfg, torch.device("cpu")):
            _, loss = self.model(self.tokens, self.step_valid, self.weights, all_logits=False)
        self.optimizer.zero_grad(set_to_none=True)
        with use_implementation(self.impl):
            loss.backward()

    def step(self) -> float:
        t0 = time.perf_counter()
        self.forward_backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.train_cfg.grad_clip)
        self.optimizer.step()
        return time.perf_counter() - t0


def time_steps(config: ModelConfig, precision: str, threads: int, batch: int, warmup: int, steps: int,
               seed: int = 0, impl: str = "fast") -> list[float]:
    """Seconds of each timed optimizer step (after ``warmup`` untimed ones), as ``comat train`` runs it."""
    torch.set_num_threads(threads)
    stepper = Stepper(config, precision, batch, impl, seed)
    times = [stepper.step() for _ in range(warmup + steps)]
    return times[warmup:]


def step_flops(config: ModelConfig, batch: int) -> float:
    """FLOPs of one step's forward and backward products (``bench/_common.py``), counted with dropout 0."""
    stepper = Stepper(config.replace(dropout=0.0), "fp32", batch)
    return count_flops(stepper.forward_backward)


def profile_step(config: ModelConfig, batch: int, top: int) -> list[dict[str, Any]]:
    """Top ``top`` ops by self CPU time of one fp32 step (after a warm-up one) on one thread, fast dropout."""
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(1)
    stepper = Stepper(config, "fp32", batch, "fast")
    stepper.step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        wall = stepper.step()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    print(f"\nprofile: one fp32 step, dropout {config.dropout:g} (fast), batch {batch}, 1 thread: "
          f"{wall * 1000:,.0f} ms (under the profiler)")
    print(f"{'op':<48} {'self ms':>9} {'share':>6} {'calls':>6}")
    out = []
    for e in events[:top]:
        share = e.self_cpu_time_total / total
        out.append({"op": e.key, "self_ms": e.self_cpu_time_total / 1000, "share": share, "calls": e.count})
        print(f"{e.key[:48]:<48} {e.self_cpu_time_total / 1000:>9,.0f} {100 * share:>5.1f}% {e.count:>6}")
    return out


def configurations(args: argparse.Namespace) -> list[tuple[float, str, str]]:
    """(dropout, precision, dropout implementation) of every COMAT row of a shape and thread count."""
    out = []
    for dropout in args.dropout:
        for precision in args.precision:
            for impl in (args.dropout_impl if dropout > 0 else ["-"]):
                out.append((dropout, resolve_precision(precision), impl))
    return out


def time_in_turn(args: argparse.Namespace, shape: str, threads: int,
                 confs: list[tuple[float, str, str]]) -> tuple[list[list[float]], list[float]]:
    """Seconds of each timed step of every configuration: all models built first, then one step of each in
    turn, round after round (``args.warmup`` untimed rounds first); and the plain fp32 matmul's rate on one
    thread, measured once a round between the steps."""
    torch.set_num_threads(threads)
    batch = shape_batch(shape, args.batch)
    steppers = [Stepper(SHAPES[shape](dropout), precision, batch, impl if dropout > 0 else "fast")
                for dropout, precision, impl in confs]
    times: list[list[float]] = [[] for _ in confs]
    rates = []
    for i in range(args.warmup + args.steps):
        for stepper, record in zip(steppers, times, strict=True):
            seconds = stepper.step()
            if i >= args.warmup:
                record.append(seconds)
        torch.set_num_threads(1)
        rates.append(matmul_gflops(torch.float32))
        torch.set_num_threads(threads)
    return times, rates


def run(args: argparse.Namespace) -> dict[str, Any]:
    config = bench_config()
    rows: list[dict[str, Any]] = []
    shapes: dict[str, dict[str, Any]] = {}
    for shape in args.shapes:
        cfg = SHAPES[shape](0.0)
        batch = shape_batch(shape, args.batch)
        torch.set_num_threads(1)
        shapes[shape] = {"model_config": cfg.to_dict(), "batch_size": batch, "block_size": cfg.block_size,
                         "tokens_per_step": batch * cfg.n_agents * cfg.block_size,
                         "gflop_per_step": step_flops(cfg, batch) / 1e9}
    print("shapes: " + "; ".join(f"{name} {s['batch_size']} x {s['model_config']['n_agents']} x {s['block_size']} "
                                 f"tokens, {s['gflop_per_step']:.1f} GFLOP a step" for name, s in shapes.items()))

    def add(name: str, shape: str, precision: str, dropout: float | None, impl: str | None, threads: int,
            times: list[float], mm: float, run_id: int = 0) -> None:
        info = shapes.get(shape, shapes.get("paper", {}))
        median = statistics.median(times)
        tokens_per_step = (info["tokens_per_step"] if name == "COMAT"
                           else args.batch * config.n_agents * config.block_size)
        row: dict[str, Any] = {"model": name, "shape": shape, "precision": precision, "dropout": dropout,
                               "dropout_impl": impl, "threads": threads, "batch_size": info.get("batch_size"),
                               "tokens_per_step": tokens_per_step, "step_s_median": median, "step_s_all": times,
                               "tokens_per_s": tokens_per_step / median, "matmul_gflops_1_thread": mm,
                               "run": run_id}
        if name == "COMAT":
            gflops = info["gflop_per_step"] / median
            row.update(gflop_per_step=info["gflop_per_step"], gflops=gflops, ceiling_fraction=gflops / (mm * threads))
        rows.append(row)
        print(f"  {name:<6} {shape:<6} {precision:>5} drop {dropout if dropout is not None else '-':<4} "
              f"{impl or '-':<5} {threads:>2} thr {median * 1000:8.0f} ms/step {tokens_per_step / median:10,.0f} tok/s",
              flush=True)

    for shape in args.shapes:
        for threads in args.threads:
            confs = configurations(args)
            timed, rates = time_in_turn(args, shape, threads, confs)
            mm = statistics.median(rates)
            run_id = len({(r["shape"], r["threads"]) for r in rows})
            if args.tt_dir is not None and shape == "paper":
                add("TT", shape, "fp32", 0.1, None, threads,
                    time_tt_steps(args.tt_dir, config, threads, args.batch, args.warmup, args.steps), mm, run_id)
            for (dropout, precision, impl), record in zip(confs, timed, strict=True):
                add("COMAT", shape, precision, dropout, None if impl == "-" else impl, threads, record, mm, run_id)
    for row in rows:
        tt = [r for r in rows if r["model"] == "TT" and r["threads"] == row["threads"]]
        row["vs_tt"] = row["tokens_per_s"] / tt[0]["tokens_per_s"] if tt and row["shape"] == "paper" else None
        base = [r for r in rows if r["model"] == "COMAT" and r["dropout"] == 0 and r["shape"] == row["shape"]
                and r["threads"] == row["threads"] and r["precision"] == row["precision"]]
        row["dropout_share"] = row["dropout_share_paired"] = None
        if row["model"] == "COMAT" and row["dropout"] and base:
            row["dropout_share"] = (row["step_s_median"] - base[0]["step_s_median"]) / row["step_s_median"]
            # the same, step by step against the dropout-0 step of the same round, then the median
            row["dropout_share_paired"] = statistics.median(
                (t - t0) / t for t, t0 in zip(row["step_s_all"], base[0]["step_s_all"], strict=True))
    report_profile = None
    if args.profile:
        report_profile = profile_step(SHAPES["paper"](0.1), args.batch, args.profile)
    model, flags = cpu_info()
    paper = shapes.get("paper", {})
    return {
        "benchmark": "train_throughput",
        "model_config": config.to_dict(),
        "batch_size": args.batch,
        "block_size": config.block_size,
        "tokens_per_step": args.batch * config.n_agents * config.block_size,
        "gflop_per_step": paper.get("gflop_per_step"),
        "shapes": shapes,
        "warmup": args.warmup,
        "steps": args.steps,
        "machine": {"cpu": model, "bf16_flags": cpu_bf16(), "auto_precision": resolve_precision("auto"),
                    "avx512f": "avx512f" in flags, "cores": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version(), "torch": torch.__version__,
                    "load_average_at_end": os.getloadavg()},
        "results": rows,
        "profile": report_profile,
    }


def print_table(report: dict[str, Any]) -> None:
    m = report["machine"]
    print(f"\ntraining throughput ({m['cpu']}, {m['cores']} cores, bf16 hardware: "
          f"{', '.join(m['bf16_flags']) or 'none'}, auto precision {m['auto_precision']}, torch {m['torch']}); "
          "shapes: " + "; ".join(f"{name}: batch {s['batch_size']} x {s['model_config']['n_agents']} agents x "
                                 f"{s['block_size']} tokens, n_embd {s['model_config']['n_embd']}, "
                                 f"{s['model_config']['n_layer']} layers, {s['gflop_per_step']:.1f} GFLOP a step"
                                 for name, s in report["shapes"].items()))
    print(f"{'model':<6} {'shape':<6} {'precision':>9} {'dropout':>7} {'impl':>5} {'threads':>7} {'ms/step':>9} "
          f"{'tokens/s':>10} {'GFLOP/s':>8} {'ceiling':>8} {'drop share':>10} {'paired':>6} {'vs TT':>6}")
    for r in report["results"]:
        vs = f"{r['vs_tt']:>5.2f}x" if r["vs_tt"] is not None else f"{'-':>6}"
        drop = "-" if r["dropout"] is None else f"{r['dropout']:g}"
        share = (f"{100 * r['dropout_share']:>9.0f}% {100 * r['dropout_share_paired']:>5.0f}%"
                 if r["dropout_share"] is not None else f"{'-':>10} {'-':>6}")
        gflops = f"{r['gflops']:>8.1f} {100 * r['ceiling_fraction']:>7.0f}%" if "gflops" in r else f"{'-':>8} {'-':>8}"
        print(f"{r['model']:<6} {r['shape']:<6} {r['precision']:>9} {drop:>7} {r['dropout_impl'] or '-':>5} "
              f"{r['threads']:>7} {r['step_s_median'] * 1000:>9.0f} {r['tokens_per_s']:>10,.0f} {gflops} {share} {vs}")
    print("plain fp32 matmul, 1 thread, this run: " + ", ".join(
        f"{r:.0f}" for r in sorted({round(x["matmul_gflops_1_thread"], 1) for x in report["results"]})) + " GFLOP/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per configuration (median reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps before timing")
    parser.add_argument("--batch", type=int, default=256, help="windows per step")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to try")
    parser.add_argument("--precision", nargs="+", choices=["auto", "fp32", "bf16"], default=["fp32", "bf16"])
    parser.add_argument("--dropout", type=float, nargs="+", default=[0.1, 0.0], help="dropout rates to try")
    parser.add_argument("--dropout-impl", nargs="+", choices=list(IMPLEMENTATIONS), default=list(IMPLEMENTATIONS),
                        help="dropout implementations to time where dropout > 0 (fast: the project's default)")
    parser.add_argument("--shapes", nargs="+", choices=list(SHAPES), default=list(SHAPES),
                        help="paper: the paper's model at --batch; cpu: the CPU recipe's at its batch of 64")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="end with the top N ops (self CPU time) of one paper-shape step, fast dropout 0.1")
    parser.add_argument("--tt-dir", type=Path, default=None,
                        help="a checkout of jannerm/trajectory-transformer: time its GPT's step in the same run")
    parser.add_argument("--out", type=Path, default=Path("bench/results/train_throughput.json"))
    args = tiny.shrink(parser.parse_args(), "bench/train_throughput.py")
    print(describe())
    report = run(args)
    print_table(report)
    write_json(args.out, report)


if __name__ == "__main__":
    main()
