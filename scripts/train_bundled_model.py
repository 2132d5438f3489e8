"""Train the small 2-halfcheetah model that ships with comat and that ``comat-serve`` publishes on first start.

Builds a 2-halfcheetah medium dataset with the shipped medium behaviour policy (real MuJoCo, 1,000 episodes by
default), trains COMAT on it with the CPU recipe (``comat train --preset cpu``; resumable: the run's
checkpoints live under ``--workdir``), plays full 1,000-step episodes on 4 environment seeds greedily (COMAT-BC)
and with the demo's beam search, next to the behaviour policy's mean actions on the same seeds, and writes
``manifest.json`` + ``model.safetensors`` to ``--dest`` with those returns in the manifest's metrics.

    OMP_WAIT_POLICY=PASSIVE python scripts/train_bundled_model.py --workdir runs/bundled
    OMP_WAIT_POLICY=PASSIVE python scripts/train_bundled_model.py --workdir runs/bundled --from-run runs/hc

``--from-run`` packages a finished recipe run instead of training one (it is evaluated all the same).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

DEST = Path(__file__).resolve().parents[1] / "comat_core" / "assets" / "models" / "halfcheetah-medium"
EVAL_SEEDS = (10_000, 10_001, 10_002, 10_003)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", type=Path, required=True, help="dataset and training run (checkpoints: resumable)")
    p.add_argument("--dest", type=Path, default=DEST, help="where the bundled artifact is written")
    p.add_argument("--episodes", type=int, default=1000, help="behaviour episodes of the medium dataset")
    p.add_argument("--from-run", type=Path, default=None, help="package this finished run instead of training")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--eval-steps", type=int, default=1000, help="steps of each evaluation episode")
    p.add_argument("--beam-width", type=int, default=16, help="beam width of the planned check (the demo's)")
    p.add_argument("--horizon", type=int, default=2, help="horizon of the planned check (the demo's)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import numpy as np
    import torch

    from comat_core.artifact import load_artifact
    from comat_core.config import ModelConfig, TrainConfig
    from comat_core.data.build import build_dataset, mean_action_return
    from comat_core.data.dataset import MultiAgentDataset
    from comat_core.envs import make_env
    from comat_core.episode import run_planned_episodes
    from comat_core.manifest import MANIFEST_FILE, WEIGHTS_FILE
    from comat_core.planning.planner import Planner, PlannerConfig
    from comat_core.training.recipes import RECIPES
    from comat_core.training.train import train

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    run = args.from_run
    if run is None:
        args.workdir.mkdir(parents=True, exist_ok=True)
        data_path = args.workdir / "2-halfcheetah-medium.h5"
        if data_path.exists():
            dataset = MultiAgentDataset.load(data_path)
        else:
            dataset = build_dataset("2-halfcheetah", "medium", episodes=args.episodes, seed=0)
            dataset.save(data_path)
        print(f"dataset: {dataset.n_steps} transitions, return {dataset.episode_returns().mean():.1f} per episode")
        recipe = RECIPES["cpu"]
        run = args.workdir / "run"
        train(dataset, ModelConfig.for_env(dataset.env_spec(), **recipe.model), TrainConfig(**recipe.train), run,
              progress=False, on_log=lambda r: print(json.dumps(r)))
    planner = Planner(load_artifact(run))
    seeds = list(EVAL_SEEDS)
    checks = {"greedy": PlannerConfig(mode="greedy"),
              f"beam{args.beam_width}_h{args.horizon}": PlannerConfig(beam_width=args.beam_width,
                                                                      horizon=args.horizon, seed=0)}
    n = args.eval_steps
    metrics: dict[str, float] = {}
    for name, cfg in checks.items():
        results = run_planned_episodes([make_env("2-halfcheetah") for _ in seeds], planner, cfg, seeds, n)
        returns = [r.episode_return for r in results]
        metrics[f"return_{n}_steps_{name}_mean"] = float(np.mean(returns))
        metrics[f"return_{n}_steps_{name}_std"] = float(np.std(returns))
    behaviour = [mean_action_return("2-halfcheetah", "2-halfcheetah-medium", seed, n) for seed in seeds]
    metrics[f"behaviour_return_{n}_steps_mean"] = float(np.mean(behaviour))
    print(json.dumps(metrics))
    args.dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run / WEIGHTS_FILE, args.dest / WEIGHTS_FILE)
    manifest = json.loads((run / MANIFEST_FILE).read_text())
    manifest["metrics"] = {k: v for k, v in manifest["metrics"].items() if not k.startswith("return_")}
    manifest["metrics"].update(metrics)
    (args.dest / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    load_artifact(args.dest)  # the bundled copy verifies (weights hash) and rebuilds
    summary = {"metrics": manifest["metrics"], "weights_bytes": (args.dest / WEIGHTS_FILE).stat().st_size,
               "wall_s": round(time.perf_counter() - t0, 1)}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
