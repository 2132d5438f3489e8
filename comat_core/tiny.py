"""``COMAT_TINY=1``: run any documented command line for real, only smaller.

With ``COMAT_TINY`` set to ``1`` (anything but empty or ``0``), every command-line program of the project shrinks
the sizes on its command line before it starts: a handful of episodes of a few steps, a few optimizer steps of a
16-wide one-layer model, the first seed or two, wall-clock budgets of two minutes at most. Everything else (which
task, which dataset, which flags, which files it reads and writes) is as given, so the same command line runs
every part of the program in seconds: ``COMAT_TINY=1 comat train --preset cpu --dataset data/hc-medium.h5 --out
runs/hc`` trains for 3 steps and writes a real artifact into ``runs/hc``. Each program prints what it shrank on
stderr (``COMAT_TINY: --episodes 100 -> 2``). The test suite runs every command of ``README.md`` and ``docs/``
this way (``tests/test_docs.py``).

A tiny run never writes where real results live: a result file that defaults into ``bench/results/`` goes to
``runs/tiny-results/`` under the working directory, and behaviour policies that default into the package's assets
go to ``RUN_DIR/tiny-export``.

The rules are here, in one place, one table per program (:data:`RULES`); a program applies its table to its
parsed arguments with :func:`shrink`, and to a preset's settings with :func:`shrink_settings`.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

ENV_VAR = "COMAT_TINY"

Rule = Callable[[Any, Any], Any]
"""``rule(value, settings) -> value``: the tiny value of one setting (``value`` is None when it is unset)."""


def enabled() -> bool:
    """Whether ``COMAT_TINY`` asks for tiny runs (set, and neither empty nor ``0``)."""
    return os.environ.get(ENV_VAR, "").strip() not in ("", "0")


def at_most(n: float) -> Rule:
    """At most ``n``; unset (None) or 0, which mean "no limit" or "the default", become ``n``."""
    return lambda value, _: n if value is None or value == 0 or value > n else value


def below(n: float) -> Rule:
    """At most ``n`` where set to a positive value; unset and 0 keep their meaning (often "off")."""
    return lambda value, _: value if value is None or value <= 0 else min(value, n)


def exactly(v: Any) -> Rule:
    """Always ``v``."""
    return lambda value, _: v


def first(k: int, unset: Any = None) -> Rule:
    """The first ``k`` items of a list; ``unset`` where none was given (None: leave it unset)."""
    return lambda value, _: (list(unset) if unset is not None else None) if value is None else list(value)[:k]


def _redirected(path: Path) -> Path:
    return Path("runs") / "tiny-results" / path.name


def off_results() -> Rule:
    """A file under a ``bench/results/`` folder goes to ``runs/tiny-results/`` instead: no measured figure is
    overwritten by a tiny run."""
    return lambda value, _: _redirected(Path(value)) if value is not None and Path(value).parent.parts[-2:] == (
        "bench", "results") else value


def export_beside_run() -> Rule:
    """Unset (the package's assets): ``RUN_DIR/tiny-export``, so a tiny run leaves the shipped policies alone."""

    def rule(value: Any, settings: Any) -> Any:
        here = Path(_get(settings, "run_dir")) / "tiny-export"
        return value or (here if value is None else str(here))  # the type the flag has: a Path or a str

    return rule


MODEL: dict[str, Rule] = {"n_embd": at_most(16), "n_layer": at_most(1), "n_head": at_most(2)}
"""ModelConfig: 16 wide, one layer, 2 heads (T_p, T_h and the bins stay: a planner's horizon must fit them)."""
TRAIN: dict[str, Rule] = {
    "max_steps": exactly(3), "batch_size": at_most(4), "eval_every": at_most(3), "eval_batches": at_most(1),
    "checkpoint_every": at_most(3), "snapshot_every": below(2),
}
"""TrainConfig: 3 steps of 4 windows, evaluated and checkpointed at the end, a snapshot at step 2 if any."""
BC_MLP: dict[str, Rule] = {"hidden": at_most(16), "max_steps": exactly(3), "batch_size": at_most(4),
                           "eval_every": at_most(3)}
PLANNER: dict[str, Rule] = {"beam_width": at_most(4)}
EPISODES: dict[str, Rule] = {"episodes": at_most(2), "seeds": first(2), "max_steps": at_most(3)}

RULES: dict[str, dict[str, Rule]] = {
    "comat data build": {"episodes": at_most(2), "batch": below(2)},
    "comat train": {**MODEL, **TRAIN, "bc_hidden": at_most(16)},
    "comat demo": {"episodes": at_most(2), "train_steps": at_most(3), "eval_steps": at_most(3),
                   "beam_width": at_most(4)},
    "comat experiment": {"seeds": first(1, unset=[0]), "dataset_episodes": at_most(2), "train_steps": at_most(3),
                         "eval_episodes": at_most(1), "eval_max_steps": at_most(3), "beam_width": at_most(4)},
    "comat-eval": {**EPISODES, **PLANNER},
    "python -m comat_eval.demo": {"steps": at_most(3), "beam_width": at_most(4)},
    "python -m comat_lab.offline_rl": {"steps": at_most(3), "eval_every": below(2), "seeds": first(1),
                                       "max_steps": at_most(20)},
    "python -m comat_lab.behaviour.train_mujoco": {
        "max_minutes": at_most(0.01), "eval_every": at_most(64), "snapshot_every": at_most(64), "n_envs": at_most(1),
        "n_steps": at_most(64), "batch_size": at_most(32), "n_epochs": at_most(1), "hidden": at_most(16),
        "export_dir": export_beside_run()},
    "python -m comat_lab.behaviour.train_smax": {
        "total_steps": at_most(32), "minutes": at_most(2.0), "n_envs": at_most(2), "n_steps": at_most(8),
        "epochs": at_most(1), "minibatches": at_most(1), "hidden": at_most(8), "checkpoint_every": at_most(1),
        "eval_episodes": at_most(2), "export_dir": export_beside_run()},
    "bench/learning.py": {"seeds": at_most(1), "steps": at_most(3), "beam": at_most(4), "bc_steps": at_most(3),
                          "open_loop_episodes": at_most(1), "open_loop_states": at_most(3), "out": off_results()},
    "bench/learning_curve.py": {"seeds": at_most(1), "steps": at_most(3), "beam": below(4)},
    "bench/serve_load.py": {"concurrency": exactly([2]), "seconds": at_most(0.2), "warmup": at_most(0.1),
                            "beam_width": at_most(4), "out": off_results()},
    "bench/train_throughput.py": {"steps": at_most(1), "warmup": below(1), "batch": at_most(4), "threads": first(1),
                                  "precision": first(1), "dropout": first(1), "out": off_results()},
    "bench/plan_latency.py": {"repeats": at_most(1), "naive_repeats": at_most(1), "skip_naive": exactly(True),
                              "shapes": first(1), "tt_repeats": at_most(1), "out": off_results()},
    "bench/plan_memory.py": {"skip_naive": exactly(True), "out": off_results()},
    "bench/batched_eval.py": {"episodes": at_most(2), "steps": at_most(3), "repeats": at_most(1), "workers": first(1),
                              "out": off_results()},
    "bench/smax_step.py": {"steps": at_most(10), "repeats": at_most(1), "batches": first(1), "out": off_results()},
    "bench/deadline.py": {"deadlines": first(1), "repeats": at_most(1), "out": off_results()},
    "bench/serve_memory.py": {"bursts": at_most(1), "large": at_most(1), "settle": at_most(0.1), "out": off_results()},
    "bench/serve_priority.py": {"large": at_most(1), "modes": first(1), "out": off_results()},
}
"""Per program (as the docs invoke it), per setting (its argparse ``dest``): the tiny value."""


def _get(settings: Any, name: str) -> Any:
    return settings.get(name) if isinstance(settings, Mapping) else getattr(settings, name, None)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def shrink(args: argparse.Namespace, program: str) -> argparse.Namespace:
    """``args`` with ``program``'s tiny rules applied (in place) when ``COMAT_TINY`` is set; else ``args``.

    Settings the program's parser left unset (absent, or None) get their tiny value where the rule has one."""
    if not enabled():
        return args
    changes = []
    for name, rule in RULES[program].items():
        old = getattr(args, name, None)
        new = rule(old, args)
        if new != old:
            setattr(args, name, new)
            changes.append(f"{_flag(name)} {'(unset)' if old is None else old} -> {new}")
    if changes:
        print(f"COMAT_TINY: {'; '.join(changes)}", file=sys.stderr, flush=True)
    return args


def shrink_settings(values: Mapping[str, Any], rules: Mapping[str, Rule]) -> dict[str, Any]:
    """A preset's settings (``ModelConfig`` or ``TrainConfig`` overrides) with ``rules`` applied where
    ``COMAT_TINY`` is set; settings the preset does not name keep their defaults unless the rule sets them."""
    out = dict(values)
    if not enabled():
        return out
    for name, rule in rules.items():
        new = rule(out.get(name), out)
        if new is not None:
            out[name] = new
    return out
