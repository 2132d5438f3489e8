"""`make demo`'s script on a fresh registry: bundled model published, served, one short episode over gRPC."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


def random_return(steps: int, seed: int, rng_seed: int) -> float:
    """Uniform random actions' return over the first ``steps`` steps of 2-halfcheetah's episode ``seed``."""
    import numpy as np

    from comat_core.data.build import random_actor
    from comat_core.envs import make_env

    rng = np.random.default_rng(rng_seed)
    with make_env("2-halfcheetah") as env:
        env.reset(seed=seed)
        return sum(env.step(random_actor(env, rng)).reward for _ in range(steps))


@pytest.mark.mujoco
@pytest.mark.slow
def test_the_demo_serves_the_bundled_model_and_plays_an_episode() -> None:
    """50 steps of the episode, greedy and by beam search: the bundled model runs forward, at least half as far
    as the medium behaviour policy it was trained on, and far beyond what random actions do in those steps."""
    home = Path(os.environ["COMAT_HOME"])
    steps = 50
    run = subprocess.run(
        [sys.executable, "-m", "comat_eval.demo", "--steps", str(steps), "--beam-width", "4"],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert "the bundled model is halfcheetah-medium:1" in run.stdout
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["model"] == "halfcheetah-medium:1"
    assert summary["transport"] == "grpc"
    assert summary["steps"] == steps
    behaviour = summary["behaviour_return"]
    best_random = max(random_return(steps, 0, r) for r in range(5))  # about -15 on average
    assert behaviour > best_random + 50, (behaviour, best_random)  # the yardstick itself runs forward
    for planned in ("greedy_return", "beam4/h2_return"):
        assert summary[planned] >= 0.5 * behaviour and summary[planned] > best_random + 50, (summary, best_random)
    assert (home / "registry" / "index.sqlite").is_file()


def test_the_demo_finds_the_bundled_version_without_moving_default(tmp_path: Path) -> None:
    """A registry whose halfcheetah-medium@default is another model keeps it; the demo plans with the bundled one."""
    from servers import tiny_artifact

    from comat_core.bundled import BUNDLED_NAME, bundled_version
    from comat_core.registry import open_registry

    registry = open_registry(tmp_path / "home")
    other = registry.publish(tiny_artifact(tmp_path / "other"), BUNDLED_NAME, aliases=("default",))
    found = bundled_version(registry)
    assert found is not None and found.version == other.version + 1
    assert registry.resolve(f"{BUNDLED_NAME}@default").version == other.version
    again = bundled_version(registry)  # content-addressed: the same weights are the same version
    assert again is not None and again.version == found.version
    fresh = bundled_version(open_registry(tmp_path / "new"))
    assert fresh is not None and "default" in fresh.aliases
