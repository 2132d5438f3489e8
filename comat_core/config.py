"""Typed, frozen configurations that travel with the weights.

Every config validates itself on construction (``ValueError`` naming the field) and round-trips through plain
JSON-able dicts with ``to_dict`` / ``from_dict``; ``from_dict`` rejects unknown keys so a typo in a manifest
fails loudly instead of being ignored.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal, Self, TypeVar

ContextKind = Literal["attention", "mlp", "none"]
ActionKind = Literal["continuous", "discrete"]

_T = TypeVar("_T")


def cyclic_neighbours(n_agents: int) -> tuple[tuple[int, ...], ...]:
    """The paper's default adjacency: agent i's neighbours are i-1 and i+1, wrapping around.

    Duplicates are merged (with two agents each has the other once) and an agent is never its own neighbour.
    """
    out = []
    for i in range(n_agents):
        nbrs = sorted({(i - 1) % n_agents, (i + 1) % n_agents} - {i})
        out.append(tuple(nbrs))
    return tuple(out)


def validate_neighbours(neighbours: tuple[tuple[int, ...], ...], n_agents: int) -> None:
    """Raise ``ValueError`` unless ``neighbours`` is a symmetric adjacency list without self loops."""
    if len(neighbours) != n_agents:
        raise ValueError(f"neighbours: expected one list per agent ({n_agents}), got {len(neighbours)}")
    for i, nbrs in enumerate(neighbours):
        if len(set(nbrs)) != len(nbrs):
            raise ValueError(f"neighbours[{i}]: duplicate entries in {list(nbrs)}")
        for j in nbrs:
            if not 0 <= j < n_agents:
                raise ValueError(f"neighbours[{i}]: agent index {j} outside 0..{n_agents - 1}")
            if j == i:
                raise ValueError(f"neighbours[{i}]: an agent cannot be its own neighbour")
            if i not in neighbours[j]:
                raise ValueError(
                    f"neighbours: adjacency must be symmetric, {j} in neighbours[{i}] but not {i} in neighbours[{j}]"
                )


def _tupleize(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tupleize(v) for v in value)
    return value


def _listify(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_listify(v) for v in value]
    return value


class _DictMixin:
    """``to_dict`` / ``from_dict`` for frozen dataclasses whose fields are JSON scalars or nested tuples."""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _listify(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown field(s) {unknown}")
        return cls(**{k: _tupleize(v) for k, v in data.items()})

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


@dataclass(frozen=True)
class EnvSpec(_DictMixin):
    """What a model needs to know about the environment its data came from."""

    name: str
    n_agents: int
    obs_dim: int
    act_dim: int
    """Continuous action dimensions per agent; 1 for a discrete action."""
    action_kind: ActionKind = "continuous"
    n_actions: int = 0
    """Size of the discrete action set (0 for continuous actions)."""
    action_low: float = -1.0
    action_high: float = 1.0
    neighbours: tuple[tuple[int, ...], ...] = ()
    """Symmetric adjacency; empty means the paper's cyclic i-1/i+1 default."""

    def __post_init__(self) -> None:
        if self.n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {self.n_agents}")
        if self.obs_dim < 1 or self.act_dim < 1:
            raise ValueError(f"obs_dim and act_dim must be >= 1, got {self.obs_dim} and {self.act_dim}")
        if self.action_kind not in ("continuous", "discrete"):
            raise ValueError(f"action_kind must be 'continuous' or 'discrete', got {self.action_kind!r}")
        if self.action_kind == "discrete" and (self.act_dim != 1 or self.n_actions < 2):
            raise ValueError(
                f"a discrete action needs act_dim 1 and n_actions >= 2, got {self.act_dim}, {self.n_actions}"
            )
        if not self.neighbours:
            object.__setattr__(self, "neighbours", cyclic_neighbours(self.n_agents))
        validate_neighbours(self.neighbours, self.n_agents)

    @property
    def discrete(self) -> bool:
        return self.action_kind == "discrete"


