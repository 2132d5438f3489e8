"""`make demo`'s script on a fresh registry: bundled model published, served, one short episode over gRPC."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.mujoco
@pytest.mark.slow
def test_the_demo_serves_the_bundled_model_and_plays_an_episode() -> None:
    home = Path(os.environ["COMAT_HOME"])
    run = subprocess.run(
        [sys.executable, "-m", "client.demo", "--steps", "4", "--beam-width", "4"],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert "published the bundled model as halfcheetah-medium@default" in run.stdout
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["model"] == "halfcheetah-medium:1"
    assert summary["transport"] == "grpc"
    assert summary["steps"] == 4
    assert isinstance(summary["behaviour_return"], float)
    assert isinstance(summary["greedy_return"], float) and isinstance(summary["beam4/h2_return"], float)
    assert (home / "registry" / "index.sqlite").is_file()
