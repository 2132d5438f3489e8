"""Planning latency of COMAT's beam search: median and p90 ms per joint plan, against the naive reference.

Random weights (latency does not depend on training), n_embd 128, 4 layers, 4 heads, 100 bins, T_p 5, T_h 3,
beam 64, n_expand 2, for 2-halfcheetah's shape (2 agents, 12-dim obs, 3-dim actions) and 4-ant's (4, 42, 2),
fp32 and bf16, 1 and 2 threads. Also: achieved GFLOP/s of the planner (FLOPs counted by torch's
FlopCounterMode) against a plain (8192x128)@(128x512) matmul measured in the same run.

    python bench/plan_latency.py [--repeats 7] [--naive-repeats 1] [--skip-naive] [--naive-shapes ...]
                                 [--shapes ...] [--out FILE]

Rows "1x2 beam-2-workers": torch at 1 thread, the agents searched in 2 threads (Planner(workers=2)).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from comat_core.artifact import LoadedModel
from comat_core.config import EnvSpec, ModelConfig
from comat_core.model import COMAT
from comat_core.planner import Planner, PlannerConfig
from comat_core.request import AgentState
from comat_core.tokenizer import Tokenizer

SHAPES = {"2-halfcheetah": (2, 12, 3), "4-ant": (4, 42, 2)}


def make(shape: tuple[int, int, int], workers: int = 1) -> tuple[Planner, list[AgentState]]:
    n_agents, obs_dim, act_dim = shape
    torch.manual_seed(0)
    spec = EnvSpec(name="bench", n_agents=n_agents, obs_dim=obs_dim, act_dim=act_dim)
    cfg = ModelConfig.for_env(spec, dropout=0.0)
    rng = np.random.default_rng(0)
    tok = Tokenizer.fit(rng.normal(size=(2000, n_agents, cfg.transition_dim)), obs_dim, act_dim, cfg.n_bins)
    agents = [
        AgentState(
            rng.normal(size=obs_dim),
            rng.normal(size=(5, obs_dim)),
            rng.uniform(-1, 1, (5, act_dim)),
            rng.normal(size=5),
        )
        for _ in range(n_agents)
    ]
    return Planner(LoadedModel(COMAT(cfg).eval(), tok, spec, {}), workers=workers), agents


def time_plans(planner: Planner, agents: list[AgentState], cfg: PlannerConfig, repeats: int) -> list[float]:
    planner.plan([agents], cfg)  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        planner.plan([agents], cfg)
        out.append((time.perf_counter() - t) * 1e3)
    return out


def matmul_gflops(dtype: torch.dtype, repeats: int = 20) -> float:
    a, b = torch.randn(8192, 128, dtype=dtype), torch.randn(128, 512, dtype=dtype)
    a @ b
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * 8192 * 128 * 512 * repeats / (time.perf_counter() - t) / 1e9


def plan_flops(planner: Planner, agents: list[AgentState], cfg: PlannerConfig) -> float:
    with FlopCounterMode(display=False) as counter:
        planner.plan([agents], cfg)
    return float(counter.get_total_flops())


def summary(ms: list[float]) -> dict[str, float]:
    return {"median_ms": statistics.median(ms), "p90_ms": float(np.percentile(ms, 90)), "runs": len(ms)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--naive-repeats", type=int, default=1)
    p.add_argument("--skip-naive", action="store_true")
    p.add_argument("--naive-shapes", nargs="+", default=["2-halfcheetah"], choices=list(SHAPES),
                   help="shapes to time the naive reference on (4-ant's takes tens of minutes here)")
    p.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    p.add_argument("--out", type=Path, default=Path("bench/results/plan_latency.json"))
    args = p.parse_args()
    results: dict[str, object] = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "load_average_at_start": os.getloadavg(),
        "rows": [],
    }
    rows: list[dict[str, object]] = results["rows"]  # type: ignore[assignment]
    for name in args.shapes:
        shape = SHAPES[name]
        planner, agents = make(shape)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            mm = {"fp32": matmul_gflops(torch.float32), "bf16": matmul_gflops(torch.bfloat16)}
            for precision in ("fp32", "bf16"):
                cfg = PlannerConfig(seed=0, precision=precision)  # type: ignore[arg-type]
                stats = summary(time_plans(planner, agents, cfg, args.repeats))
                flops = plan_flops(planner, agents, cfg)
                row = {
                    "shape": name,
                    "threads": threads,
                    "precision": precision,
                    "mode": "beam",
                    **stats,
                    "gflop_per_plan": flops / 1e9,
                    "gflops": flops / 1e9 / (stats["median_ms"] / 1e3),
                    "matmul_gflops": mm[precision],
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
            if threads == 2 and not args.skip_naive and name in args.naive_shapes:
                cfg = PlannerConfig(seed=0, mode="naive")
                naive = summary(time_plans(planner, agents, cfg, args.naive_repeats))
                beam = next(r for r in rows if r["shape"] == name and r["threads"] == 2 and r["precision"] == "fp32")
                row = {
                    "shape": name,
                    "threads": 2,
                    "precision": "fp32",
                    "mode": "naive",
                    **naive,
                    "speedup_of_cached": naive["median_ms"] / float(beam["median_ms"]),
                }  # type: ignore[arg-type]
                rows.append(row)
                print(json.dumps(row), flush=True)
        # Both cores for one plan without intra-op threads: the agents searched in 2 threads of 1 torch thread.
        torch.set_num_threads(1)
        parallel, _ = make(shape, workers=2)
        for precision in ("fp32", "bf16"):
            cfg = PlannerConfig(seed=0, precision=precision)  # type: ignore[arg-type]
            row = {"shape": name, "threads": "1x2", "precision": precision, "mode": "beam-2-workers",
                   **summary(time_plans(parallel, agents, cfg, args.repeats))}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(
        f"\n{'shape':15} {'thr':>3} {'prec':>5} {'mode':>14} {'median ms':>10} {'p90 ms':>9} "
        f"{'GFLOP/s':>8} {'mm GFLOP/s':>10}"
    )
    for r in rows:
        print(
            f"{r['shape']:15} {r['threads']:>3} {r['precision']:>5} {r['mode']:>14} {r['median_ms']:>10.1f} "
            f"{r['p90_ms']:>9.1f} {r.get('gflops', float('nan')):>8.1f} {r.get('matmul_gflops', float('nan')):>10.1f}"
        )
    results["load_average_at_end"] = os.getloadavg()
    print(f"load average (1, 5, 15 min): start {results['load_average_at_start']}, end {os.getloadavg()}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