@dataclass(frozen=True)
class ModelConfig(_DictMixin):
    """The COMAT architecture. Stored in every artifact, so loading rebuilds the model from the file alone."""

    n_agents: int
    obs_dim: int
    act_dim: int
    """Action tokens per step: the continuous action dimensions, or 1 for a discrete action."""
    n_bins: int = 100
    n_actions: int = 0
    """Discrete action vocabulary (0 for continuous actions)."""
    context_len: int = 5
    """T_p: history steps before the current one."""
    horizon: int = 3
    """T_h: future steps after the current one."""
    n_embd: int = 128
    n_layer: int = 4
    n_head: int = 4
    dropout: float = 0.1
    context: ContextKind = "attention"
    """'attention' is COMAT, 'mlp' is COMAT-MLP, 'none' is MAT (no context encoder or aggregator)."""
    neighbours: tuple[tuple[int, ...], ...] = ()

    def __post_init__(self) -> None:
        for name in ("n_agents", "obs_dim", "act_dim", "n_bins", "n_embd", "n_layer", "n_head"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.context_len < 0 or self.horizon < 0:
            raise ValueError(f"context_len and horizon must be >= 0, got {self.context_len}, {self.horizon}")
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd ({self.n_embd}) must be divisible by n_head ({self.n_head})")
        if self.context not in ("attention", "mlp", "none"):
            raise ValueError(f"context must be 'attention', 'mlp' or 'none', got {self.context!r}")
        if self.context != "none" and self.context_len < 1:
            raise ValueError("a context model needs context_len >= 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.n_actions and self.act_dim != 1:
            raise ValueError(f"a discrete action is one token: act_dim must be 1, got {self.act_dim}")
        if not self.neighbours:
            object.__setattr__(self, "neighbours", cyclic_neighbours(self.n_agents))
        validate_neighbours(self.neighbours, self.n_agents)

    @property
    def transition_dim(self) -> int:
        """Tokens per agent per step: observation, action, reward, reward-to-go."""
        return self.obs_dim + self.act_dim + 2

    @property
    def vocab_size(self) -> int:
        """Values one token can take (bins, or discrete actions if there are more of them)."""
        return max(self.n_bins, self.n_actions)

    @property
    def window_steps(self) -> int:
        return self.context_len + 1 + self.horizon

    @property
    def block_size(self) -> int:
        """Tokens in one full window."""
        return self.window_steps * self.transition_dim

    @property
    def n_adj(self) -> int:
        return max((len(n) for n in self.neighbours), default=0)

    @classmethod
    def for_env(cls, spec: EnvSpec, **overrides: Any) -> ModelConfig:
        base: dict[str, Any] = dict(
            n_agents=spec.n_agents,
            obs_dim=spec.obs_dim,
            act_dim=spec.act_dim,
            n_actions=spec.n_actions if spec.discrete else 0,
            neighbours=spec.neighbours,
        )
        base.update(overrides)
        return cls(**base)


@dataclass(frozen=True)
class TrainConfig(_DictMixin):
    """Training hyperparameters; the defaults are the paper's."""

    batch_size: int = 256
    """Windows per optimizer step (each window holds every agent)."""
    learning_rate: float = 6e-4
    weight_decay: float = 0.1
    betas: tuple[float, ...] = (0.9, 0.95)
    grad_clip: float = 1.0
    epochs: float = 50.0
    """Passes over the training windows; fractional values are allowed."""
    max_steps: int = 0
    """Stop after this many optimizer steps (0: decided by epochs)."""
    warmup_fraction: float = 0.05
    min_lr_fraction: float = 0.1
    val_fraction: float = 0.1
    """Fraction of episodes held out for validation."""
    eval_every: int = 200
    eval_batches: int = 8
    checkpoint_every: int = 200
    snapshot_every: int = 0
    """Also keep a loadable artifact every this many steps under ``snapshots/step-NNNNNN`` (0: none), for
    closed-loop learning curves (``bench/learning_curve.py``)."""
    seed: int = 0
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """'auto': bf16 autocast on a GPU or a CPU with bf16 hardware (AMX, AVX-512 BF16), fp32 elsewhere."""
    device: str = "cpu"
    num_workers: int = 0
    value_target: Literal["sum", "discounted"] = "sum"
    """What the value column (the last token of a step) holds. 'sum': the paper's reward-to-go, every remaining
    reward from r_t on, R_t = sum_{k>=0} discount^k r_{t+k}; 'discounted': the Trajectory Transformer's value,
    V_t = sum_{k>=1} discount^(k-1) r_{t+k}, r_t excluded (``comat train --value discounted`` takes discount 0.99
    unless ``--rtg-discount`` is given). With the plain sum on a task whose observations hold no clock, the time
    left explains nearly all of the column and its bins are many steps' reward wide (``docs/training.md``)."""
    rtg_discount: float = 1.0
    """Discount of the value column; the paper's plain sum is 1.0, the Trajectory Transformer's value 0.99."""
    action_weight: float = 1.0
    reward_weight: float = 1.0
    value_weight: float = 1.0
    ema_decay: float = 0.0
    """Keep an exponential moving average of the weights with this decay (0: none), validated, snapshotted and
    shipped in place of the last weights; the decay warms up as min(decay, (1 + t) / (10 + t))."""
    start_fraction: float = 0.0
    """Fraction of every batch drawn from windows within the first ``start_steps`` steps of their episode:
    every episode starts at rest and must get going, but those steps are a few percent of the data."""
    start_steps: int = 50
    short_history: float = 0.0
    """Fraction of training windows whose oldest 1..T_p history steps are masked out as well, as at an episode
    start (where every plan begins, yet only T_p of an episode's windows are)."""
    keep_constant_columns: bool = False
    """Tokenize every observation column. By default a column that holds one value over the whole dataset for
    every agent (each agent its own value) is left out of the tokens: the model reads and predicts only the
    others, and the artifact's tokenizer records the constants that decoding restores (``docs/datasets.md``)."""

    def _check_sampling(self) -> None:
        _check_fraction("ema_decay", self.ema_decay, closed=False)
        _check_fraction("start_fraction", self.start_fraction)
        _check_fraction("short_history", self.short_history)
        if self.start_steps < 1:
            raise ValueError(f"start_steps must be >= 1, got {self.start_steps}")

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.learning_rate <= 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.epochs <= 0 and self.max_steps <= 0:
            raise ValueError("either epochs or max_steps must be positive")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {self.precision!r}")
        self._check_sampling()
        for name in ("action_weight", "reward_weight", "value_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.rtg_discount <= 1.0:
            raise ValueError(f"rtg_discount must be in (0, 1], got {self.rtg_discount}")
        if self.value_target not in ("sum", "discounted"):
            raise ValueError(f"value_target must be 'sum' or 'discounted', got {self.value_target!r}")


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


def _check_fraction(name: str, value: float, closed: bool = True) -> None:
    if not (0.0 <= value <= 1.0 if closed else 0.0 <= value < 1.0):
        raise ValueError(f"{name} must be in [0, {'1]' if closed else '1)'}, got {value}")


def config_fields(cls: type[Any]) -> list[dataclasses.Field[Any]]:
    """The dataclass fields of a config class, for building command-line flags."""
    return list(dataclasses.fields(cls))


__all__ = [
    "ActionKind",
    "BCConfig",
    "ContextKind",
    "EnvSpec",
    "ModelConfig",
    "TrainConfig",
    "config_fields",
    "cyclic_neighbours",
    "field",
    "validate_neighbours",
]
