"""Closed-loop learning curve of a training run: the return of each kept snapshot against steps and wall time.

A run trained with ``--snapshot-every N`` keeps a loadable artifact every N steps under ``snapshots/``. Each is
played greedily (COMAT-BC, expectation decoding; ``--beam`` adds a beam-search rung) over full episodes on
``--seeds`` environment seeds in lockstep, and the curve is printed, written as JSON and, with ``--plot``,
drawn as a PNG. Snapshot folders holding only ``model.safetensors`` are completed from the run's own artifact
(config and tokenizer), so checkpoints copied from a run without snapshots work too.

    OMP_WAIT_POLICY=PASSIVE python bench/learning_curve.py --run runs/hc --seeds 4 --plot curve.png
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts OpenMP

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from comat_core import tiny
from comat_core.artifact import LoadedModel, load_artifact
from comat_core.envs import make_env
from comat_core.envs.scores import has_references, normalized_score
from comat_core.episode import run_planned_episodes
from comat_core.model import COMAT
from comat_core.planning.planner import Planner, PlannerConfig

EVAL_SEED_BASE = 10_000


def load_snapshot(path: Path, run: LoadedModel | None) -> LoadedModel:
    if (path / "manifest.json").exists():
        return load_artifact(path)
    if run is None:
        raise SystemExit(f"{path}: weights only, and the run has no artifact to take the config and tokenizer from")
    from safetensors.torch import load_file

    model = COMAT(run.config).eval()
    model.load_state_dict(load_file(str(path / "model.safetensors")))
    return LoadedModel(model, run.tokenizer, run.env_spec, run.manifest)


def elapsed_of(run_dir: Path, step: int, snap: Path) -> float | None:
    """Training seconds at ``step``: from the snapshot's manifest, else from the run's metrics log."""
    manifest = snap / "manifest.json"
    if manifest.exists():
        value = json.loads(manifest.read_text()).get("metrics", {}).get("elapsed_s")
        if value is not None:
            return float(value)
    log = run_dir / "metrics.jsonl"
    if log.exists():
        for line in log.read_text().splitlines():
            record = json.loads(line)
            if record.get("step") == step and record.get("elapsed_s") is not None:
                return float(record["elapsed_s"])
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a comat train --out directory")
    parser.add_argument("--seeds", type=int, default=4, help="environment seeds (10000, 10001, ...)")
    parser.add_argument("--steps", type=int, default=1000, help="steps per episode (1000 = the full episode)")
    parser.add_argument("--beam", type=int, default=0, help="also plan with this beam width (0: greedy only)")
    parser.add_argument("--horizon", type=int, default=2, help="horizon of the beam rung")
    parser.add_argument("--seconds-per-step", type=float, default=None,
                        help="wall seconds per training step, for snapshots whose logs hold no times")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", type=Path, default=None, help="JSON (default: RUN/learning_curve.json)")
    parser.add_argument("--plot", type=Path, default=None, help="also draw the curve as a PNG")
    parser.add_argument("--title", default=None, help="the plot's title (default: the run directory's name)")
    parser.add_argument("--reference", action="append", default=[], metavar="LABEL=RETURN",
                        help="a return to draw as a dashed line (the behaviour policy's, BC-MLP's); repeatable")
    args = tiny.shrink(parser.parse_args(argv), "bench/learning_curve.py")
    torch.set_num_threads(args.threads)

    run = load_artifact(args.run) if (args.run / "manifest.json").exists() else None
    snaps = sorted((p for p in (args.run / "snapshots").glob("step-*") if (p / "model.safetensors").exists()),
                   key=lambda p: int(p.name.split("-")[1]))
    if run is not None and not any(int(p.name.split("-")[1]) == int(run.manifest["metrics"]["steps"]) for p in snaps):
        snaps.append(args.run)  # the run's own artifact, unless its last step was kept as a snapshot too
    env_name = str((run or load_snapshot(snaps[0], None)).env_spec.name)
    seeds = [EVAL_SEED_BASE + i for i in range(args.seeds)]
    configs = {"greedy": PlannerConfig(mode="greedy")}
    if args.beam:
        configs[f"beam{args.beam}/h{args.horizon}"] = PlannerConfig(beam_width=args.beam, horizon=args.horizon, seed=0)
    points: list[dict[str, Any]] = []
    print(f"{'step':>7} {'train s':>8} " + " ".join(f"{name:>22}" for name in configs))
    for snap in snaps:
        loaded = load_snapshot(snap, run)
        step = int(snap.name.split("-")[1]) if snap != args.run else int(loaded.manifest["metrics"]["steps"])
        elapsed = elapsed_of(args.run, step, snap)
        if elapsed is None and args.seconds_per_step:
            elapsed = step * args.seconds_per_step
        planner = Planner(loaded)
        point: dict[str, Any] = {"step": step, "elapsed_s": elapsed, "path": str(snap)}
        for name, cfg in configs.items():
            t0 = time.perf_counter()
            envs = [make_env(env_name) for _ in seeds]
            results = run_planned_episodes(envs, planner, cfg, seeds, args.steps)
            returns = [r.episode_return for r in results]
            point[name] = {"returns": returns, "mean": float(np.mean(returns)), "std": float(np.std(returns)),
                           "eval_s": time.perf_counter() - t0}
            if has_references(env_name) and args.steps == 1000:
                point[name]["normalized"] = float(np.mean([normalized_score(env_name, r) for r in returns]))
        points.append(point)
        when = f"{elapsed:8.0f}" if elapsed is not None else f"{'-':>8}"
        print(f"{step:>7} {when} " + " ".join(f"{point[n]['mean']:>14.0f} +- {point[n]['std']:>5.0f}"
                                               for n in configs), flush=True)
    references = {label: float(value) for label, _, value in (r.partition("=") for r in args.reference)}
    report = {"benchmark": "learning_curve", "run": str(args.run), "env": env_name, "seeds": seeds,
              "episode_steps": args.steps, "points": points, "references": references}
    out = args.out or args.run / "learning_curve.json"
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {out}")
    if args.plot:
        plot(report, list(configs), args.plot, args.title or args.run.name)
        print(f"wrote {args.plot}")
    return 0


def plot(report: dict[str, Any], names: list[str], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    points = report["points"]
    use_time = all(p["elapsed_s"] is not None for p in points)
    xs = [p["elapsed_s"] / 60 if use_time else p["step"] for p in points]
    for name in names:
        mean = np.array([p[name]["mean"] for p in points])
        std = np.array([p[name]["std"] for p in points])
        ax.plot(xs, mean, marker="o", label=name)
        ax.fill_between(xs, mean - std, mean + std, alpha=0.2)
    for (label, value), style in zip(report.get("references", {}).items(), ("--", ":", "-."), strict=False):
        ax.axhline(value, linestyle=style, linewidth=1, color="gray", label=label)
    ax.set_xlabel("training minutes" if use_time else "training steps")
    ax.set_ylabel(f"return over {report['episode_steps']} steps")
    ax.set_title(f"{title}: closed loop, {len(report['seeds'])} seeds")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
