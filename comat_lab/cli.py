"""``comat experiment``: reproduce the paper's tables (environments x datasets x variants x seeds), resumable."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from comat_lab.experiment import VARIANTS

DESCRIPTION = """\
Reproduce the paper's Tables I-III on a grid of environments x datasets x variants x training seeds.

For every cell: build (or reuse) the dataset from the shipped behaviour policy, train the model (or reuse
the finished run; an interrupted one resumes from its checkpoint), publish it to the registry as
exp-<env>-<quality>-<variant>-s<seed> with its metrics, evaluate it with the same episode loop as comat-eval,
and rewrite OUT/results.json and OUT/results.md (rows env/dataset, columns variants, mean ± std over seeds).
OUT/state.json records finished cells: rerun the same command to resume where it stopped.

Variants: COMAT (cross-attention context, beam search), COMAT-MLP (MLP context), MAT (no context),
COMAT-BC (the COMAT model of the same seed planned greedily: it is not trained again).

Scales:
  tiny   seconds; a smoke test of the machinery (tests use it)
  cpu    2-halfcheetah medium and expert (1,000 episodes each), COMAT / COMAT-MLP / MAT / COMAT-BC / BC-MLP,
         2 seeds, with the CPU recipe (comat train --preset cpu: 64 x 2 layers, 4,500 steps, about half an
         hour per model on 2 cores), beam 16 / horizon 2, 4 full episodes per cell (docs/results.md)
  full   the paper's protocol (both MuJoCo tasks, 4 datasets, 4 variants, 3 seeds x 32 full episodes,
         128 x 4 model, 100 bins): for a GPU (--device cuda)
Every flag below that is given overrides the scale's value and is recorded in the results."""

EPILOG = """\
examples:
  comat experiment --scale cpu --out runs/experiment-cpu
  comat experiment --scale cpu --dry-run                        # print the grid and settings only
  comat experiment --scale full --device cuda --out runs/experiment-full
  comat experiment --scale cpu --transport grpc --port-file ports.json     # evaluate through comat-serve
    (the server must serve the same registry: comat-serve --home $COMAT_HOME)"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``comat experiment``."""
    p = sub.add_parser("experiment", help="reproduce the paper's tables on a grid, resumable",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", choices=("tiny", "cpu", "smax-cpu", "full"), default="cpu", help="preset (default: cpu)")
    p.add_argument("--out", type=Path, help="experiment directory (default: runs/experiment-<scale>)")
    grid = p.add_argument_group("grid (default: the scale's)")
    grid.add_argument("--envs", nargs="+", help="2-halfcheetah, 4-ant, 5m_vs_6m, 3s5z_vs_3s6z, 3m, 8m, 2s3z")
    grid.add_argument("--qualities", nargs="+", help="expert, medium, medium-replay, medium-expert; good, ...")
    grid.add_argument("--variants", nargs="+", choices=tuple(VARIANTS), metavar="VARIANT",
                      help="any of " + ", ".join(VARIANTS))
    grid.add_argument("--seeds", nargs="+", type=int, help="training seeds")
    size = p.add_argument_group("sizes (default: the scale's)")
    size.add_argument("--dataset-episodes", type=int, help="behaviour episodes per dataset")
    size.add_argument("--train-steps", type=int, help="optimizer steps per training run")
    size.add_argument("--eval-episodes", type=int, help="evaluation episodes per trained model")
    size.add_argument("--eval-max-steps", type=int, help="cap on evaluation episode length")
    size.add_argument("--beam-width", type=int, help="planner beam width of the beam variants")
    size.add_argument("--plan-horizon", type=int, help="planner horizon of the beam variants")
    run = p.add_argument_group("how to run")
    run.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (training and in-process planning)")
    run.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's default)")
    run.add_argument("--workers", type=int, default=None, help="in-process evaluation: threads that search a "
                     "step's agents in parallel (comat-eval --workers, the same default; the returns do not change)")
    run.add_argument("--transport", choices=("local", "rest", "grpc", "grpc-unary"), default="local",
                     help="evaluate in-process (default) or through a running comat-serve")
    run.add_argument("--url", default="", help="REST base URL of the server")
    run.add_argument("--target", default="", help="gRPC host:port of the server")
    run.add_argument("--port-file", type=Path, help="read both from comat-serve's --port-file")
    run.add_argument("--no-progress", action="store_true", help="no progress bars")
    run.add_argument("--dry-run", action="store_true", help="print the grid and the settings, run nothing")
    p.set_defaults(func=run_experiment)


def build_scale(args: argparse.Namespace) -> Any:
    """The preset with the command line's overrides applied (under ``COMAT_TINY``, its sizes shrunk too)."""
    from dataclasses import replace

    from comat_core import tiny
    from comat_lab.experiment import PRESETS, scale_with

    base = PRESETS[args.scale]
    train = {**base.train, "max_steps": args.train_steps, "epochs": 1.0} if args.train_steps else None
    planner = None
    if args.beam_width is not None or args.plan_horizon is not None:
        planner = {**base.planner, **({"beam_width": args.beam_width} if args.beam_width else {}),
                   **({"horizon": args.plan_horizon} if args.plan_horizon is not None else {})}
    scale = scale_with(
        args.scale,
        envs=tuple(args.envs) if args.envs else None,
        qualities=tuple(args.qualities) if args.qualities else None,
        variants=tuple(args.variants) if args.variants else None,
        seeds=tuple(args.seeds) if args.seeds else None,
        dataset_episodes=args.dataset_episodes,
        train=train,
        eval_episodes=args.eval_episodes,
        eval_max_steps=args.eval_max_steps,
        planner=planner,
    )
    if not tiny.enabled():
        return scale
    return replace(scale, model=tiny.shrink_settings(scale.model, tiny.MODEL),
                   train=tiny.shrink_settings(scale.train, tiny.TRAIN),
                   bc_mlp=tiny.shrink_settings(scale.bc_mlp, tiny.BC_MLP), dataset_batch=min(scale.dataset_batch, 2),
                   notes=(*scale.notes, f"{tiny.ENV_VAR}: every size shrunk to a smoke run, not a result"))


def run_experiment(args: argparse.Namespace) -> int:
    """``comat experiment``: run (or resume) the grid and print where the results are."""
    import torch
    from rich.console import Console

    from comat_core import tiny
    from comat_core.errors import ComatError
    from comat_lab.experiment import Experiment, Options, grid

    tiny.shrink(args, "comat experiment")
    if args.workers is not None and args.workers < 1:
        raise ComatError(f"--workers: must be at least 1, got {args.workers}")
    console = Console(stderr=True)
    scale = build_scale(args)
    cells = grid(scale)
    if args.dry_run:
        print(json.dumps({"scale": scale.to_dict(), "cells": [c.key for c in cells]}, indent=2))
        return 0
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    url, target = args.url, args.target
    if args.port_file is not None:
        ports = json.loads(args.port_file.read_text())
        url, target = f"http://127.0.0.1:{ports['http_port']}", f"127.0.0.1:{ports['grpc_port']}"
    options = Options(transport=args.transport, url=url, target=target, device=args.device, workers=args.workers,
                      progress=not args.no_progress, log=lambda msg: console.print(f"[bold cyan]experiment[/] {msg}"))
    out = args.out or Path("runs") / f"experiment-{scale.name}"
    doc = Experiment(out, scale, options).run()
    console.print(f"[bold green]done[/]: {doc['cells_done']}/{doc['cells_total']} cells; "
                  f"{out / 'results.md'} and {out / 'results.json'}")
    print((out / "results.md").read_text())
    return 0
