"""The planner's settings, written once: name, type, bounds or choices, default and help of every knob.

:class:`PlannerConfig` (the dataclass every planner call takes), the REST schema's ``PlannerIn``
(``service.rest.schemas``), the gRPC overrides' check (``PlanningService`` resolves every transport's overrides
through :func:`planner_config_from`), and the command-line flags of ``comat-eval`` and the benchmarks
(:func:`add_planner_flags`) are all derived from :data:`SETTINGS`; a test holds the proto's comments to it.
A value is checked once, by :meth:`Setting.check`, when a :class:`PlannerConfig` is made. Torch-free.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from comat_core.config import ModelConfig, _DictMixin
from comat_wire.agents import SEED_LIMIT


class SettingError(ValueError):
    """A planner setting's value is out of its type, bounds or choices; ``setting`` names it."""

    def __init__(self, setting: str, message: str) -> None:
        super().__init__(message)
        self.setting = setting


@dataclass(frozen=True)
class Setting:
    """One knob of the search."""

    name: str
    type: type
    """int, float, str or bool (a float setting takes an int; no other type stands in for another)."""
    default: Any
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    """The lower bound itself is excluded."""
    high_open: bool = False
    choices: tuple[str, ...] = ()
    optional: bool = False
    """None is a value (what it means is in the help: the model's own, or a fresh seed)."""
    flag: bool = True
    """A command-line flag of ``comat-eval`` and the benchmarks (not the seed, which they derive per step)."""

    def describe(self) -> str:
        """The allowed values in words, as the proto's comments and the error messages say them."""
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.low is not None and self.high is not None:
            return (f"in {'(' if self.low_open else '['}{_number(self.low)}, {_number(self.high)}"
                    f"{')' if self.high_open else ']'}")
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {_number(self.low)}"
        return "true or false" if self.type is bool else f"a {self.type.__name__}"

    def check(self, value: Any) -> Any:
        """``value`` if it is allowed (a float setting's int as a float), else :class:`SettingError`."""
        if value is None and self.optional:
            return None
        kinds: tuple[type, ...] = (int, float) if self.type is float else (self.type,)
        if (isinstance(value, bool) and self.type is not bool) or not isinstance(value, kinds):
            raise SettingError(self.name, f"{self.name}: expected {' or '.join(k.__name__ for k in kinds)}"
                               f"{' or null' if self.optional else ''}, got {value!r}")
        if self.type is float:
            value = float(value)  # type: ignore[arg-type]
            if not math.isfinite(value):
                raise SettingError(self.name, f"{self.name}: must be finite, got {value!r}")
        if self.choices and value not in self.choices:
            raise SettingError(self.name, f"{self.name}: {self.describe()}, got {value!r}")
        low_bad = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        high_bad = self.high is not None and (value >= self.high if self.high_open else value > self.high)
        if low_bad or high_bad:
            raise SettingError(self.name, f"{self.name}: must be {self.describe()}, got {value!r}")
        return value


def _number(x: float) -> str:
    if x >= 2**32 and float(x).is_integer() and int(x) & (int(x) - 1) == 0:
        return f"2**{int(x).bit_length() - 1}"
    return str(int(x)) if float(x).is_integer() else repr(x)


SETTINGS: tuple[Setting, ...] = (
    Setting("beam_width", int, 64, "beams kept per agent and step (a server's --max-beam-width may be lower)",
            low=1),
    Setting("horizon", int, None, "T_h: future steps searched after the current one, at most the model's "
            "horizon (unset: the model's)", low=0, optional=True),
    Setting("n_expand", int, 2, "samples drawn per beam and step (a server's --max-n-expand may be lower)",
            low=1),
    Setting("cdf_act", float, 0.6, "the Trajectory Transformer's cdf filtering: the least likely action tokens "
            "whose probabilities add up to less than this are never sampled (0.6: the likely tokens that hold the "
            "top 40% of the mass; 0: every token)", low=0.0, high=1.0, high_open=True),
    Setting("discount", float, None, "discount of the predicted rewards and of the value at a beam's end (unset: "
            "the one the model's value was trained with)", low=0.0, high=1.0, low_open=True, optional=True),
    Setting("act", str, "expectation", "expectation: each action dimension's expectation given the best beam's "
            "earlier tokens (not an action any beam scored, but the one that drives the models trained here best); "
            "scored: the best beam's own first action, the greedy (COMAT-BC) action scored beside the sampled ones "
            "(the Trajectory Transformer's choice; it needs a value that ranks actions: docs/planner.md)",
            choices=("expectation", "scored")),
    Setting("mode", str, "beam", "beam: the cached beam search; greedy: COMAT-BC, no search; naive: the search by "
            "full recomputation (a reference)", choices=("beam", "greedy", "naive")),
    Setting("precision", str, "fp32", "fp32; bf16; auto: bf16 on a GPU or a CPU with AMX / AVX-512 BF16, else fp32",
            choices=("auto", "fp32", "bf16")),
    Setting("decoding", str, "expectation", "continuous actions as the expectation over their bins "
            "(expectation) or a bin's centre (bin)", choices=("expectation", "bin")),
    Setting("seed", int, None, "fixed seed: the same request plans the same actions (unset: plans vary)",
            low=0, high=SEED_LIMIT, high_open=True, optional=True, flag=False),
    Setting("return_trajectory", bool, False, "also return each planned agent's best predicted trajectory",
            flag=False),
)
SETTING: dict[str, Setting] = {s.name: s for s in SETTINGS}

