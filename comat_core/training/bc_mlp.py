"""Training BC-MLP (:mod:`comat_core.model.bc_mlp`): mean-squared error on continuous actions, cross-entropy over
the action set on discrete ones; no history, no context, no search. It is trained on the same episode split as
:func:`comat_core.training.train.train` (``split_episodes`` with the same seed and validation fraction), so a
BC-MLP row and a COMAT row of a results table saw the same data."""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from comat_core.bc_artifact import save_bc_mlp
from comat_core.config import BCConfig
from comat_core.data.dataset import MultiAgentDataset
from comat_core.model.bc_mlp import BCMLP


@dataclass
class BCTrainResult:
    artifact_dir: Path
    metrics: dict[str, float]


def _targets(dataset: MultiAgentDataset, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    obs = torch.as_tensor(dataset.observations[rows], dtype=torch.float32)
    act = dataset.actions[rows]
    return obs, torch.as_tensor(act, dtype=torch.int64 if dataset.discrete else torch.float32)


def _loss(model: BCMLP, obs: torch.Tensor, act: torch.Tensor, discrete: bool) -> torch.Tensor:
    out = model(obs)
    if discrete:
        return F.cross_entropy(out.flatten(0, 1), act.flatten())
    return F.mse_loss(out, act)


def train_bc_mlp(
    dataset: MultiAgentDataset,
    config: BCConfig,
    out_dir: str | os.PathLike[str],
    *,
    progress: bool = True,
    threads: int | None = None,
) -> BCTrainResult:
    """Train BC-MLP on the training episodes of ``dataset`` and write its artifact to ``out_dir``."""
    from tqdm.auto import tqdm

    from comat_core.training.train import split_episodes

    if threads:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    torch.manual_seed(config.seed)
    spec = dataset.env_spec()
    starts, ends = dataset.episode_bounds()
    train_ep, val_ep = split_episodes(len(starts), config.val_fraction, config.seed)
    train_rows = np.concatenate([np.arange(starts[e], ends[e]) for e in train_ep])
    obs, act = _targets(dataset, train_rows)
    out_dim = spec.n_actions if spec.discrete else spec.act_dim
    model = BCMLP(spec.n_agents, spec.obs_dim, out_dim, config.hidden, config.layers, config.shared)
    pooled = (0, 1) if config.shared else 0  # shared: one standardization, so like observations map alike
    std = obs.std(dim=pooled)
    model.obs_mean.copy_(obs.mean(dim=pooled).expand_as(model.obs_mean))
    model.obs_std.copy_(torch.where(std > 1e-6, std, 1.0).expand_as(model.obs_std))  # a constant feature: 1
    val = None
    if len(val_ep):
        val = _targets(dataset, np.concatenate([np.arange(starts[e], ends[e]) for e in val_ep]))
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    gen = torch.Generator().manual_seed(config.seed)
    history: list[dict[str, float]] = []
    bar = tqdm(total=config.max_steps, disable=not progress, desc="bc-mlp", unit="step", dynamic_ncols=True)
    for step in range(config.max_steps):
        lr = config.learning_rate * 0.5 * (1 + math.cos(math.pi * step / config.max_steps))
        for group in optimizer.param_groups:
            group["lr"] = lr
        index = torch.randint(0, obs.shape[0], (config.batch_size,), generator=gen)
        loss = _loss(model, obs[index], act[index], spec.discrete)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        bar.update()
        if (step + 1) % config.eval_every == 0 or step + 1 == config.max_steps:
            record = {"step": float(step + 1), "train_loss": float(loss.detach())}
            if val is not None:
                with torch.no_grad():
                    record["val_loss"] = float(_loss(model, val[0], val[1], spec.discrete))
            history.append(record)
            bar.set_postfix(loss=f"{record.get('val_loss', record['train_loss']):.4f}")
    bar.close()
    metrics = {**history[-1], "wall_time_s": time.perf_counter() - t0}
    meta_extra = {
        "dataset": {"sha256": dataset.sha256(), "quality": dataset.metadata.get("quality", "unknown"),
                    "val_episodes": [int(e) for e in val_ep]},
        "history": history,
    }
    out = save_bc_mlp(out_dir, model, spec, config, metrics, meta_extra)
    return BCTrainResult(out, metrics)
