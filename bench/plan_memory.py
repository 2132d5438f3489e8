"""Does the planner's memory estimate bound what a plan really takes?

The planning service refuses a request whose :func:`comat_core.planning.planner.plan_bytes` is above its budget
(``comat-serve --max-plan-mib``), so the estimate must not fall short of the real peak. For each planner setting,
a fresh process loads the paper-sized model of the shape (2-halfcheetah or 4-ant, as ``bench/plan_latency.py``),
plans once greedily (so the libraries and the model are in memory), then plans the setting once, and reports
the rise of its peak resident set (``ru_maxrss``) over that greedy baseline next to the estimate.

    OMP_WAIT_POLICY=PASSIVE python bench/plan_memory.py --out bench/results/plan_memory.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts OpenMP

import argparse
import json
import platform
import resource
import subprocess
import sys
from pathlib import Path

from comat_core import tiny

SETTINGS = [  # (shape, beam_width, n_expand, horizon, mode)
    ("2-halfcheetah", 16, 2, 2, "beam"),
    ("2-halfcheetah", 64, 2, 3, "beam"),
    ("2-halfcheetah", 256, 4, 3, "beam"),
    ("2-halfcheetah", 256, 16, 3, "beam"),
    ("4-ant", 64, 2, 3, "beam"),
    ("4-ant", 256, 8, 3, "beam"),
    ("2-halfcheetah", 64, 2, 1, "naive"),
]


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def child(shape: str, beam: int, expand: int, horizon: int, mode: str) -> dict[str, object]:
    """Runs in a fresh process: the greedy baseline, then the setting; both peaks and the estimate."""
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from plan_latency import SHAPES, make

    from comat_core.planning.planner import PlannerConfig, plan_bytes

    torch.set_num_threads(1)
    planner, agents = make(SHAPES[shape])
    planner.plan([agents], PlannerConfig(mode="greedy"))
    base = peak_mib()
    cfg = PlannerConfig(beam_width=beam, n_expand=expand, horizon=horizon, mode=mode, seed=0)
    planner.plan([agents], cfg)
    rise = peak_mib() - base
    estimate = plan_bytes(planner.model.config, cfg, len(agents), len(agents)) / 2**20
    return {"shape": shape, "beam_width": beam, "n_expand": expand, "horizon": horizon, "mode": mode,
            "baseline_peak_mib": round(base, 1), "measured_rise_mib": round(rise, 1),
            "estimate_mib": round(estimate, 1), "estimate_over_measured": round(estimate / max(rise, 1.0), 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("bench/results/plan_memory.json"))
    p.add_argument("--skip-naive", action="store_true", help="leave the naive reference out (slow)")
    p.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = tiny.shrink(p.parse_args(), "bench/plan_memory.py")
    if args.child:
        shape, beam, expand, horizon, mode = args.child
        print(json.dumps(child(shape, int(beam), int(expand), int(horizon), mode)))
        return
    from comat_core.hardware import describe

    print(describe(), flush=True)
    rows = []
    print(f"{'shape':>14} {'beam':>5} {'E':>3} {'h':>2} {'mode':>6} {'rise MiB':>9} {'estimate MiB':>13} {'ratio':>6}")
    for shape, beam, expand, horizon, mode in SETTINGS:
        if mode == "naive" and args.skip_naive:
            continue
        out = subprocess.run([sys.executable, __file__, "--child", shape, str(beam), str(expand), str(horizon), mode],
                             capture_output=True, text=True, check=True)
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"{shape:>14} {beam:>5} {expand:>3} {horizon:>2} {mode:>6} {row['measured_rise_mib']:>9} "
              f"{row['estimate_mib']:>13} {row['estimate_over_measured']:>6}", flush=True)
    short = [r for r in rows if float(r["measured_rise_mib"]) > float(r["estimate_mib"])]
    print("the estimate bounds every measured peak" if not short else f"the estimate falls short in {len(short)} rows")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
