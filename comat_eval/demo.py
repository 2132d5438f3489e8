"""The demo of ``make demo``: serve the bundled model and drive a full 2-halfcheetah episode through it.

1. Opens the local registry (``COMAT_HOME``, default ``~/.comat``) and finds the version of
   ``halfcheetah-medium`` that holds the bundled model, publishing it if none does (as ``@default`` when the
   name is new). The demo plans with that exact version, whatever ``@default`` points at.
2. Starts ``comat-serve`` on free ports of 127.0.0.1 over that registry.
3. Runs ``comat-eval`` over gRPC, one ``PlanStream`` per agent (each agent a client of its own), for one
   episode of 2-halfcheetah in real MuJoCo (all 1,000 steps by default), twice: planned greedily (COMAT-BC)
   and by beam search.
4. Prints both returns side by side with the shipped medium behaviour policy's over the same steps, stops the
   server.

    python -m comat_eval.demo [--steps 1000] [--beam-width 16] [--horizon 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def behaviour_return(steps: int, seed: int) -> float:
    """The shipped medium behaviour policy's return over the first ``steps`` steps of the episode ``seed``."""
    from comat_core.data.build import mean_action_return

    return mean_action_return("2-halfcheetah", "2-halfcheetah-medium", seed, steps)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m comat_eval.demo``."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="environment steps of the episode (1000: all of it)")
    p.add_argument("--beam-width", type=int, default=16, help="beam width of the beam-search run")
    p.add_argument("--horizon", type=int, default=2, help="horizon of the beam-search run")
    p.add_argument("--seed", type=int, default=0, help="environment and planner seed")
    p.add_argument("--home", type=Path, default=None, help="registry home (default: $COMAT_HOME or ~/.comat)")
    from comat_core import tiny

    args = tiny.shrink(p.parse_args(argv), "python -m comat_eval.demo")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    from comat_core.bundled import bundled_version
    from comat_core.registry import open_registry
    from comat_core.registry.registry import default_home

    home = args.home or default_home()
    version = bundled_version(open_registry(home))
    if version is None:
        print("this installation has no bundled model", file=sys.stderr)
        return 2
    # the bundled model's own version: an older or retrained halfcheetah-medium@default is not what this shows
    print(f"the bundled model is {version.ref} in {home}")
    work = Path(tempfile.mkdtemp(prefix="comat-demo-"))
    port_file, out = work / "ports.json", work / "eval.json"
    server = subprocess.Popen(
        [sys.executable, "-m", "service.main", "--http-port", "0", "--grpc-port", "0", "--port-file", str(port_file),
         "--home", str(home), "--log-level", "warning",
         "--threads", "1"]  # intra-op threads slow these small products down (docs/planner.md)
    )
    started = time.perf_counter()
    runs = {"greedy": ["--mode", "greedy"],
            f"beam{args.beam_width}/h{args.horizon}": ["--beam-width", str(args.beam_width), "--horizon",
                                                      str(args.horizon)]}
    results = {}
    try:
        for name, flags in runs.items():
            print(f"comat-serve (pid {server.pid}): {name}, {args.steps} steps over gRPC, one stream per agent",
                  flush=True)
            evaluation = subprocess.run(
                [sys.executable, "-m", "comat_eval.evaluate", "--transport", "grpc", "--port-file", str(port_file),
                 "--model", version.ref, "--env", "2-halfcheetah", "--seeds", str(args.seed),
                 "--max-steps", str(args.steps), *flags, "--seed", str(args.seed), "--timeout", "120",
                 "--no-progress", "--out", str(out)],
                check=False,
                stdout=subprocess.DEVNULL,  # the full result JSON; the summary below is printed instead
            )
            if evaluation.returncode != 0:
                print("comat-eval failed; see its message above", file=sys.stderr)
                return evaluation.returncode
            results[name] = json.loads(out.read_text())
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)
    first = next(iter(results.values()))
    steps = first["episodes"][0]["length"]
    summary: dict[str, object] = {
        "model": f"{first['model']['name']}:{first['model']['version']}",
        "transport": first["transport"],
        "steps": steps,
        "behaviour_return": round(behaviour_return(steps, args.seed), 2),
    }
    for name, result in results.items():
        summary[f"{name}_return"] = round(result["episodes"][0]["return"], 2)
        summary[f"{name}_plan_ms_p50"] = round(result["latency_ms"]["p50"], 1)
    summary["wall_s"] = round(time.perf_counter() - started, 1)
    width = max(len(k) for k in summary)
    for key, value in summary.items():
        print(f"  {key:<{width}}  {value}")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
