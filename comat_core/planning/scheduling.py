"""How the planning service shares a model version between cheap and costly plans, and gives memory back.

A request's cost is estimated before it is queued, from the model's sizes and its resolved planner settings
(:func:`plan_flops`). The service sorts requests into cost classes by it (:func:`cost_class`); each class of a
model version has its own queue, worker thread and planner, and a class's plan pauses between two tokens while a
cheaper class is planning, for at most the share of the time its :class:`Share` allows. So a greedy plan never
waits behind a queue of wide searches, and wide searches still progress when cheap ones never stop coming.

Memory: a planner keeps its search buffers from one plan to the next (page faults cost more than the copies into
them), so after a large plan the service lets them go (``Planner.release_workspaces``) and hands what the C heap
then holds free back to the operating system (:func:`release_free_memory`). Torch-free.
"""

from __future__ import annotations

import bisect
import ctypes
import ctypes.util
import functools
from collections.abc import Callable, Sequence

from comat_core.config import ModelConfig
from comat_core.planning.settings import PlannerConfig

GREEDY_ROWS = 16
"""Rows a greedy search runs at least (the planner pads its groups to ``steppers.MIN_ROWS`` rows)."""


def _token_flops(model: ModelConfig, window: float) -> float:
    """Floating-point operations of one row's incremental step over ``window`` keys: every block's products
    and attention, the context aggregator and the decoder."""
    d = model.n_embd
    blocks = model.n_layer * (12 * d * d + 2 * d * window)  # qkv, projection and MLP; scores and weighted sum
    received = {"attention": model.context_len * model.n_adj, "mlp": model.n_adj, "none": 0}[model.context]
    aggregate = 4 * d * d + 2 * d * (received + 1) if received else 0
    decode = d * d + d * model.vocab_size
    return 2.0 * (blocks + aggregate + decode)  # multiply-adds, two operations each


def plan_flops(model: ModelConfig, config: PlannerConfig, n_agents: int, n_planned: int) -> float:
    """An estimate of the floating-point operations of planning one request: what the service schedules by.

    ``config`` is resolved (:meth:`PlannerConfig.for_model`). The prefix pass runs each of the ``n_agents``
    agents' windows once; then for each of the ``n_planned`` agents, every step of the search generates the
    action, reward and value tokens on its ``beam_width x n_expand`` rows and (before the next step) the
    observation tokens on its ``beam_width`` beams, each token one incremental step of the model over the window
    so far. A naive plan recomputes its row's whole window for every token. It ranks plans; it does not time
    them (the fixed cost of a planner call is left out).
    """
    c = model.transition_dim
    t0 = model.context_len * c + model.obs_dim  # the prefix: T_p history steps and the current observation
    steps = config.steps
    window = t0 + (steps * c - model.obs_dim) / 2  # the keys a generated token attends to, on average
    greedy = config.mode == "greedy"
    width, expand = (1, 1) if greedy else (config.beam_width, config.n_expand)
    row_tokens = steps * width * expand * (model.act_dim + 2) + (steps - 1) * width * model.obs_dim
    rows = max(n_planned, GREEDY_ROWS) if greedy else n_planned
    per_token = _token_flops(model, window)
    if config.mode == "naive":
        per_token *= window  # the whole window again, for every token
    prefix = n_agents * t0 * _token_flops(model, t0 / 2)
    return prefix + rows * row_tokens * per_token


def cost_class(flops: float, bounds: Sequence[float]) -> int:
    """The class of a plan estimated at ``flops``: how many of the ascending ``bounds`` it is above (0: the
    cheapest class, ``len(bounds)``: the costliest)."""
    return bisect.bisect_left(bounds, flops)


class Share:
    """How long a cost class's plan may still be held back for cheaper classes: a bucket of seconds.

    It holds at most ``burst_s``; time spent held back drains it, time spent running fills it at ``share / (1 -
    share)`` seconds per second, so a burst of cheap work up to ``burst_s`` preempts fully, and over a long stretch
    a class is held back at most ``share`` of the time. Not thread-safe: the worker's lock guards it.
    """

    def __init__(self, share: float, burst_s: float, now: float) -> None:
        if not 0.0 <= share < 1.0:
            raise ValueError(f"share must be in [0, 1), got {share}")
        if not burst_s >= 0.0:
            raise ValueError(f"burst_s must be >= 0, got {burst_s}")
        self.rate = share / (1.0 - share)
        self.burst_s = burst_s
        self.credit_s = burst_s
        self.updated = now

    def update(self, now: float, held: bool) -> float:
        """Account for the time since the last update (``held``: the class was held back all of it); returns the
        seconds it may still be held back."""
        elapsed = max(0.0, now - self.updated)
        self.updated = now
        if held:
            self.credit_s = max(0.0, self.credit_s - elapsed)
        else:
            self.credit_s = min(self.burst_s, self.credit_s + elapsed * self.rate)
        return self.credit_s


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim`` (None with another C library, which has no such call)."""
    name = ctypes.util.find_library("c")
    try:
        trim = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None
    if trim is not None:
        trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def release_free_memory() -> bool:
    """Hand the C heap's free pages back to the operating system (glibc: every arena, ``malloc_trim(0)``).

    The large tensors a plan frees stay in the heap for reuse, and glibc raises its mmap threshold after each
    large free, so without this a process's resident size stays near its largest plan's. Returns whether
    anything was handed back (always False where the C library has no such call)."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False
