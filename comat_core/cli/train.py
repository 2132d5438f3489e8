"""``comat train``: train a COMAT model on a MultiAgentDataset file and write an artifact."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from comat_core.config import ModelConfig, TrainConfig
from comat_core.training.recipes import RECIPES

MODEL_FLAGS: dict[str, str] = {
    "n_embd": "embedding width d_e",
    "n_layer": "transformer layers",
    "n_head": "attention heads",
    "n_bins": "quantile bins per dimension",
    "context_len": "T_p, history steps",
    "horizon": "T_h, future steps in a training window",
    "dropout": "dropout probability",
    "context": "attention (COMAT), mlp (COMAT-MLP) or none (MAT)",
}
TRAIN_HELP: dict[str, str] = {
    "batch_size": "windows per optimizer step (each holds every agent)",
    "learning_rate": "peak learning rate of AdamW",
    "epochs": "passes over the training windows (fractions allowed)",
    "max_steps": "stop after this many steps (0: decided by --epochs)",
    "val_fraction": "fraction of episodes held out for validation",
    "precision": "auto (bf16 where the GPU or CPU has bf16 hardware, else fp32), fp32 or bf16 (autocast)",
    "device": "cpu, cuda or cuda:N",
    "rtg_discount": "discount of the value column (1.0 = the paper's plain sum; --value discounted: 0.99 unless "
    "given)",
    "value_target": "the value column: sum (the paper's reward-to-go, r_t included) or discounted (the Trajectory "
    "Transformer's value, r_t excluded, discount 0.99): a value the beam search can rank actions with",
}
FLAG_ALIASES: dict[str, str] = {"value_target": "--value"}
DISCOUNTED_VALUE_DISCOUNT = 0.99
"""--value discounted's discount where --rtg-discount is not given (the Trajectory Transformer's)."""


def _add_dataclass_flags(
    group: argparse._ArgumentGroup, cls: type[Any], helps: dict[str, str], only: list[str] | None
) -> None:
    defaults = cls(n_agents=1, obs_dim=1, act_dim=1) if cls is ModelConfig else cls()
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if only is not None and f.name not in only:
            continue
        if f.name in ("neighbours", "betas", "n_agents", "obs_dim", "act_dim", "n_actions"):
            continue
        default = getattr(defaults, f.name)
        kind = type(default)
        choices = get_args(hints[f.name]) if get_origin(hints[f.name]) is Literal else None
        names = [f"--{f.name.replace('_', '-')}"] + ([FLAG_ALIASES[f.name]] if f.name in FLAG_ALIASES else [])
        if kind is bool:  # a switch: --flag sets True, --no-flag sets False (type=bool would read "False" as True)
            group.add_argument(
                *names,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=f"{helps.get(f.name, f.name.replace('_', ' '))} (default: {default})",
            )
            continue
        group.add_argument(
            *names,
            type=kind,
            default=argparse.SUPPRESS,  # unset flags take the preset's value, else the config's default
            choices=choices or None,
            help=f"{helps.get(f.name, f.name.replace('_', ' '))} (default: {default})",
        )


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a COMAT model on a dataset file",
        description="Train COMAT on a MultiAgentDataset (HDF5) and write DIR/model.safetensors + DIR/manifest.json. "
        "Re-running with the same --out resumes from its last checkpoint. Runs unchanged under torchrun.",
        epilog="example: comat train --dataset data/2-halfcheetah-medium.h5 --out runs/hc --max-steps 2000 "
        "--precision bf16 --publish halfcheetah",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--dataset", required=True, type=Path, help="dataset file (comat data build / import)")
    p.add_argument("--out", required=True, type=Path, help="run directory: checkpoints, metrics.jsonl, artifact")
    p.add_argument("--publish", metavar="NAME", help="publish the artifact to the registry under NAME when done")
    p.add_argument("--alias", action="append", default=[], help="with --publish: alias(es) to point at the version")
    p.add_argument("--index", metavar="URL", default=None, help="with --publish: the registry index, "
                   "postgresql://USER:PASSWORD@HOST:PORT/DB or sqlite:///PATH (default: $COMAT_INDEX, else local)")
    p.add_argument("--blobs", metavar="URL", default=None, help="with --publish: the registry blob store, "
                   "s3://BUCKET/PREFIX or file:///PATH (default: $COMAT_BLOBS, else local)")
    p.add_argument("--no-resume", action="store_true", help="ignore an existing checkpoint in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--preset", choices=tuple(RECIPES), default="paper",
                   help="settings to start from; given flags override them. "
                   + "; ".join(f"{r.name}: {r.summary}" for r in RECIPES.values()))
    p.add_argument("--method", choices=("comat", "bc-mlp"), default="comat",
                   help="comat: the sequence model (COMAT, COMAT-MLP or MAT by --context); bc-mlp: the baseline, a "
                   "per-agent MLP from the current observation to the action, on the same split (uses --batch-size, "
                   "--learning-rate, --max-steps, --val-fraction, --seed, --bc-hidden, --bc-layers, --bc-shared)")
    p.add_argument("--bc-hidden", type=int, default=256, help="bc-mlp: hidden width")
    p.add_argument("--bc-layers", type=int, default=2, help="bc-mlp: hidden layers")
    p.add_argument("--bc-shared", action="store_true",
                   help="bc-mlp: one MLP for all agents, fed the observation and a one-hot of the agent's index "
                   "(parameter sharing; for teams of like units such as SMAX's, not for MuJoCo sub-bodies)")
    _add_dataclass_flags(p.add_argument_group("model"), ModelConfig, MODEL_FLAGS, list(MODEL_FLAGS))
    _add_dataclass_flags(p.add_argument_group("training"), TrainConfig, TRAIN_HELP, None)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from comat_core import tiny
    from comat_core.data.dataset import MultiAgentDataset
    from comat_core.training.train import train

    tiny.shrink(args, "comat train")
    if args.threads:
        torch.set_num_threads(args.threads)
    dataset = MultiAgentDataset.load(args.dataset)
    if args.method == "bc-mlp":
        return _run_bc_mlp(args, dataset)
    recipe = RECIPES[args.preset]
    model_cfg = ModelConfig.for_env(dataset.env_spec(), **{
        **recipe.model, **{k: getattr(args, k) for k in MODEL_FLAGS if hasattr(args, k)}})
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"betas"}
    given = {**recipe.train, **{k: getattr(args, k) for k in train_fields if hasattr(args, k)}}
    if given.get("value_target") == "discounted" and "rtg_discount" not in given:
        given["rtg_discount"] = DISCOUNTED_VALUE_DISCOUNT
    train_cfg = TrainConfig(**given)
    result = train(dataset, model_cfg, train_cfg, args.out, progress=not args.no_progress, resume=not args.no_resume)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    print(json.dumps({"artifact": str(result.artifact_dir), **result.metrics}, indent=1))
    if args.publish:
        from comat_core.registry import open_registry

        registry = open_registry(index=args.index, blobs=args.blobs)
        version = registry.publish(result.artifact_dir, args.publish, aliases=tuple(args.alias))
        print(f"published {version.ref}")
    return 0


def _run_bc_mlp(args: argparse.Namespace, dataset: Any) -> int:
    from comat_core.config import BCConfig
    from comat_core.training.bc_mlp import train_bc_mlp

    if args.publish:
        print("comat train: --publish takes COMAT artifacts; evaluate a BC-MLP with comat-eval --local --model DIR",
              file=sys.stderr)
        return 2
    split = {k: v for k, v in RECIPES[args.preset].train.items() if k in ("val_fraction", "seed")}  # COMAT's split
    given = {k: getattr(args, k) for k in ("batch_size", "learning_rate", "max_steps", "val_fraction", "seed")
             if hasattr(args, k)}
    config = BCConfig(hidden=args.bc_hidden, layers=args.bc_layers, shared=args.bc_shared, **{**split, **given})
    result = train_bc_mlp(dataset, config, args.out, progress=not args.no_progress)
    print(json.dumps({"artifact": str(result.artifact_dir), **result.metrics}, indent=1))
    return 0
