"""Training: deterministic batches and schedule, resuming after an interruption, the CLI, COMAT beats MAT."""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors.torch
import torch
from helpers import random_tokens

from comat_core.artifact import load_artifact
from comat_core.cli import main
from comat_core.config import ModelConfig, TrainConfig
from comat_core.data.dataset import MultiAgentDataset
from comat_core.data.synthetic import make_coupled_dataset
from comat_core.errors import ArtifactError
from comat_core.training.train import batch_indices, lr_at, prepare, split_episodes, train


def tiny(dataset: MultiAgentDataset, **overrides: Any) -> ModelConfig:
    base: dict[str, Any] = dict(n_bins=8, n_embd=16, n_layer=1, n_head=2, dropout=0.1, context_len=2, horizon=1)
    base.update(overrides)
    return ModelConfig.for_env(dataset.env_spec(), **base)


@pytest.fixture(scope="module")
def small_dataset() -> MultiAgentDataset:
    return make_coupled_dataset(n_agents=2, obs_dim=2, act_dim=1, n_episodes=8, episode_len=12, seed=0)


class Interrupted(Exception):
    pass


def test_batch_indices_are_a_pure_function_of_seed_and_step() -> None:
    n, bs = 10, 4
    first = [batch_indices(s, bs, n, seed=3) for s in range(5)]
    again = [batch_indices(s, bs, n, seed=3) for s in range(5)]
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    flat = torch.cat(first).tolist()
    # consecutive slices of per-epoch permutations: each epoch's 10 indices are all distinct
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:20]) == list(range(10))
    assert not torch.equal(batch_indices(0, bs, n, seed=4), first[0])


