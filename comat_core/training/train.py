"""Training on the paper's objective (eq. 5), single process or under ``torchrun``.

Batches are a pure function of (seed, step), so a resumed run sees exactly the batches it would have seen.
Under ``torchrun`` (WORLD_SIZE > 1) each rank takes its share of every batch, gradients are averaged by
DistributedDataParallel and only rank 0 writes checkpoints and the artifact.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from comat_core.artifact import save_artifact, weights_bytes
from comat_core.config import ModelConfig, TrainConfig
from comat_core.data.dataset import MultiAgentDataset
from comat_core.hardware import resolve_precision
from comat_core.model import COMAT
from comat_core.tokenizer import Tokenizer, constant_obs_columns, dataset_columns
from comat_core.training.checkpoint import load_checkpoint, save_checkpoint
from comat_core.training.windows import WindowSampler, column_weights, history_drops, window_starts

LogFn = Callable[[dict[str, Any]], None]


@dataclass
class Prepared:
    tokenizer: Tokenizer
    config: ModelConfig
    """The model's config: its ``obs_dim`` is the tokenizer's observation tokens (constant columns dropped)."""
    train: WindowSampler
    val: WindowSampler | None
    val_episodes: list[int] = field(default_factory=list)


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices for training and validation (at least one of each when possible)."""
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = round(val_fraction * n_episodes)
    if val_fraction > 0 and n_episodes >= 2:
        n_val = min(max(n_val, 1), n_episodes - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def prepare(dataset: MultiAgentDataset, config: ModelConfig, train: TrainConfig) -> Prepared:
    """Fit the tokenizer on the training episodes, tokenize everything and index the windows of both splits."""
    rtg = dataset.values(train.value_target, train.rtg_discount)
    columns = dataset_columns(dataset.observations, dataset.actions, dataset.rewards, rtg)
    starts, ends = dataset.episode_bounds()
    train_ep, val_ep = split_episodes(len(starts), train.val_fraction, train.seed)
    rows = np.concatenate([np.arange(starts[e], ends[e]) for e in train_ep])
    # columns constant over the whole dataset (validation episodes included) drop out losslessly
    drop = False if train.keep_constant_columns else constant_obs_columns(dataset.observations)
    tokenizer = Tokenizer.fit(columns[rows], config.obs_dim, config.act_dim, config.n_bins, config.n_actions, drop)
    tokens = tokenizer.encode(columns)
    config = config.replace(obs_dim=tokenizer.n_obs_tokens)

    def sampler(episodes: np.ndarray) -> WindowSampler | None:
        t_s, ep = window_starts(starts[episodes], ends[episodes], config.horizon)
        return WindowSampler(tokens, t_s, ep, config) if len(t_s) else None

    train_sampler = sampler(train_ep)
    if train_sampler is None:
        raise ValueError(f"no training windows: every episode is shorter than horizon + 1 = {config.horizon + 1} steps")
    return Prepared(tokenizer, config, train_sampler, sampler(val_ep), [int(e) for e in val_ep])


@functools.lru_cache(maxsize=2)
def _epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    # Cached: every step of an epoch slices the same permutation; drawing it anew per step costs O(n).
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))


def batch_indices(step: int, batch_size: int, n: int, seed: int) -> torch.Tensor:
    """The window indices of global batch ``step``: consecutive slices of per-epoch permutations."""
    out: list[int] = []
    pos = step * batch_size
    while len(out) < batch_size:
        epoch, offset = divmod(pos, n)
        take = _epoch_permutation(n, seed, epoch)[offset : offset + batch_size - len(out)]
        out.extend(take.tolist())
        pos += len(take)
    return torch.tensor(out)


def batch_windows(step: int, train: TrainConfig, n: int, starts: torch.Tensor, context_len: int
                  ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Batch ``step``'s window positions, a ``start_fraction`` of them replaced by draws from ``starts`` (the
    windows near episode starts), and how many history steps each drops (``short_history``; None: none).
    A pure function of (seed, step, settings), so a resumed run sees the batches it would have seen."""
    index = batch_indices(step, train.batch_size, n, train.seed)
    gen = torch.Generator().manual_seed(train.seed * 1_000_003 + step + 1)
    n_start = round(train.start_fraction * len(index))
    if n_start and len(starts):
        index[:n_start] = starts[torch.randint(0, len(starts), (n_start,), generator=gen)]
    return index, history_drops(len(index), context_len, train.short_history, gen)


def lr_at(step: int, total: int, train: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to ``min_lr_fraction`` of the peak."""
    warmup = max(1, int(train.warmup_fraction * total))
    if step < warmup:
        return train.learning_rate * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    floor = train.min_lr_fraction
    return train.learning_rate * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


