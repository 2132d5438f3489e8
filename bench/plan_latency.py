"""Planning latency of COMAT's beam search: median and p90 ms per joint plan, against the naive reference.

Random weights (latency does not depend on training), n_embd 128, 4 layers, 4 heads, 100 bins, T_p 5, T_h 3,
beam 64, n_expand 2, for 2-halfcheetah's shape (2 agents, 12-dim obs, 3-dim actions) and 4-ant's (4, 42, 2),
fp32 and bf16, on 1 and 2 threads, for both steppers:

- ``native``: the default on CPU, one native call per token (``comat_core.planning.kernels``); "2 threads" is two search
  threads (``Planner(workers=2)``) of one torch thread each, the agents split between them;
- ``torch``: the pure-torch cached stepper; "2 threads" is two intra-op torch threads;
- ``naive``: the full-recomputation reference (2 intra-op threads), with the speedup of each cached row over it.

GFLOP/s: the FLOPs of one plan as torch's FlopCounterMode counts them on the torch stepper (the native stepper
does the same arithmetic outside torch), over each row's median, against a plain (8192x128)@(128x512) matmul
measured in the same run on one thread; "ceiling" is the plan's GFLOP/s as a share of that rate times the
plan's threads (the goal is 60%).

With ``--tt-dir`` (a checkout of jannerm/trajectory-transformer beside the project, never part of it) the
Trajectory Transformer's own ``beam_plan`` is timed in the same run for ONE agent of each shape (its GPT at the
same size, random weights, one thread; beam 64, n_expand 2, 4 planned steps, top-1 observations, cdf 0.6 for
actions, the expectation of reward and value), and the joint plan's ratio printed against as many of its
agents as the shape has: ``n_agents x beam_plan ms / joint plan ms``.

    python bench/plan_latency.py [--repeats 7] [--naive-repeats 1] [--skip-naive] [--naive-shapes ...]
                                 [--shapes ...] [--levels all | v4 v3 base] [--tt-dir ../tt] [--out FILE]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's BLAS threads would spin on the second core

import numpy as np
import torch
from _common import matmul_gflops, write_json  # bench/, beside this script
from torch.utils.flop_counter import FlopCounterMode

from comat_core import tiny
from comat_core.artifact import LoadedModel
from comat_core.config import EnvSpec, ModelConfig
from comat_core.episode import AgentState
from comat_core.hardware import cpu_bf16, cpu_info, describe, resolve_precision
from comat_core.model import COMAT
from comat_core.planning import kernels
from comat_core.planning.planner import Planner, PlannerConfig
from comat_core.tokenizer import Tokenizer

SHAPES = {"2-halfcheetah": (2, 12, 3), "4-ant": (4, 42, 2)}


def make(shape: tuple[int, int, int], workers: int = 1, native: bool | None = None) -> tuple[Planner, list[AgentState]]:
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
    return Planner(LoadedModel(COMAT(cfg).eval(), tok, spec, {}), workers=workers, native=native), agents


def time_plans(planner: Planner, agents: list[AgentState], cfg: PlannerConfig, repeats: int) -> list[float]:
    planner.plan([agents], cfg)  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        planner.plan([agents], cfg)
        out.append((time.perf_counter() - t) * 1e3)
    return out


def plan_flops(planner: Planner, agents: list[AgentState], cfg: PlannerConfig) -> float:
    with FlopCounterMode(display=False) as counter:
        planner.plan([agents], cfg)
    return float(counter.get_total_flops())


def level_now() -> str | None:
    lib = kernels.load()
    return lib.variant if lib is not None else None


def use_level(level: str) -> bool:
    """Load the kernel library at CPU level ``level`` (COMAT_KERNEL_VARIANT); True if that changed the level."""
    current = kernels.load()
    if current is not None and current.variant == level:
        return False
    os.environ["COMAT_KERNEL_VARIANT"] = level
    kernels.reset()
    if kernels.load() is None:
        raise SystemExit(f"level {level}: {kernels.status()}")
    return True


def time_tt_beam_plan(tt_dir: Path, shape: tuple[int, int, int], repeats: int) -> list[float]:
    """ms of the Trajectory Transformer's ``beam_plan`` for one agent of ``shape``, at COMAT's model size and
    search settings, on one thread (a warm-up plan first)."""
    import trajectory_transformer  # bench/, beside this script

    n_agents, obs_dim, act_dim = shape
    cfg = ModelConfig.for_env(EnvSpec(name="bench", n_agents=n_agents, obs_dim=obs_dim, act_dim=act_dim), dropout=0.0)
    search = PlannerConfig()
    _, beam_plan = trajectory_transformer.load(tt_dir)
    torch.manual_seed(0)
    gpt = trajectory_transformer.gpt(tt_dir, cfg, dropout=0.0).eval()
    centers = torch.linspace(-1.0, 1.0, cfg.n_bins)

    def value_fn(probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # its discretizer's expectation
        return (probs[:, 0, :-1] * centers).sum(-1), (probs[:, 1, :-1] * centers).sum(-1)

    # T_p history transitions and the current observation, as COMAT's plans see them
    prefix = torch.randint(0, cfg.n_bins, (1, cfg.context_len * cfg.transition_dim + obs_dim))  # it offsets columns

    def plan() -> None:
        beam_plan(gpt, value_fn, prefix, search.horizon + 1, search.beam_width, search.n_expand, obs_dim, act_dim,
                  discount=search.discount, max_context_transitions=None, k_obs=1, k_act=None,
                  cdf_obs=None, cdf_act=search.cdf_act, verbose=False)

    torch.set_num_threads(1)
    with torch.no_grad():
        plan()
        out = []
        for _ in range(repeats):
            t = time.perf_counter()
            plan()
            out.append((time.perf_counter() - t) * 1e3)
    return out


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
    p.add_argument("--levels", nargs="+", default=None,
                   help="time the native rows at each of these CPU levels of the kernel library (v4 v3 base, or "
                        "'all': every level this CPU runs), in this run; default: the level it picks")
    p.add_argument("--tt-dir", type=Path, default=None,
                   help="a checkout of jannerm/trajectory-transformer: time its beam_plan for one agent too")
    p.add_argument("--tt-repeats", type=int, default=2, help="timed beam_plan calls per shape (after a warm-up)")
    p.add_argument("--out", type=Path, default=Path("bench/results/plan_latency.json"))
    args = tiny.shrink(p.parse_args(), "bench/plan_latency.py")
    levels = kernels.runnable() if args.levels == ["all"] else args.levels or [None]
    print(describe(), flush=True)  # the CPU and the flags that decide what precision="auto" plans in
    results: dict[str, object] = {
        "machine": platform.processor() or platform.machine(),
        "cpu": cpu_info()[0],
        "bf16_flags": cpu_bf16(),
        "auto_precision": resolve_precision("auto"),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "kernels": kernels.status(),
        "load_average_at_start": os.getloadavg(),
        "rows": [],
    }
    rows: list[dict[str, object]] = results["rows"]  # type: ignore[assignment]
    gc.freeze()  # as comat-serve does: a full collection does not walk torch's objects in the middle of a plan

    def record(row: dict[str, object]) -> None:
        rows.append(row)
        print(json.dumps(row), flush=True)

    for name in args.shapes:
        shape = SHAPES[name]
        torch.set_num_threads(1)
        torch_planner, agents = make(shape, native=False)
        native = {1: make(shape)[0], 2: make(shape, workers=2)[0]}
        if not native[1].native:
            print(f"native stepper unavailable ({kernels.status()}): its rows are the torch stepper", flush=True)
        mm = {"fp32": matmul_gflops(torch.float32), "bf16": matmul_gflops(torch.bfloat16)}
        flops = {prec: plan_flops(torch_planner, agents, PlannerConfig(seed=0, precision=prec))  # type: ignore[arg-type]
                 for prec in ("fp32", "bf16")}
        for precision in ("fp32", "bf16"):
            cfg = PlannerConfig(seed=0, precision=precision)  # type: ignore[arg-type]
            runs = [("native", 1, level) for level in levels] + [("native", 2, level) for level in levels]
            for stepper, threads, level in [*runs, ("torch", 1, None), ("torch", 2, None)]:
                if level is not None and use_level(level):
                    native = {1: make(shape)[0], 2: make(shape, workers=2)[0]}
                planner = native[threads] if stepper == "native" else torch_planner
                torch.set_num_threads(threads if stepper == "torch" else 1)
                stats = summary(time_plans(planner, agents, cfg, args.repeats))
                gflops = flops[precision] / 1e9 / (stats["median_ms"] / 1e3)
                record({
                    "shape": name, "stepper": stepper, "threads": threads, "precision": precision, **stats,
                    "level": level_now() if stepper == "native" else None,
                    "gflop_per_plan": flops[precision] / 1e9,
                    "gflops": gflops,
                    "matmul_gflops_1_thread": mm[precision],
                    # the ceiling: the same run's plain matmul rate, once per thread the plan uses
                    "ceiling_fraction": gflops / (mm[precision] * threads),
                })
        if args.tt_dir is not None:
            tt = summary(time_tt_beam_plan(args.tt_dir, shape, args.tt_repeats))
            ratios = {f"joint_speedup_native_{r['threads']}t_{r['precision']}": shape[0] * tt["median_ms"]
                      / float(r["median_ms"]) for r in rows if r["shape"] == name and r["stepper"] == "native"}
            record({"shape": name, "stepper": "tt-beam_plan, one agent", "threads": 1, "precision": "fp32", **tt,
                    **ratios})
        if not args.skip_naive and name in args.naive_shapes:
            torch.set_num_threads(2)
            naive = summary(time_plans(torch_planner, agents, PlannerConfig(seed=0, mode="naive"), args.naive_repeats))
            cached = {f"speedup_of_{r['stepper']}_{r['threads']}t": naive["median_ms"] / float(r["median_ms"])
                      for r in rows if r["shape"] == name and r["precision"] == "fp32"}
            record({"shape": name, "stepper": "naive", "threads": 2, "precision": "fp32", **naive, **cached})
    torch.set_num_threads(1)
    print(f"\n{'shape':15} {'stepper':>7} {'level':>5} {'thr':>3} {'prec':>5} {'median ms':>10} {'p90 ms':>9} "
          f"{'GFLOP/s':>8} {'ceiling':>8}")
    for r in rows:
        print(f"{r['shape']:15} {r['stepper']:>7} {r.get('level') or '-':>5} {r['threads']:>3} {r['precision']:>5} "
              f"{r['median_ms']:>10.1f} {r['p90_ms']:>9.1f} {r.get('gflops', float('nan')):>8.1f} "
              f"{100 * r.get('ceiling_fraction', float('nan')):>7.0f}%")
    for r in rows:
        if str(r["stepper"]).startswith("tt-"):
            shape_agents = SHAPES[str(r["shape"])][0]
            print(f"{r['shape']}: the Trajectory Transformer's beam_plan takes {r['median_ms']:,.0f} ms for one agent; "
                  f"the joint plan is faster than {shape_agents} of them by " + ", ".join(
                      f"{v:.0f}x ({k.removeprefix('joint_speedup_')})" for k, v in r.items()
                      if k.startswith("joint_speedup_")))
    print("plain matmul, 1 thread: " + ", ".join(
        f"{k} {v:.0f} GFLOP/s" for k, v in {"fp32": matmul_gflops(torch.float32),
                                            "bf16": matmul_gflops(torch.bfloat16)}.items()))
    results["load_average_at_end"] = os.getloadavg()
    print(f"load average (1, 5, 15 min): start {results['load_average_at_start']}, end {os.getloadavg()}")
    write_json(args.out, results)


if __name__ == "__main__":
    main()
