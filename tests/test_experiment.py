"""``comat experiment`` at the tiny scale: the whole grid on real MuJoCo data, results, resuming, the registry."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comat_core.cli import main as comat_main
from comat_core.errors import ComatError
from comat_core.registry import open_registry
from comat_lab.experiment import PRESETS, VARIANTS, Experiment, Options, Scale, grid, scale_with

pytestmark = pytest.mark.mujoco

TINY = PRESETS["tiny"]


def run(out: Path, scale: Scale = TINY) -> tuple[dict[str, Any], list[str]]:
    logs: list[str] = []
    doc = Experiment(out, scale, Options(progress=False, log=logs.append)).run()
    return doc, logs


def test_the_grid_orders_trained_variants_before_the_reused_model() -> None:
    scale = replace(TINY, variants=("COMAT-BC", "MAT", "COMAT"), seeds=(0, 1))
    keys = [c.key for c in grid(scale)]
    assert keys == [f"2-halfcheetah/medium/{v}/s{s}" for s in (0, 1) for v in ("COMAT", "MAT", "COMAT-BC")]
    assert {v: (VARIANTS[v].context, VARIANTS[v].mode) for v in VARIANTS} == {
        "COMAT": ("attention", "beam"), "COMAT-MLP": ("mlp", "beam"), "MAT": ("none", "beam"),
        "COMAT-BC": ("attention", "greedy"), "BC-MLP": ("bc-mlp", "greedy")}
    with pytest.raises(ComatError, match="unknown variant"):
        grid(replace(TINY, variants=("COMAT-XL",)))


def test_tiny_grid_writes_results_publishes_models_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    doc, logs = run(out)
    assert doc["complete"] and (doc["cells_done"], doc["cells_total"]) == (4, 4)
    assert json.loads((out / "results.json").read_text()) == doc
    row = doc["table"]["2-halfcheetah/medium"]
    assert row["dataset"]["transitions"] == 2 * 1000 and "behaviour_capped_mean" in row["dataset"]
    for variant in ("COMAT", "MAT", "COMAT-BC", "BC-MLP"):
        assert row[variant]["seeds"] == 1 and row[variant]["return"]["n"] == 1
    md = (out / "results.md").read_text()
    assert "| Task | Dataset | Behaviour | COMAT | MAT | COMAT-BC | BC-MLP |" in md and "(complete)" in md
    assert "| 2-halfcheetah | medium |" in md

    # COMAT-BC plans the COMAT model greedily: two sequence models for three variants, the same weights; and
    # the BC-MLP baseline on the same split, evaluated in-process, not published
    assert sorted(doc["trained"]) == ["2-halfcheetah/medium/attention/s0", "2-halfcheetah/medium/bc-mlp/s0",
                                      "2-halfcheetah/medium/none/s0"]
    assert sum(m.startswith("training") for m in logs) == 3
    assert doc["cells"]["2-halfcheetah/medium/BC-MLP/s0"]["model"].endswith("bc-mlp-s0")
    registry = open_registry()
    comat, bc, mat = (registry.resolve(f"exp-2-halfcheetah-medium-{v}-s0") for v in ("COMAT", "COMAT-BC", "MAT"))
    assert comat.weights_sha256 == bc.weights_sha256 != mat.weights_sha256
    for version in (comat, bc, mat):
        assert {"val_loss", "eval_return_mean", "eval_return_std", "eval_normalized_mean"} <= set(version.metrics)
        assert version.tags["variant"] in ("COMAT", "COMAT-BC", "MAT")
    assert doc["cells"]["2-halfcheetah/medium/COMAT-BC/s0"]["eval"]["planner_resolved"]["mode"] == "greedy"
    assert doc["cells"]["2-halfcheetah/medium/COMAT/s0"]["eval"]["planner_resolved"]["beam_width"] == 4

    # a rerun skips every finished cell: nothing is trained, evaluated or published again
    finished = {k: c["finished_at"] for k, c in doc["cells"].items()}
    again, logs = run(out)
    assert {k: c["finished_at"] for k, c in again["cells"].items()} == finished
    assert "4 already done" in logs[0] and len(logs) == 1
    assert [v.version for v in registry.versions("exp-2-halfcheetah-medium-COMAT-s0")] == [1]

    # an interrupted run resumes at the first unfinished cell and reuses the trained models
    state = json.loads((out / "state.json").read_text())
    del state["cells"]["2-halfcheetah/medium/COMAT-BC/s0"]
    (out / "state.json").write_text(json.dumps(state))
    resumed, logs = run(out)
    assert resumed["complete"] and logs[1] == "[4/4] 2-halfcheetah/medium/COMAT-BC/s0"
    assert not any(m.startswith(("training", "building")) for m in logs)
    assert resumed["cells"]["2-halfcheetah/medium/COMAT/s0"]["finished_at"] == finished["2-halfcheetah/medium/COMAT/s0"]


def test_resuming_with_other_settings_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    run(out, replace(TINY, variants=("COMAT-BC",)))
    with pytest.raises(ComatError, match="eval_episodes"):
        Experiment(out, replace(TINY, variants=("COMAT-BC",), eval_episodes=2), Options(progress=False))


def test_partial_results_are_marked(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    experiment = Experiment(out, TINY, Options(progress=False, log=lambda _: None))
    first = experiment.cells[0]
    experiment.state.cells[first.key] = {**experiment.run_cell(first), "finished_at": 0.0}
    doc = experiment.write_results()
    assert not doc["complete"] and doc["cells_done"] == 1
    md = (out / "results.md").read_text()
    assert "PARTIAL: 1 of 4 cells" in md and "(pending)" in md


def test_scale_overrides_are_recorded() -> None:
    scale = scale_with("cpu", seeds=(0,), eval_episodes=None)
    assert scale.seeds == (0,) and scale.eval_episodes == PRESETS["cpu"].eval_episodes
    assert scale.notes[-1] == "overridden: seeds = (0,)"
    with pytest.raises(ComatError, match="unknown scale"):
        scale_with("huge")


def test_cli_dry_run_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert comat_main(["experiment", "--scale", "cpu", "--dry-run", "--seeds", "3"]) == 0
    printed = json.loads(capsys.readouterr().out)
    variants = ("COMAT", "COMAT-MLP", "MAT", "COMAT-BC", "BC-MLP")
    assert printed["cells"] == [f"2-halfcheetah/{q}/{v}/s3" for q in ("medium", "expert") for v in variants]
    assert printed["scale"]["train"]["max_steps"] == 4500 and printed["scale"]["eval_max_steps"] is None
    assert printed["scale"]["model"]["n_embd"] == 64
    with pytest.raises(SystemExit):
        comat_main(["experiment", "--help"])
    assert "COMAT-BC" in capsys.readouterr().out
    assert comat_main(["experiment", "--dry-run", "--workers", "0"]) == 2
    assert "--workers: must be at least 1" in capsys.readouterr().err


@pytest.mark.smax
def test_a_smax_grid_builds_its_data_in_batches_and_trains_the_shared_bc_mlp(tmp_path: Path) -> None:
    from comat_core.data.dataset import MultiAgentDataset
    from comat_core.data.smax_batch import build_smax_batched
    from comat_core.planning.bc_policy import BCPolicy

    smax = PRESETS["smax-cpu"]
    assert smax.dataset_batch > 0 and smax.bc_mlp["shared"] is True
    scale = replace(smax, envs=("5m_vs_6m",), qualities=("good",), variants=("BC-MLP",), seeds=(0,), dataset_episodes=3,
                    dataset_batch=2, eval_episodes=2, bc_mlp=dict(smax.bc_mlp, hidden=16, max_steps=20))
    doc, logs = run(tmp_path / "exp", scale)
    assert doc["complete"] and any(m.startswith("building dataset 5m_vs_6m good") for m in logs)
    data = MultiAgentDataset.load(tmp_path / "exp" / doc["table"]["5m_vs_6m/good"]["dataset"]["path"])
    assert data.sha256() == build_smax_batched("5m_vs_6m", "good", 3, seed=0, batch=2).sha256()
    cell = doc["cells"]["5m_vs_6m/good/BC-MLP/s0"]
    assert BCPolicy.load(tmp_path / "exp" / cell["model"]).meta["config"]["shared"] is True
    assert cell["eval"]["n_episodes"] == 2 and 0.0 <= cell["eval"]["win_rate"] <= 1.0
    # 5m_vs_6m's enemies are marines: its battles are also on SMAC's 0-20 scale, in the cell and in the table
    smac = [e["smac_return"] for e in cell["eval"]["episodes"]]
    assert cell["eval"]["smac_return_mean"] == pytest.approx(np.mean(smac)) and all(0 <= v <= 20 for v in smac)
    assert doc["table"]["5m_vs_6m/good"]["BC-MLP"]["smac_return"]["mean"] == pytest.approx(np.mean(smac))
    assert "SMAC scale" in (tmp_path / "exp" / "results.md").read_text()
