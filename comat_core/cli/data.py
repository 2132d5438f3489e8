"""``comat data``: build datasets from shipped policies, show a dataset card, import other formats."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from comat_core.data.dataset import MultiAgentDataset


def add_parser(subparsers: Any) -> None:
    """Register ``comat data`` and its subcommands ``build``, ``info`` and ``import``."""
    data = subparsers.add_parser("data", help="offline datasets: build, inspect, import")
    sub = data.add_subparsers(dest="data_command", metavar="ACTION", required=True)

    build = sub.add_parser("build", help="rebuild a dataset deterministically from a shipped behaviour policy")
    build.add_argument("env", metavar="ENV", help="2-halfcheetah, 4-ant, 5m_vs_6m, 3s5z_vs_3s6z, 3m, 8m or 2s3z")
    build.add_argument(
        "quality",
        metavar="QUALITY",
        help="expert, medium, medium-replay, medium-expert, random; good, medium, poor (SMAX)",
    )
    build.add_argument("--episodes", type=int, required=True, help="episodes to play")
    build.add_argument("--out", required=True, help="HDF5 file to write")
    build.add_argument("--seed", type=int, default=0, help="same seed, same arrays (and sha256)")
    build.add_argument("--batch", type=int, default=0,
                       help="SMAX only: play this many battles at once in one jitted, vmapped loop (other random "
                       "streams than the one-by-one build, as deterministic; default 0: one by one)")
    build.set_defaults(func=run_build)

    info = sub.add_parser("info", help="print a dataset card: shapes, episodes, returns, quality, sha256")
    info.add_argument("file", metavar="FILE")
    info.add_argument("--json", action="store_true", help="print the card as JSON")
    info.set_defaults(func=run_info)

    imp = sub.add_parser("import", help="convert D4RL, Minari or OG-MARL data to a comat dataset")
    fmt = imp.add_subparsers(dest="import_format", metavar="FORMAT", required=True)
    d4rl = fmt.add_parser("d4rl", help="a D4RL-layout HDF5 file of single-agent MuJoCo data")
    d4rl.add_argument("source", metavar="FILE")
    d4rl.add_argument("--env", default="2-halfcheetah", help="the multi-agent task to split it into")
    minari = fmt.add_parser("minari", help="a locally stored Minari dataset, by id")
    minari.add_argument("source", metavar="ID")
    minari.add_argument("--root", default=None, help="Minari's dataset folder (default $MINARI_DATASETS_PATH)")
    minari.add_argument("--env", default="", help="the multi-agent task (default: guessed from the id)")
    og = fmt.add_parser("og-marl", help="an OG-MARL vault exported as .npy arrays in a folder")
    og.add_argument("source", metavar="DIR")
    og.add_argument("--env", default="", help="the task name to record (default: the folder's name)")
    for p in (d4rl, minari, og):
        p.add_argument("--out", required=True, help="HDF5 file to write")
        p.add_argument("--quality", default="", help="quality label (default: guessed from the name)")
        p.set_defaults(func=run_import)


def run_build(args: argparse.Namespace) -> int:
    """``comat data build``: play the episodes with a progress bar, save, print the card."""
    from tqdm import tqdm

    from comat_core import tiny
    from comat_core.data.build import build_dataset, plan_episodes

    tiny.shrink(args, "comat data build")
    plan_episodes(args.env, args.quality, 1)  # a bad name fails before the progress bar starts
    start = time.monotonic()
    with tqdm(total=args.episodes, unit="ep", desc=f"{args.env} {args.quality}") as bar:
        steps = 0

        def progress(n: int) -> None:
            nonlocal steps
            steps += n
            bar.update(1)
            bar.set_postfix(steps=steps)

        ds = build_dataset(args.env, args.quality, args.episodes, seed=args.seed, progress=progress, batch=args.batch)
    digest = ds.save(args.out)
    print(f"wrote {args.out} ({ds.n_steps} transitions, sha256 {digest[:16]}, {time.monotonic() - start:.1f} s)")
    print(format_card(ds))
    return 0


def run_info(args: argparse.Namespace) -> int:
    """``comat data info``: print the card of a dataset file."""
    ds = MultiAgentDataset.load(args.file)
    if args.json:
        print(json.dumps(card(ds), indent=2, sort_keys=True))
    else:
        print(format_card(ds))
    return 0


def run_import(args: argparse.Namespace) -> int:
    """``comat data import FORMAT``: convert and save."""
    from comat_core.data import importers

    if args.import_format == "d4rl":
        ds = importers.import_d4rl(args.source, env_name=args.env, quality=args.quality)
    elif args.import_format == "minari":
        ds = importers.import_minari(args.source, root=args.root, env_name=args.env, quality=args.quality)
    else:
        ds = importers.import_og_marl(args.source, env_name=args.env, quality=args.quality)
    digest = ds.save(args.out)
    print(f"wrote {args.out} ({ds.n_steps} transitions, sha256 {digest[:16]})")
    print(format_card(ds))
    return 0


def card(ds: MultiAgentDataset) -> dict[str, Any]:
    """The dataset's card plus the metadata a reader wants next to it."""
    out = ds.card()
    for key in ("normalized_score", "win_rate", "behaviour_policy", "seed", "build_seconds", "source"):
        if key in ds.metadata:
            out[key] = ds.metadata[key]
    return out


def format_card(ds: MultiAgentDataset) -> str:
    """A readable multi-line dataset card."""
    c = card(ds)
    lines = [
        f"dataset      {c['env']} / {c['quality']}",
        f"agents       {c['n_agents']}  obs_dim {c['obs_dim']}  act_dim {c['act_dim']} ({c['action_kind']})",
        "shapes       " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in ds.arrays().items()),
        f"episodes     {c['episodes']}  transitions {c['transitions']}  mean length {c['episode_length_mean']:.1f}",
        f"return       {c['return_mean']:.2f} +- {c['return_std']:.2f}  "
        f"(min {c['return_min']:.2f}, max {c['return_max']:.2f})",
    ]
    if "normalized_score" in c:
        lines.append(f"normalized   {c['normalized_score']:.1f} (D4RL references)")
    if "win_rate" in c:
        lines.append(f"win rate     {100 * c['win_rate']:.1f}%")
    if "behaviour_policy" in c:
        lines.append(f"behaviour    {json.dumps(c['behaviour_policy'])}")
    if c.get("seed") is not None:
        lines.append(f"seed         {c['seed']}")
    lines.append(f"sha256       {c['sha256']}")
    return "\n".join(lines)
