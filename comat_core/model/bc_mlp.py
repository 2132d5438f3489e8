"""BC-MLP: the sanity baseline every offline RL library reports beside its sequence models.

Each agent has its own MLP from its current local observation (standardized with the training split's mean and
standard deviation) to its action: mean-squared error on continuous actions, cross-entropy over the action set
(with the legal mask at plan time) on discrete ones. No history, no context, no search. With ``shared`` the agents
share one MLP (parameter sharing, as SMAC baselines train teams of like units), fed each agent's observation and
a one-hot of its index, standardized with statistics pooled over the agents. It is trained on the
same episode split as :func:`comat_core.training.train.train` (``split_episodes`` with the same seed and validation
fraction), so a BC-MLP row and a COMAT row of a results table saw the same data.

Artifacts are a directory with ``bc_mlp.safetensors`` (weights and normalization) and ``bc_mlp.json`` (format,
sizes, env spec, training config and metrics); nothing is unpickled. :class:`BCPolicy` answers the planner's
``plan`` call, so the same episode loop evaluates both.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from comat_core.config import EnvSpec, _DictMixin
from comat_core.data.dataset import MultiAgentDataset
from comat_core.episode import AgentState
from comat_core.errors import ArtifactError
from comat_core.planning.planner import AgentPlan, JointPlan, PlannerConfig

FORMAT = "comat.bc_mlp/1"
WEIGHTS = "bc_mlp.safetensors"
META = "bc_mlp.json"


@dataclass(frozen=True)
class BCConfig(_DictMixin):
    """BC-MLP's sizes and training; the defaults train in a few minutes on 2 CPU cores."""

    hidden: int = 256
    layers: int = 2
    """Hidden layers (ReLU)."""
    batch_size: int = 256
    learning_rate: float = 1e-3
    weight_decay: float = 0.0
    max_steps: int = 20_000
    val_fraction: float = 0.1
    """The same meaning (and, at the same value and seed, the same split) as TrainConfig.val_fraction."""
    eval_every: int = 1000
    seed: int = 0
    shared: bool = False
    """One MLP for all agents, fed the agent's observation and a one-hot of its index (parameter sharing). For
    teams of like units (SMAX: five marines see the same kind of features); MuJoCo sub-bodies observe different
    joints, so there each agent keeps its own MLP."""

    def __post_init__(self) -> None:
        for name in ("hidden", "layers", "batch_size", "max_steps", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.learning_rate <= 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")


class BCMLP(nn.Module):
    """One MLP per agent (or one for all with ``shared``), run for all agents at once: observations
    (B, A, obs_dim) -> (B, A, out)."""

    def __init__(self, n_agents: int, obs_dim: int, out_dim: int, hidden: int, layers: int,
                 shared: bool = False) -> None:
        super().__init__()
        self.n_agents, self.shared = n_agents, shared
        sizes = [obs_dim + (n_agents if shared else 0)] + [hidden] * layers + [out_dim]
        nets = 1 if shared else n_agents
        self.weights = nn.ParameterList(
            nn.Parameter(torch.randn(nets, i, o) * math.sqrt(2.0 / i)) for i, o in itertools.pairwise(sizes)
        )
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(nets, o)) for o in sizes[1:])
        self.obs_mean: torch.Tensor
        self.obs_std: torch.Tensor
        self.register_buffer("obs_mean", torch.zeros(n_agents, obs_dim))
        self.register_buffer("obs_std", torch.ones(n_agents, obs_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs - self.obs_mean) / self.obs_std
        a = self.n_agents
        if self.shared:  # the agent's index, one-hot, beside its observation
            x = torch.cat([x, torch.eye(a, dtype=x.dtype, device=x.device).expand(x.shape[0], a, a)], dim=-1)
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.einsum("bai,aio->bao", x, w.expand(a, -1, -1)) + b
            if k < len(self.weights) - 1:
                x = F.relu(x)
        return x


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


def save_bc_mlp(
    out_dir: str | os.PathLike[str], model: BCMLP, spec: EnvSpec, config: BCConfig, metrics: dict[str, float],
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write the weights, then the JSON (last, so a complete JSON means a complete artifact)."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()}, str(out / WEIGHTS),
              metadata={"format": FORMAT})
    meta = {"format": FORMAT, "env": spec.to_dict(), "config": config.to_dict(), "metrics": metrics, **(extra or {})}
    (out / META).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return out


def is_bc_mlp(path: str | os.PathLike[str]) -> bool:
    return (Path(path) / META).exists()


class BCPolicy:
    """A trained BC-MLP that answers :meth:`comat_core.planning.planner.Planner.plan`'s call (the planner settings are
    ignored: it has no search). It reads each agent's current observation only."""

    history_len = 0

    def __init__(self, model: BCMLP, spec: EnvSpec, meta: dict[str, Any]) -> None:
        self.model = model.eval().requires_grad_(False)
        self.spec = spec
        self.meta = meta

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> BCPolicy:
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        p = Path(path)
        try:
            meta = json.loads((p / META).read_text())
            tensors = load_file(str(p / WEIGHTS))
        except (OSError, json.JSONDecodeError, SafetensorError) as exc:
            raise ArtifactError(f"{p}: not a readable BC-MLP artifact ({exc})") from exc
        if meta.get("format") != FORMAT:
            raise ArtifactError(f"{p / META}: expected format {FORMAT!r}, got {meta.get('format')!r}")
        spec, config = EnvSpec.from_dict(meta["env"]), BCConfig.from_dict(meta["config"])
        model = BCMLP(spec.n_agents, spec.obs_dim, spec.n_actions if spec.discrete else spec.act_dim,
                      config.hidden, config.layers, config.shared)
        try:
            model.load_state_dict(tensors, strict=True)
        except RuntimeError as exc:
            raise ArtifactError(f"{p}: weights do not fit the config ({exc})") from exc
        return cls(model, spec, meta)

    @torch.inference_mode()
    def plan(self, requests: list[list[AgentState]], config: PlannerConfig | None = None, *,
             seeds: Sequence[int | None] | None = None, only: Sequence[Sequence[int] | None] | None = None,
             ) -> list[JointPlan]:
        del config, seeds  # no search, nothing random
        obs = torch.as_tensor(np.array([[a.observation for a in agents] for agents in requests]), dtype=torch.float32)
        out = self.model(obs)  # (R, A, out)
        t0 = time.perf_counter()
        plans = []
        for r, agents in enumerate(requests):
            chosen = range(len(agents)) if only is None or only[r] is None else sorted(set(only[r] or ()))
            answers = []
            for i in chosen:
                if self.spec.discrete:
                    logits = out[r, i]
                    if agents[i].legal is not None:
                        logits = logits.masked_fill(~torch.as_tensor(np.asarray(agents[i].legal, bool)), -math.inf)
                    action: Any = int(logits.argmax())
                else:
                    action = out[r, i].clamp(self.spec.action_low, self.spec.action_high).numpy().astype(np.float32)
                answers.append(AgentPlan(i, action, 0.0))
            plans.append(JointPlan(answers, {"total_s": time.perf_counter() - t0}))
        return plans