def make_optimizer(model: torch.nn.Module, train: TrainConfig) -> torch.optim.AdamW:
    decay = [p for p in model.parameters() if p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": train.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=train.learning_rate, betas=tuple(train.betas))  # type: ignore[arg-type]


def total_steps(n_windows: int, train: TrainConfig) -> int:
    if train.max_steps > 0:
        return train.max_steps
    return max(1, math.ceil(train.epochs * n_windows / train.batch_size))


def autocast(train: TrainConfig, device: torch.device) -> Any:
    if resolve_precision(train.precision, device) == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return nullcontext()


@torch.no_grad()
def evaluate(model: COMAT, sampler: WindowSampler, train: TrainConfig, device: torch.device) -> float:
    """Mean loss over up to ``eval_batches`` fixed batches of ``sampler``."""
    was_training = model.training
    model.eval()
    weights = column_weights(model.config, train.action_weight, train.reward_weight, train.value_weight).to(device)
    losses = []
    n_batches = min(train.eval_batches, math.ceil(len(sampler) / train.batch_size))
    for b in range(n_batches):
        index = torch.arange(b * train.batch_size, min(len(sampler), (b + 1) * train.batch_size))
        batch = sampler.gather(index).to(device)
        with autocast(train, device):
            _, loss = model(batch.tokens, batch.step_valid, weights, all_logits=False)
        losses.append(float(loss))
    model.train(was_training)
    return float(np.mean(losses))


class Distributed:
    """torchrun's environment, or a single process."""

    def __init__(self, device: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.world > 1:
            self.device = torch.device("cuda", self.local_rank)
            torch.cuda.set_device(self.device)
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if self.device.type == "cuda" else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def same_weights(self, model: torch.nn.Module) -> bool:
        """Whether every rank holds these weights bit for bit (DistributedDataParallel keeps them in step; a rank
        that drifted would ship a model no other rank trained). Every rank must call it."""
        digest = hashlib.sha256(weights_bytes(model)).hexdigest()
        if self.world == 1:
            return True
        digests: list[str | None] = [None] * self.world
        dist.all_gather_object(digests, digest)
        return len(set(digests)) == 1

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


@dataclass
class TrainResult:
    artifact_dir: Path
    metrics: dict[str, float]
    steps: int


def train(
    dataset: MultiAgentDataset,
    model_config: ModelConfig,
    train_config: TrainConfig,
    out_dir: str | os.PathLike[str],
    *,
    progress: bool = True,
    resume: bool = True,
    on_log: LogFn | None = None,
) -> TrainResult:
    """Train COMAT on ``dataset``; write checkpoints under ``out_dir/checkpoint`` and the artifact to ``out_dir``."""
    out = Path(out_dir)
    env = Distributed(train_config.device)
    torch.manual_seed(train_config.seed + env.rank)
    data = prepare(dataset, model_config, train_config)
    model_config = data.config  # the tokens' shape: fewer observation tokens where columns are constant
    model = COMAT(model_config).to(env.device)
    optimizer = make_optimizer(model, train_config)
    ema = copy.deepcopy(model).requires_grad_(False) if train_config.ema_decay > 0 else None
    start = 0
    history: list[dict[str, Any]] = []
    if resume and (out / "checkpoint").exists():
        start, history = load_checkpoint(out / "checkpoint", model, optimizer, model_config, train_config, ema)
    shipped = ema if ema is not None else model
    wrapped: torch.nn.Module = model
    if env.world > 1:
        wrapped = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[env.device] if env.device.type == "cuda" else None
        )
    steps = total_steps(len(data.train), train_config)
    dataset_info = {
        "name": dataset.metadata.get("name", dataset.metadata.get("env", "unknown")),
        "quality": dataset.metadata.get("quality", "unknown"),
        "sha256": dataset.sha256(),
        "val_episodes": data.val_episodes,
    }

    def snapshot(step: int, metrics: dict[str, float]) -> None:
        save_artifact(out / "snapshots" / f"step-{step:06d}", shipped, data.tokenizer, dataset.env_spec(),
                      dataset=dataset_info, train_config=train_config.to_dict(), metrics=metrics)

    loop = _Loop(model, wrapped, optimizer, data, train_config, env, out, steps, history, on_log, snapshot, ema)
    try:
        final = loop.run(start, progress and env.main)
        if env.world > 1:
            final["ranks"] = float(env.world)
            final["ranks_same_weights"] = float(env.same_weights(shipped))
        result = TrainResult(out, final, steps)
        if env.main:
            save_artifact(
                out,
                shipped,
                data.tokenizer,
                dataset.env_spec(),
                dataset=dataset_info,
                train_config=train_config.to_dict(),
                metrics=final,
            )
        env.barrier()
        return result
    finally:
        env.close()


class _Loop:
    """The optimisation loop, split out of :func:`train` to keep both readable."""

    def __init__(
        self,
        model: COMAT,
        wrapped: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        data: Prepared,
        cfg: TrainConfig,
        env: Distributed,
        out: Path,
        steps: int,
        history: list[dict[str, Any]],
        on_log: LogFn | None,
        snapshot: Callable[[int, dict[str, float]], None] | None = None,
        ema: COMAT | None = None,
    ) -> None:
        self.model, self.wrapped, self.optimizer, self.data = model, wrapped, optimizer, data
        self.cfg, self.env, self.out, self.steps, self.history, self.on_log = cfg, env, out, steps, history, on_log
        self.snapshot, self.ema = snapshot, ema
        self.starts = data.train.near_start(cfg.start_steps) if cfg.start_fraction > 0 else torch.zeros(0)
        self.ema_pairs: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None
        if ema is not None:
            self.ema_pairs = ([p.data for p in ema.parameters()], [p.data for p in model.parameters()])
        self.weights = column_weights(model.config, cfg.action_weight, cfg.reward_weight, cfg.value_weight).to(
            env.device
        )
        self.tokens_per_window = model.config.n_agents * model.config.block_size

    def step(self, step: int) -> float:
        cfg, env = self.cfg, self.env
        for group in self.optimizer.param_groups:
            group["lr"] = lr_at(step, self.steps, cfg)
        index, drops = batch_windows(step, cfg, len(self.data.train), self.starts, self.model.config.context_len)
        mine = slice(env.rank, None, env.world)
        batch = self.data.train.gather(index[mine], None if drops is None else drops[mine]).to(env.device)
        with autocast(cfg, env.device):
            _, loss = self.wrapped(batch.tokens, batch.step_valid, self.weights, all_logits=False)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        if self.ema_pairs is not None:
            decay = min(cfg.ema_decay, (1 + step) / (10 + step))
            torch._foreach_lerp_(self.ema_pairs[0], self.ema_pairs[1], 1.0 - decay)
        return float(loss.detach())

    def log(self, record: dict[str, Any]) -> None:
        self.history.append(record)
        if self.env.main:
            with open(self.out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
        if self.on_log is not None:
            self.on_log(record)

    def validate(self) -> float | None:
        if self.data.val is None:
            return None
        return evaluate(self.ema if self.ema is not None else self.model, self.data.val, self.cfg, self.env.device)

    def run(self, start: int, progress: bool) -> dict[str, float]:
        from tqdm.auto import tqdm

        self.out.mkdir(parents=True, exist_ok=True)
        self.wrapped.train()
        bar = tqdm(total=self.steps, initial=start, disable=not progress, desc="train", unit="step", dynamic_ncols=True)
        t0, ema, tok_s = time.perf_counter(), None, 0.0
        elapsed0 = float(self.history[-1].get("elapsed_s", 0.0)) if self.history else 0.0  # training time before
        for step in range(start, self.steps):
            t = time.perf_counter()
            loss = self.step(step)
            tok_s = self.tokens_per_window * self.cfg.batch_size / max(time.perf_counter() - t, 1e-9)
            ema = loss if ema is None else 0.95 * ema + 0.05 * loss
            bar.set_postfix(loss=f"{ema:.3f}", tok_s=f"{tok_s:,.0f}")
            bar.update()
            done = step + 1
            if done % self.cfg.eval_every == 0 or done == self.steps:
                self.log(
                    {
                        "step": done,
                        "train_loss": ema,
                        "val_loss": self.validate(),
                        "lr": lr_at(step, self.steps, self.cfg),
                        "tokens_per_s": tok_s,
                        "elapsed_s": elapsed0 + time.perf_counter() - t0,
                    }
                )
            every = self.cfg.snapshot_every
            if self.env.main and self.snapshot is not None and every and done % every == 0:
                self.snapshot(done, {"step": float(done), "elapsed_s": elapsed0 + time.perf_counter() - t0})
            if self.env.main and (done % self.cfg.checkpoint_every == 0 or done == self.steps):
                save_checkpoint(self.out / "checkpoint", self.model, self.optimizer, done, self.history, self.cfg,
                                self.ema)
        bar.close()
        last = self.history[-1] if self.history else {}
        metrics = {"steps": float(self.steps), "wall_time_s": time.perf_counter() - t0, "tokens_per_s": tok_s}
        for key in ("train_loss", "val_loss"):
            if last.get(key) is not None:
                metrics[key] = float(last[key])
        return metrics