Mode = Literal["beam", "greedy", "naive"]
Decoding = Literal["expectation", "bin"]
Act = Literal["expectation", "scored"]
Precision = Literal["auto", "fp32", "bf16"]


@dataclass(frozen=True)
class ValueSpec:
    """What a model's value column holds: 'sum' (the paper's R_t, r_t included) or 'discounted' (the
    Trajectory Transformer's V_t, r_t excluded), and its discount."""

    target: Literal["sum", "discounted"] = "sum"
    discount: float = 1.0

    @classmethod
    def of(cls, manifest: Mapping[str, Any]) -> ValueSpec:
        """The value a manifest's training config records (models from before the option: the plain sum)."""
        train = manifest.get("train_config") or {}
        return cls(train.get("value_target", "sum"), float(train.get("rtg_discount", 1.0)))


@dataclass(frozen=True)
class PlannerConfig(_DictMixin):
    """Every knob of the search, as :data:`SETTINGS` defines it (COMAT's beam 64, n_expand 2, cdf 0.6; the
    model's own horizon and discount where none is given). Made with a bad value it raises
    :class:`SettingError` naming the setting."""

    beam_width: int = SETTING["beam_width"].default
    horizon: int | None = SETTING["horizon"].default
    n_expand: int = SETTING["n_expand"].default
    cdf_act: float = SETTING["cdf_act"].default
    discount: float | None = SETTING["discount"].default
    act: Act = SETTING["act"].default
    mode: Mode = SETTING["mode"].default
    precision: Precision = SETTING["precision"].default
    """The default stays fp32: on an AMX CPU, bf16 plans of the CPU recipe's 2-halfcheetah model flipped the
    cheetah in 1 of 4 full episodes (greedy and beam) where fp32 kept all four upright (``docs/planner.md``)."""
    decoding: Decoding = SETTING["decoding"].default
    """'expectation': each action dimension is the expected value of its predicted distribution over the bins
    (given the earlier dimensions of the chosen plan), and greedy decoding conditions each next dimension on the
    bin of that value; 'bin': the chosen token's bin centre (greedy: the argmax token). Discrete actions are
    always the chosen token."""
    seed: int | None = SETTING["seed"].default
    return_trajectory: bool = SETTING["return_trajectory"].default

    def __post_init__(self) -> None:
        for s in SETTINGS:
            object.__setattr__(self, s.name, s.check(getattr(self, s.name)))

    def for_model(self, model: ModelConfig, value: ValueSpec) -> PlannerConfig:
        """This config with an unset horizon and discount taken from the model (its horizon, its value's
        discount)."""
        horizon = model.horizon if self.horizon is None else self.horizon
        discount = value.discount if self.discount is None else self.discount
        if (horizon, discount) == (self.horizon, self.discount):
            return self
        return dataclasses.replace(self, horizon=horizon, discount=discount)

    @property
    def steps(self) -> int:
        """Planned steps of a resolved config (:meth:`for_model`): 1 greedily, else horizon + 1."""
        assert self.horizon is not None, "resolve the config with for_model first"
        return 1 if self.mode == "greedy" else self.horizon + 1


def unknown_settings(names: Mapping[str, Any]) -> list[str]:
    """The names in ``names`` that are no planner setting."""
    return sorted(set(names) - set(SETTING))


def add_planner_flags(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """One ``--flag`` per setting with ``flag`` set, unset by default (the planner's default applies)."""
    for s in SETTINGS:
        if not s.flag:
            continue
        default = "the model's" if s.default is None else s.default
        parser.add_argument(f"--{s.name.replace('_', '-')}", type=s.type, choices=s.choices or None,
                            help=f"{s.help}; {s.describe()} (planner default: {default})".replace("%", "%%"))


def planner_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The planner settings given as flags (see :func:`add_planner_flags`)."""
    return {s.name: getattr(args, s.name) for s in SETTINGS if s.flag and getattr(args, s.name, None) is not None}
