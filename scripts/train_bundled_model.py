"""Train the small 2-halfcheetah model that ships with comat and that ``comat-serve`` publishes on first start.

Builds a 2-halfcheetah medium dataset with the shipped medium behaviour policy (real MuJoCo), trains a small
COMAT on it (resumable: the run's checkpoints live under ``--workdir``), checks the artifact loads and plans a
short episode, and writes ``manifest.json`` + ``model.safetensors`` to ``--dest`` with the validation loss and
the short episode's return in the manifest's metrics.

    OMP_WAIT_POLICY=PASSIVE python scripts/train_bundled_model.py --workdir runs/bundled
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

DEST = Path(__file__).resolve().parents[1] / "comat_core" / "assets" / "models" / "halfcheetah-medium"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", type=Path, required=True, help="dataset and training run (checkpoints: resumable)")
    p.add_argument("--dest", type=Path, default=DEST, help="where the bundled artifact is written")
    p.add_argument("--episodes", type=int, default=30, help="behaviour episodes of the medium dataset")
    p.add_argument("--steps", type=int, default=4000, help="optimizer steps")
    p.add_argument("--batch-size", type=int, default=32, help="windows per optimizer step")
    p.add_argument("--n-embd", type=int, default=64)
    p.add_argument("--n-layer", type=int, default=2)
    p.add_argument("--n-head", type=int, default=4)
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--eval-steps", type=int, default=100, help="steps of the planned check episode")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch

    from comat_core.artifact import load_artifact
    from comat_core.config import ModelConfig, TrainConfig
    from comat_core.data.build import build_dataset
    from comat_core.data.dataset import MultiAgentDataset
    from comat_core.envs import make_env
    from comat_core.manifest import MANIFEST_FILE, WEIGHTS_FILE
    from comat_core.planner import Planner, PlannerConfig
    from comat_core.rollout import run_planned_episode
    from comat_core.train import train

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    args.workdir.mkdir(parents=True, exist_ok=True)
    data_path = args.workdir / "2-halfcheetah-medium.h5"
    if data_path.exists():
        dataset = MultiAgentDataset.load(data_path)
    else:
        dataset = build_dataset("2-halfcheetah", "medium", episodes=args.episodes, seed=0)
        dataset.save(data_path)
    print(f"dataset: {dataset.n_steps} transitions, return {dataset.episode_returns().mean():.1f} per episode")
    model_cfg = ModelConfig.for_env(
        dataset.env_spec(), n_embd=args.n_embd, n_layer=args.n_layer, n_head=args.n_head, dropout=0.0
    )
    train_cfg = TrainConfig(
        batch_size=args.batch_size,
        max_steps=args.steps,
        eval_every=250,
        checkpoint_every=250,
        precision=args.precision,
        val_fraction=0.1,
    )
    run = args.workdir / "run"
    result = train(dataset, model_cfg, train_cfg, run, progress=False, on_log=lambda r: print(json.dumps(r)))
    planner = Planner(load_artifact(run))
    n = args.eval_steps
    checks = {"greedy": PlannerConfig(mode="greedy"), "beam16_h1": PlannerConfig(beam_width=16, horizon=1, seed=0)}
    returns = {
        f"return_{n}_steps_{name}": run_planned_episode(make_env("2-halfcheetah"), planner, cfg, 1, n).episode_return
        for name, cfg in checks.items()
    }
    returns[f"behaviour_return_{n}_steps"] = float(dataset.rewards[:n].sum())
    print(json.dumps(returns))
    args.dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run / WEIGHTS_FILE, args.dest / WEIGHTS_FILE)
    manifest = json.loads((run / MANIFEST_FILE).read_text())
    manifest["metrics"].update(returns)
    (args.dest / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    load_artifact(args.dest)  # the bundled copy verifies (weights hash) and rebuilds
    summary = {
        "metrics": manifest["metrics"],
        "weights_bytes": (args.dest / WEIGHTS_FILE).stat().st_size,
        "steps": result.steps,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