def test_lr_warms_up_then_decays_to_the_floor() -> None:
    cfg = TrainConfig(learning_rate=1.0, warmup_fraction=0.1, min_lr_fraction=0.1, max_steps=100)
    lrs = [lr_at(s, 100, cfg) for s in range(100)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert all(a <= b for a, b in itertools.pairwise(lrs[:10]))
    assert all(a >= b for a, b in itertools.pairwise(lrs[9:]))
    assert lrs[-1] == pytest.approx(0.1, abs=1e-3)


def test_prepare_fits_the_tokenizer_on_training_episodes_only(small_dataset: MultiAgentDataset) -> None:
    cfg = TrainConfig(val_fraction=0.25, seed=1, max_steps=1)
    train_ep, val_ep = split_episodes(8, 0.25, 1)
    assert len(val_ep) == 2 and not set(train_ep) & set(val_ep) and len(train_ep) + len(val_ep) == 8
    data = prepare(small_dataset, tiny(small_dataset), cfg)
    assert data.val_episodes == sorted(val_ep.tolist())
    assert data.val is not None
    starts, ends = small_dataset.episode_bounds()
    # 12-step episodes with horizon 1: 11 windows each
    assert len(data.train) == 6 * 11 and len(data.val) == 2 * 11
    val_rows = {t for e in val_ep for t in range(starts[e], ends[e])}
    assert not set(data.train.t_s.tolist()) & val_rows
    assert set(data.val.t_s.tolist()) <= val_rows
    obs_train = np.concatenate([small_dataset.observations[starts[e]:ends[e]] for e in train_ep])
    np.testing.assert_allclose(data.tokenizer.edges[:, 0, 0], obs_train[:, :, 0].min(axis=0))


def test_same_seed_same_weights(tmp_path: Path, small_dataset: MultiAgentDataset) -> None:
    cfg = TrainConfig(batch_size=8, max_steps=4, eval_every=4, checkpoint_every=100, seed=2)
    a = train(small_dataset, tiny(small_dataset), cfg, tmp_path / "a", progress=False)
    b = train(small_dataset, tiny(small_dataset), cfg, tmp_path / "b", progress=False)
    wa = safetensors.torch.load_file(str(a.artifact_dir / "model.safetensors"))
    wb = safetensors.torch.load_file(str(b.artifact_dir / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.metrics["val_loss"] == b.metrics["val_loss"]


def test_resumed_run_continues_from_its_step_and_matches_an_uninterrupted_run(
    tmp_path: Path, small_dataset: MultiAgentDataset
) -> None:
    """A run killed between checkpoints restarts from the last one and ends bit-identical to one never stopped."""
    model_cfg = tiny(small_dataset)  # dropout 0.1: the RNG state must be restored too
    cfg = TrainConfig(batch_size=8, max_steps=6, eval_every=2, checkpoint_every=2, seed=0)
    straight = train(small_dataset, model_cfg, cfg, tmp_path / "straight", progress=False)

    def crash_at_step_4(record: dict[str, Any]) -> None:
        if record["step"] == 4:  # after step 4's update, before its checkpoint is written
            raise Interrupted

    run = tmp_path / "resumed"
    with pytest.raises(Interrupted):
        train(small_dataset, model_cfg, cfg, run, progress=False, on_log=crash_at_step_4)
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    assert state["step"] == 2
    assert not (run / "manifest.json").exists()

    logged: list[int] = []
    resumed = train(small_dataset, model_cfg, cfg, run, progress=False, on_log=lambda r: logged.append(r["step"]))
    assert logged == [4, 6]  # it went on from step 2, not from 0
    assert json.loads((run / "checkpoint" / "state.json").read_text())["step"] == 6
    w_straight = load_artifact(straight.artifact_dir).model.state_dict()
    w_resumed = load_artifact(resumed.artifact_dir).model.state_dict()
    for key, value in w_straight.items():
        assert torch.equal(value, w_resumed[key]), key
    assert resumed.metrics["val_loss"] == straight.metrics["val_loss"]

    # resuming a finished run does no more steps and keeps the weights
    again = train(small_dataset, model_cfg, cfg, run, progress=False, on_log=lambda r: logged.append(r["step"]))
    assert logged == [4, 6]
    assert torch.equal(load_artifact(again.artifact_dir).model.state_dict()["pos_emb"], w_straight["pos_emb"])


def test_resume_with_another_model_config_is_refused(tmp_path: Path, small_dataset: MultiAgentDataset) -> None:
    cfg = TrainConfig(batch_size=8, max_steps=2, eval_every=2, checkpoint_every=2)
    train(small_dataset, tiny(small_dataset), cfg, tmp_path / "run", progress=False)
    with pytest.raises(ArtifactError, match="different model config"):
        train(small_dataset, tiny(small_dataset, n_embd=32), cfg, tmp_path / "run", progress=False)
    with pytest.raises(ArtifactError, match="batch_size"):
        train(small_dataset, tiny(small_dataset), cfg.replace(batch_size=4), tmp_path / "run", progress=False)


def test_cli_trains_an_artifact_that_loads(tmp_path: Path, small_dataset: MultiAgentDataset,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    digest = small_dataset.save(tmp_path / "tiny.h5")
    out = tmp_path / "run"
    code = main([
        "train", "--dataset", str(tmp_path / "tiny.h5"), "--out", str(out), "--max-steps", "3",
        "--batch-size", "8", "--n-embd", "16", "--n-layer", "1", "--n-head", "2", "--n-bins", "8",
        "--context-len", "2", "--horizon", "1", "--context", "mlp", "--eval-every", "3", "--no-progress",
        "--threads", "1",
    ])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["artifact"] == str(out) and printed["steps"] == 3.0
    loaded = load_artifact(out)
    assert loaded.config.context == "mlp" and loaded.config.n_embd == 16
    assert loaded.manifest["dataset"]["sha256"] == digest
    assert loaded.manifest["train_config"]["max_steps"] == 3
    assert np.isfinite(loaded.manifest["metrics"]["val_loss"])
    tokens = random_tokens(loaded.config)
    logits, _ = loaded.model(tokens, torch.ones(2, loaded.config.window_steps, dtype=torch.bool))
    assert logits.shape[:3] == tokens.shape and torch.isfinite(logits).all()
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [3]


def test_cli_bad_dataset_path_exits_2_with_a_clear_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["train", "--dataset", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "run"), "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert "nope.h5" in err and "no such dataset file" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_comat_beats_mat_on_the_coupled_dataset(tmp_path: Path) -> None:
    """Same data, budget and seed: the neighbours' history (context) must lower the validation loss clearly.

    In fp32 on every machine: "auto" trains in bf16 where the CPU has it, and the margin is fp32's."""
    dataset = make_coupled_dataset(n_agents=3, n_episodes=200, episode_len=30, seed=0)
    cfg = TrainConfig(batch_size=64, max_steps=600, learning_rate=3e-3, val_fraction=0.25, eval_every=600,
                      checkpoint_every=10000, seed=0, precision="fp32")
    val: dict[str, float] = {}
    t0 = time.perf_counter()
    for context in ("attention", "none"):
        model_cfg = ModelConfig.for_env(dataset.env_spec(), n_bins=16, n_embd=32, n_layer=1, n_head=2, dropout=0.0,
                                        context_len=2, horizon=1, context=context)
        result = train(dataset, model_cfg, cfg, tmp_path / context, progress=False)
        val[context] = result.metrics["val_loss"]
    assert val["attention"] <= val["none"] - 0.04, (val, f"{time.perf_counter() - t0:.0f} s")


def test_ema_weights_are_shipped_and_resume_exactly(tmp_path: Path, small_dataset: MultiAgentDataset) -> None:
    """With ema_decay the artifact holds the moving average (not the last weights), and a run interrupted
    between checkpoints ends with the same average as an uninterrupted one."""
    model_cfg = ModelConfig.for_env(small_dataset.env_spec(), n_embd=16, n_layer=1, n_head=2, n_bins=8,
                                    context_len=2, horizon=1, dropout=0.0)
    cfg = TrainConfig(batch_size=8, max_steps=6, eval_every=2, checkpoint_every=2, ema_decay=0.9,
                      short_history=0.5, precision="fp32")
    straight = train(small_dataset, model_cfg, cfg, tmp_path / "straight", progress=False)

    def crash_at_step_4(record: dict[str, Any]) -> None:
        if record["step"] == 4:
            raise Interrupted

    with pytest.raises(Interrupted):
        train(small_dataset, model_cfg, cfg, tmp_path / "resumed", progress=False, on_log=crash_at_step_4)
    train(small_dataset, model_cfg, cfg, tmp_path / "resumed", progress=False)
    shipped = load_artifact(straight.artifact_dir).model.state_dict()
    last = safetensors.torch.load_file(str(tmp_path / "straight" / "checkpoint" / "model.safetensors"))
    assert any(not torch.equal(shipped[k], last[k]) for k in last)  # the average, not the last weights
    resumed = load_artifact(tmp_path / "resumed").model.state_dict()
    for key, value in shipped.items():
        assert torch.equal(resumed[key], value), key
