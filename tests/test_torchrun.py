"""Training under torchrun: the README's ``torchrun --nproc_per_node 2 -m comat_core.cli train ...`` runs as
written (gloo on the CPU), both ranks end with the same weights, and only rank 0 writes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from comat_core.data.synthetic import make_coupled_dataset

TORCHRUN = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or shutil.which("torchrun")


@pytest.mark.skipif(TORCHRUN is None, reason="torchrun is not installed beside this Python")
def test_two_ranks_train_the_same_weights_and_only_rank_0_writes(tmp_path: Path) -> None:
    make_coupled_dataset(n_episodes=6, episode_len=20).save(tmp_path / "data.h5")
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    cmd = [str(TORCHRUN), "--standalone", "--nproc_per_node", "2", "-m", "comat_core.cli", "train",
           "--dataset", str(tmp_path / "data.h5"), "--out", str(out), "--max-steps", "6", "--batch-size", "8",
           "--n-embd", "16", "--n-layer", "1", "--n-head", "2", "--n-bins", "16", "--context-len", "1",
           "--horizon", "1", "--eval-every", "3", "--checkpoint-every", "3", "--precision", "fp32", "--no-progress"]
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    printed = [line for line in done.stdout.splitlines() if line.startswith('{ "artifact"') or '"artifact"' in line]
    assert len(printed) == 1, done.stdout  # one summary, from rank 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["metrics"]["ranks"] == 2.0
    assert manifest["metrics"]["ranks_same_weights"] == 1.0
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [3, 6]  # each record once: rank 1 wrote none
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint", "manifest.json", "metrics.jsonl",
                                                     "model.safetensors"]
