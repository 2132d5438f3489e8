"""COMAT's planner: the Trajectory Transformer's beam search, decentralized and batched over agents.

Each agent searches only its own window, conditioned on the context its neighbours sent before the search (no
exchange during the search), so every agent of every request is searched together in one batch. Per step of
the ``horizon + 1`` planned steps: expand each beam ``n_expand`` times, sample the action tokens (cdf
filtering; in the first step one candidate per agent is the greedy action), take the expected reward and value,
score each beam by its predicted return (rewards and the value at its end, discounted, each reward once), keep
the best ``beam_width``, then take the next observation top-1. The agent acts the first action of its best beam.
``mode="greedy"`` is COMAT-BC (no search). The settings are :mod:`comat_core.planning.settings`'s.
No printing, no I/O.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from comat_core.artifact import LoadedModel
from comat_core.config import ModelConfig
from comat_core.episode import AgentState
from comat_core.errors import InvalidRequest
from comat_core.hardware import resolve_precision
from comat_core.model import COMAT, ContextKV, KVCache
from comat_core.planning import kernels
from comat_core.planning.request import encode_rows
from comat_core.planning.sampling import expectation, sample
from comat_core.planning.settings import PlannerConfig, ValueSpec
from comat_core.planning.steppers import (
    MIN_ROWS,
    CachedStepper,
    KernelStepper,
    NaiveStepper,
    Stepper,
    Workspace,
    supports,
)
from comat_wire.agents import Message, message_shape

log = logging.getLogger(__name__)
_warned_fallback = threading.Event()


def next_history(state: AgentState, action: Any, context_len: int) -> AgentState:
    """``state``'s history one step on: its last ``context_len`` steps with this step (observation, ``action``,
    reward 0: unknown yet, and read by nothing that depends on it) appended; the new observation is unknown."""
    obs = np.concatenate([np.asarray(state.history_observations, np.float32).reshape(-1, state.observation.shape[-1]),
                          np.asarray(state.observation, np.float32)[None]])[-context_len:]
    acts_prev = np.asarray(state.history_actions)
    if isinstance(action, int | np.integer):
        acts = np.concatenate([acts_prev.reshape(-1).astype(np.int64), [int(action)]])[-context_len:]
    else:
        a = np.asarray(action, np.float32).reshape(1, -1)
        acts = np.concatenate([acts_prev.reshape(-1, a.shape[1]).astype(np.float32), a])[-context_len:]
    rews = np.concatenate([np.asarray(state.history_rewards, np.float32).reshape(-1), [0.0]])[-context_len:]
    return AgentState(np.asarray(state.observation, np.float32), obs, acts, rews.astype(np.float32), None)


class SearchStopped(Exception):
    """A plan's ``stop`` check said to stop: the search ended between two tokens, with nothing returned."""


def _same_threads(n: int) -> None:
    """Give a search thread the creating thread's intra-op thread count: OpenMP keeps it per thread, and a new
    thread would otherwise run oneDNN's and MKL's products with one OpenMP thread per core."""
    torch.set_num_threads(n)


def agent_seed(seed: int, agent: int) -> int:
    """The seed of one agent's generator in a plan seeded with ``seed`` (a 64-bit mix of both)."""
    state = np.random.SeedSequence([seed % 2**63, agent]).generate_state(2, np.uint64)
    return int(state[0] >> np.uint64(1))


def _planned_rows(n_requests: int, n_agents: int, only: Sequence[Sequence[int] | None] | None) -> list[int]:
    """Flat row index (request * n_agents + agent) of every agent to plan, requests and agents in order."""
    if only is None:
        return list(range(n_requests * n_agents))
    if len(only) != n_requests:
        raise InvalidRequest(f"plan_agents: one entry per request ({n_requests}), got {len(only)}", "plan_agents")
    out: list[int] = []
    for r, agents in enumerate(only):
        chosen = range(n_agents) if agents is None else sorted(set(agents))
        if not chosen or chosen[0] < 0 or chosen[-1] >= n_agents:
            raise InvalidRequest(
                f"plan_agents: agent indices in [0, {n_agents}), at least one, got {list(chosen)}", "plan_agents"
            )
        out.extend(r * n_agents + a for a in chosen)
    return out


@dataclass
class AgentPlan:
    """One agent's answer: the action (continuous vector or discrete index) and its predicted return."""

    agent: int
    action: np.ndarray | int
    predicted_return: float
    trajectory: dict[str, list[list[float]]] | None = None


@dataclass
class JointPlan:
    agents: list[AgentPlan]
    timings: dict[str, float] = field(default_factory=dict)


def plan_bytes(model: ModelConfig, config: PlannerConfig, n_agents: int, n_planned: int) -> int:
    """An upper estimate of the working memory of planning one request, in bytes (4 per value, whatever the
    precision): the prefix pass over its ``n_agents`` agents, then for each of its ``n_planned`` agents the
    search's key/value caches (beams, their spares and the expansions), the rows' scratch, logits and draws.

    It follows the allocations of :class:`KernelStepper`, :class:`CachedStepper` and :class:`NaiveStepper`, with
    a quarter on top (``bench/plan_memory.py`` checks it against the measured peak); the planning service refuses
    a request above its memory budget.
    """
    c, d, layers, heads, vocab = model.transition_dim, model.n_embd, model.n_layer, model.n_head, model.vocab_size
    tile, word = 16, 4
    t0 = model.context_len * c + model.obs_dim  # the prefix: T_p history steps and the current observation
    greedy = config.mode == "greedy"
    width, expand = (1, 1) if greedy else (config.beam_width, config.n_expand)
    n_steps = 1 if greedy else (model.horizon if config.horizon is None else config.horizon) + 1
    max_new = n_steps * c - model.obs_dim
    cap_p, cap_b = -(-t0 // tile) * tile, -(-max_new // tile) * tile
    # The prefix pass over every agent: its cache, then one layer's scores and activations at a time.
    prefix = n_agents * (2 * layers * t0 * d + heads * t0 * t0 + 8 * t0 * d)
    context = model.n_adj * model.context_len * d * 4
    per_group = 2 * 2 * layers * cap_p * d + context + width * 2 * 2 * layers * cap_b * d
    n_draws = n_steps * model.act_dim
    per_row = (2 * layers * (model.act_dim + 2) * d  # the current step's keys and values
               + 10 * d + max(4 * d, vocab)  # the kernel's scratch and fp32 accumulator
               + 8 * vocab  # logits and the sampling's temporaries over them
               + n_steps + 1 + n_draws + 4 * max_new)  # rewards, uniforms, generated tokens (int64, two copies)
    if config.mode == "naive":  # every token recomputes its row's whole sequence, one layer at a time
        t = t0 + max_new
        per_row += 2 * t + 2 * heads * t * t + 18 * t * d
    groups = n_planned if not greedy else -(-n_planned // MIN_ROWS) * MIN_ROWS
    values = prefix + groups * (per_group + width * expand * per_row)
    return word * values * 5 // 4  # a quarter on top for the allocator's rounding and the tensors not counted


class Planner:
    """Plans with one loaded model. Thread-compatible: one search at a time per instance."""

    def __init__(
        self,
        loaded: LoadedModel,
        device: str | torch.device | None = None,
        workers: int = 1,
        native: bool | None = None,
    ) -> None:
        """``workers`` > 1 searches the agents of a call in that many threads (on CPU, with one torch thread
        each, this uses several cores better than intra-op threads do on these small products).

        ``native``: run each token of the cached search as one native call (:mod:`comat_core.planning.kernels`,
        ``KernelStepper``); None does so on CPU wherever the library loads and the model's sizes suit it, False
        never (the pure-torch ``CachedStepper``), True requires it.
        """
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self._pool = (
            ThreadPoolExecutor(workers, thread_name_prefix="comat-search", initializer=_same_threads,
                               initargs=(torch.get_num_threads(),))
            if workers > 1 else None
        )
        self.loaded = loaded
        self.value = ValueSpec.of(loaded.manifest)
        """What the model's value column holds: the search scores its beams by it."""
        self.device = torch.device(device) if device is not None else next(loaded.model.parameters()).device
        self.model = loaded.model.to(self.device).eval().requires_grad_(False)  # serving never needs gradients
        self._bf16: COMAT | None = None
        cfg = self.model.config
        lib = kernels.load()
        available = self.device.type == "cpu" and lib is not None and supports(self.model)
        if native and not available:
            raise RuntimeError(f"native kernels requested but unavailable: {kernels.status()}, on {self.device}, "
                               f"for a model with supported sizes: {supports(self.model)}")
        self.native = available and (native is True or (native is None and lib is not None and lib.preferred))
        if native is None and self.device.type == "cpu" and not self.native and not _warned_fallback.is_set():
            _warned_fallback.set()  # once per process: plans are right, only slower
            log.warning("planning with the pure-torch stepper, not the native one: %s", kernels.status()
                        if lib is None else "the model's sizes or dtype are not the library's" if not available
                        else f"this CPU runs the library at level {lib.variant}, where it is slower than torch "
                        f"(COMAT_KERNEL_VARIANT={lib.variant} takes it anyway)")
        self._local = threading.local()  # per thread: the native stepper's reusable buffers
        self._workspaces: weakref.WeakSet[Workspace] = weakref.WeakSet()  # every thread's, to let them go
        self._workspaces_lock = threading.Lock()
        centers = np.zeros((cfg.n_agents, cfg.transition_dim, cfg.vocab_size))
        centers[:, :, : loaded.tokenizer.n_bins] = loaded.tokenizer.centers
        self.centers = torch.as_tensor(centers, dtype=torch.float32, device=self.device)  # (A, C, V)
        inner = loaded.tokenizer.edges[:, :, 1:-1]  # a value's token is how many inner edges it reaches
        self.inner_edges = torch.as_tensor(inner, dtype=torch.float32, device=self.device)  # (A, C, n_bins - 1)

    def close(self) -> None:
        """Stop the search threads of ``workers`` > 1 (idempotent); later plans search in the calling thread."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    @property
    def history_len(self) -> int:
        """T_p: how many of an agent's last steps a plan reads."""
        return self.model.config.context_len

    def resolve_precision(self, precision: str) -> Literal["fp32", "bf16"]:
        """The precision a plan with ``precision`` runs in on this planner's device ('auto' resolved)."""
        return resolve_precision(precision, self.device)

    def _model(self, precision: str) -> COMAT:
        if self.resolve_precision(precision) == "fp32":
            return self.model
        if self._bf16 is None:
            self._bf16 = copy.deepcopy(self.model).to(torch.bfloat16).eval()
        return self._bf16

    @torch.inference_mode()
    def plan(
        self,
        requests: Sequence[Sequence[AgentState]],
        config: PlannerConfig | None = None,
        *,
        seeds: Sequence[int | None] | None = None,
        only: Sequence[Sequence[int] | None] | None = None,
        stop: Callable[[], bool] | None = None,
        received: Sequence[Sequence[Message] | None] | None = None,
    ) -> list[JointPlan]:
        """Plan the next action of every agent of every request (each request lists all agents in order).

        ``received[r]``, when given and not None, are the context messages the agents of request r received
        from their neighbours (decentralized planning, :meth:`plan_agent`): they replace the messages the
        planner would compute from the request's other agents, whose histories are then never read.

        ``stop`` is asked before every generated token (the native stepper: before each step's observation
        tokens, which it generates in one call); when it answers True the search ends there and
        :class:`SearchStopped` is raised (the planning service stops plans whose deadlines all passed).

        ``seeds[r]`` overrides ``config.seed`` for request r. ``only[r]`` names the agents of request r to plan
        (None: all); the others contribute their history as context only, and their current observation is
        ignored. Each planned agent samples from its own generator derived from (seed, agent), so its plan does
        not depend on what else shares the batch: planning agent i alone gives the joint plan's action for i.
        """
        config = (config or PlannerConfig()).for_model(self.model.config, self.value)
        t0 = time.perf_counter()
        rows = encode_rows(self.loaded, requests, config.steps - 1)
        planned = _planned_rows(len(requests), rows.n_agents, only)
        model = self._model(config.precision)
        prefix = rows.prefix.to(self.device)
        step_valid = rows.step_valid.to(self.device)
        agent = rows.agent.to(self.device)
        emb, cache = model.prefix(prefix, agent, step_valid, capacity=prefix.shape[1])
        ctx = self._contexts(model, emb, step_valid, len(requests), received)  # from every agent, planned or not
        legal = rows.legal.to(self.device) if rows.legal is not None else None
        part = _Part(
            model, (self.centers, self.inner_edges), prefix, agent, step_valid, emb, cache, ctx, legal, config, None,
            self._workspace if self.native else None, value=self.value,
        )
        if len(planned) < prefix.shape[0]:
            part = part.select(torch.as_tensor(planned, device=self.device))
        part.uniforms = self._uniforms(config, requests, planned, rows.n_agents, seeds)
        part.stop = stop
        t1 = time.perf_counter()
        actions, values, returns, traj = self._search(part)
        t2 = time.perf_counter()
        plans = self._package(actions, values, returns, traj,
                              part.agent, [p // rows.n_agents for p in planned], len(requests))
        timings = {"prepare_s": t1 - t0, "search_s": t2 - t1, "total_s": time.perf_counter() - t0}
        return [JointPlan(agents=p, timings=timings) for p in plans]

    def _search(self, part: _Part) -> _Found:
        """Run the search, split by agent over ``workers`` threads when there are several (agents are independent)."""
        groups = part.prefix.shape[0]
        if self._pool is None or groups < 2:
            return part.run(None)
        chunks = [c for c in torch.arange(groups, device=self.device).chunk(self.workers) if c.numel()]

        def run(index: torch.Tensor) -> _Found:
            with torch.inference_mode():  # thread-local: each worker thread enters it itself
                return part.run(index)

        outs = list(self._pool.map(run, chunks))
        traj = torch.cat([o[3] for o in outs]) if outs[0][3] is not None else None  # type: ignore[misc]
        return (torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs]), torch.cat([o[2] for o in outs]),
                traj)

    def _workspace(self) -> Workspace:
        """The calling thread's workspace (each search thread reuses its own buffers)."""
        ws = getattr(self._local, "workspace", None)
        if ws is None:
            ws = self._local.workspace = Workspace()
            with self._workspaces_lock:
                self._workspaces.add(ws)
        return ws

    def workspace_bytes(self) -> int:
        """Bytes the search threads' reusable buffers hold between plans."""
        with self._workspaces_lock:
            return sum(ws.nbytes() for ws in self._workspaces)

    def release_workspaces(self, keep_bytes: int = 0) -> int:
        """Let go of every search thread's reusable buffers when together they hold more than ``keep_bytes``;
        returns the bytes let go. Safe while a search runs: it keeps the buffers it took until it ends. The next
        plan allocates (and faults in) afresh what it needs."""
        with self._workspaces_lock:
            spaces = list(self._workspaces)
        if sum(ws.nbytes() for ws in spaces) <= keep_bytes:
            return 0
        return sum(ws.clear() for ws in spaces)

    def _uniforms(
        self,
        config: PlannerConfig,
        requests: Sequence[Sequence[AgentState]],
        planned: list[int],
        n_agents: int,
        seeds: Sequence[int | None] | None,
    ) -> torch.Tensor | None:
        """Every random draw of the search, (draws, G * W * E), each planned agent's from its own generator."""
        if config.mode == "greedy":
            return None
        if seeds is not None and len(seeds) != len(requests):
            raise ValueError(f"seeds: one per request ({len(requests)}), got {len(seeds)}")
        asked = [config.seed if seeds is None else seeds[r] for r in range(len(requests))]
        per_request = [s if s is not None else int(torch.randint(0, 2**62, (1,)).item()) for s in asked]
        n_draws = config.steps * self.model.config.act_dim
        rows = config.beam_width * config.n_expand
        draws = []
        for row in planned:
            gen = torch.Generator().manual_seed(agent_seed(per_request[row // n_agents], row % n_agents))
            draws.append(torch.rand(n_draws, rows, generator=gen))
        return torch.cat(draws, dim=1).to(self.device)  # (draws, G * W * E), groups in order

    def _contexts(self, model: COMAT, emb: torch.Tensor, step_valid: torch.Tensor, n_requests: int,
                  received: Sequence[Sequence[Message] | None] | None = None) -> ContextKV | None:
        """Every agent's outgoing context from its own history, delivered to its neighbours within its request.

        ``emb`` are the prefix embeddings; by causality their history part is what the history alone gives.
        The requests are repeated up to at least ``MIN_ROWS`` agents first: the context modules' products run
        over a handful of rows per agent, and over so few rows their rounding changes with the row count, which
        would make a plan depend on what shares its batch.
        """
        if model.aggregator is None:
            return None
        cfg = model.config
        n = emb.shape[0]
        reps = -(-MIN_ROWS // n)  # ceil
        hist = emb[:, : cfg.context_len * cfg.transition_dim].repeat(reps, 1, 1)  # only the history is read
        msg, ok = model.send_context(hist, step_valid.repeat(reps, 1))
        if received is not None:  # decentralized: what the neighbours sent replaces what their rows would give
            msg, ok = msg.clone(), ok.clone()
            for r, messages in enumerate(received):
                if messages is None:
                    continue
                given, valid = self._message_rows(messages, msg.shape[1:], msg.dtype)
                for rep in range(reps):
                    rows = slice(rep * n + r * cfg.n_agents, rep * n + (r + 1) * cfg.n_agents)
                    msg[rows], ok[rows] = given, valid
        ctx = model.receive_context(
            msg.view(n_requests * reps, cfg.n_agents, *msg.shape[1:]), ok.view(n_requests * reps, cfg.n_agents, -1)
        )
        assert ctx is not None  # the model has an aggregator
        # Contiguous, as a part's own rows are once selected (``ContextKV.select``): the aggregator's products
        # over a transposed view round differently, and an agent planned alone or in a search thread of its own
        # would then act differently from the same agent in the joint plan.
        return ContextKV(ctx.k[:n].contiguous(), ctx.v[:n].contiguous(), ctx.ok[:n])

    def _message_rows(self, messages: Sequence[Message], shape: torch.Size, dtype: torch.dtype,
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Received messages as every sender's message rows (A, Tc, n_adj, D) and validity (A, Tc): sender j's
        message to receiver i goes to j's slot for i; senders that sent nothing are invalid (zeros)."""
        cfg = self.model.config
        tc, n_adj, d = shape
        msg = torch.zeros(cfg.n_agents, tc, n_adj, d, dtype=dtype, device=self.device)
        ok = torch.zeros(cfg.n_agents, tc, dtype=torch.bool, device=self.device)
        for m in messages:
            j, i = int(m.sender), int(m.receiver)
            if not (0 <= j < cfg.n_agents and 0 <= i < cfg.n_agents and i in cfg.neighbours[j]):
                raise InvalidRequest(f"messages: agent {j} is not a neighbour of agent {i} in this model", "messages")
            slot = cfg.neighbours[j].index(i)
            context = torch.as_tensor(np.asarray(m.context, np.float32), device=self.device)
            valid = torch.as_tensor(np.asarray(m.valid, bool), device=self.device)
            if tuple(context.shape) != (tc, d) or tuple(valid.shape) != (tc,):
                raise InvalidRequest(f"messages: a message is ({tc}, {d}) context values and {tc} valid flags, got "
                                     f"{list(context.shape)} and {list(valid.shape)}", "messages")
            if not torch.isfinite(context).all():
                raise InvalidRequest(f"messages: agent {j}'s message to agent {i} must be finite (got NaN or "
                                     "infinity)", "messages")
            msg[j, :, slot], ok[j] = context.to(dtype), valid
        return msg, ok

    @property
    def message_shape(self) -> tuple[int, int] | None:
        """(Tc, D) of one context message, or None for a model without context (MAT)."""
        return message_shape(self.model.config.to_dict())

    @torch.inference_mode()
    def messages(self, senders: Sequence[tuple[int, AgentState]], precision: str = "fp32") -> list[list[Message]]:
        """The messages each sender ``(agent, state)`` sends every neighbour, computed from ``state``'s history
        alone (its current observation is never read), as the joint plan computes them from the same history."""
        cfg = self.model.config
        if self.message_shape is None or not senders:
            return [[] for _ in senders]
        requests = [[state] * cfg.n_agents for _, state in senders]  # the sender's window in every slot
        rows = encode_rows(self.loaded, requests, 0)
        model = self._model(precision)
        step_valid = rows.step_valid.to(self.device)
        emb, _ = model.prefix(rows.prefix.to(self.device), rows.agent.to(self.device), step_valid,
                              capacity=rows.prefix.shape[1])
        n = emb.shape[0]
        reps = -(-MIN_ROWS // n)  # the same rows as the joint plan's _contexts, for the same rounding
        hist = emb[:, : cfg.context_len * cfg.transition_dim].repeat(reps, 1, 1)
        msg, ok = model.send_context(hist, step_valid.repeat(reps, 1))
        out = []
        for r, (agent, _) in enumerate(senders):
            row = r * cfg.n_agents + agent
            out.append([Message(agent, k, msg[row, :, s].float().cpu().numpy(), ok[row].cpu().numpy())
                        for s, k in enumerate(cfg.neighbours[agent])])
        return out

    def plan_agent(self, agent: int, state: AgentState, received: Sequence[Message], config: PlannerConfig,
                   seed: int | None = None) -> tuple[AgentPlan, list[Message]]:
        """Decentralized planning: agent ``agent`` plans from its own window and the messages its neighbours sent
        for this step; returns its plan and the messages it sends them for the next step (computed from its
        history plus this step, whose reward it does not know yet and which no message reads).

        For the same seed the action is bit for bit the joint plan's (fp32)."""
        cfg = self.model.config
        if not 0 <= agent < cfg.n_agents:
            raise InvalidRequest(f"agent: an index in [0, {cfg.n_agents}), got {agent}", "agent")
        plan = self.plan([[state] * cfg.n_agents], config, seeds=[seed], only=[[agent]], received=[list(received)])
        mine = plan[0].agents[0]
        nxt = next_history(state, mine.action, cfg.context_len)
        return mine, self.messages([(agent, nxt)], config.precision)[0]

    def _package(
        self,
        actions: torch.Tensor,
        values: torch.Tensor,
        returns: torch.Tensor,
        traj: torch.Tensor | None,
        agent: torch.Tensor,
        request_of: list[int],
        n_requests: int,
    ) -> list[list[AgentPlan]]:
        tok = self.loaded.tokenizer
        act_tokens = actions.cpu().numpy()
        act_values = values.cpu().numpy()
        out: list[list[AgentPlan]] = [[] for _ in range(n_requests)]
        for g in range(act_tokens.shape[0]):
            a = int(agent[g])
            if tok.discrete:
                action: Any = int(act_tokens[g, 0])
            else:
                action = act_values[g].astype(np.float32)
            trajectory = self._decode_trajectory(a, traj[g]) if traj is not None else None
            out[request_of[g]].append(AgentPlan(a, action, float(returns[g]), trajectory))
        return out

    def _decode_trajectory(self, agent: int, tokens: torch.Tensor) -> dict[str, list[list[float]]]:
        cfg, tok = self.model.config, self.loaded.tokenizer
        steps = tokens.cpu().numpy().reshape(-1, cfg.transition_dim)
        values = tok.decode(np.broadcast_to(steps[:, None], (steps.shape[0], cfg.n_agents, cfg.transition_dim)))[
            :, agent
        ]  # full observations: the columns the tokenizer dropped come back as their constants
        o, a = tok.obs_dim, tok.obs_dim + cfg.act_dim
        return {
            "observations": values[:, :o].tolist(),
            "actions": values[:, o:a].tolist(),
            "rewards": values[:, a].tolist(),
            "values": values[:, a + 1].tolist(),
        }


PLAIN_SUM = ValueSpec()
"""The paper's value column: the plain sum of every remaining reward, r_t included."""

_Found = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]
"""A search's answer per group: first action tokens (G, act_dim), their decoded values (G, act_dim) float,
predicted returns (G,) and the best trajectories' tokens (or None)."""


@dataclass
class _Part:
    """Everything a search needs, per group; ``run(index)`` searches the groups ``index`` (None: all)."""

    model: COMAT
    centers: tuple[torch.Tensor, torch.Tensor]
    """Bin centres (A, C, V) and inner bin edges (A, C, n_bins - 1) of every agent and column."""
    prefix: torch.Tensor
    agent: torch.Tensor
    step_valid: torch.Tensor
    emb: torch.Tensor
    cache: KVCache
    ctx: ContextKV | None
    legal: torch.Tensor | None
    config: PlannerConfig
    uniforms: torch.Tensor | None
    workspace: Callable[[], Workspace] | None = None
    """Where the native stepper takes its buffers (called in the searching thread); None: the torch stepper."""
    stop: Callable[[], bool] | None = None
    """Asked before every token: True ends the search (:class:`SearchStopped`)."""
    value: ValueSpec = PLAIN_SUM
    """What the model's value column holds (how the search scores a beam)."""

    def select(self, index: torch.Tensor) -> _Part:
        """The part of groups ``index``."""
        uniforms = None
        if self.uniforms is not None:  # (draws, G * W * E): these groups' columns
            draws = self.uniforms.view(self.uniforms.shape[0], self.prefix.shape[0], -1)
            uniforms = draws[:, index].reshape(draws.shape[0], -1)
        return _Part(
            self.model, self.centers, self.prefix[index], self.agent[index], self.step_valid[index],
            self.emb[index], self.cache.select(index), self.ctx.select(index) if self.ctx is not None else None,
            self.legal[index] if self.legal is not None else None, self.config, uniforms, self.workspace,
            self.stop, self.value,
        )

    def run(self, index: torch.Tensor | None) -> _Found:
        groups = self.prefix.shape[0] if index is None else index.numel()
        pad = -groups % MIN_ROWS if self.config.mode == "greedy" else 0
        if pad:  # greedy runs one row per group: repeat the first group up to a multiple of MIN_ROWS rows
            index = torch.arange(groups, device=self.prefix.device) if index is None else index
            index = torch.cat([index, index[:1].expand(pad)])
        part = self if index is None else self.select(index)
        search = _Search(part.model, part.centers, part.prefix, part.agent, part.step_valid, (part.emb, part.cache),
                         part.ctx, part.legal, part.config, part.uniforms,
                         part.workspace() if part.workspace is not None else None, part.value)
        search.stop = part.stop
        found = search.run()
        if not pad:
            return found
        actions, values, returns, traj = found
        return actions[:groups], values[:groups], returns[:groups], traj[:groups] if traj is not None else None


class _Search:
    """One batched search over G groups (agent x request)."""

    def __init__(
        self,
        model: COMAT,
        centers: tuple[torch.Tensor, torch.Tensor],
        prefix: torch.Tensor,
        agent: torch.Tensor,
        step_valid: torch.Tensor,
        encoded: tuple[torch.Tensor, KVCache],
        ctx: ContextKV | None,
        legal: torch.Tensor | None,
        config: PlannerConfig,
        uniforms: torch.Tensor | None,
        workspace: Workspace | None = None,
        value: ValueSpec = PLAIN_SUM,
    ) -> None:
        self.model, self.agent, self.ctx, self.legal = model, agent, ctx, legal
        self.centers, self.inner_edges = centers
        self.config, self.uniforms, self.n_draws = config, uniforms, 0
        self.value = value
        assert config.discount is not None, "the planner resolves the discount (PlannerConfig.for_model)"
        self.discount = config.discount
        self.cfg = model.config
        self.groups, self.t0 = prefix.shape
        greedy = config.mode == "greedy"
        # Greedy runs one row per group, over a multiple of MIN_ROWS rows in all (_Part.run pads the groups):
        # over fewer rows a CPU product's rounding can change with the row count, and a plan must not depend on
        # what shares its batch.
        self.width = 1 if greedy else config.beam_width
        self.expand_by = 1 if greedy else config.n_expand
        self.n_steps = config.steps
        max_new = self.n_steps * self.cfg.transition_dim - self.cfg.obs_dim
        args = (model, prefix, agent, step_valid, encoded, ctx, self.width * self.expand_by, max_new, self.expand_by)
        # The planner passes a workspace only where the native stepper takes the model.
        kind = NaiveStepper if config.mode == "naive" else KernelStepper if workspace is not None else CachedStepper
        self.stepper: Stepper = kind(*args, workspace=workspace)
        self.pos = self.t0  # window position of the next token
        self.stop: Callable[[], bool] | None = None
        self.current_obs = prefix[:, -self.cfg.obs_dim :]

    def _centers(self, col: int, rows: int) -> torch.Tensor:
        return self.centers[self.agent, col].repeat_interleave(rows, dim=0)  # (N, V)

    def _append(self, tokens: torch.Tensor, ctx: ContextKV | None) -> torch.Tensor:
        if self.stop is not None and self.stop():
            raise SearchStopped(f"stopped at window position {self.pos}")
        logits = self.stepper.step(tokens, self.pos, ctx)
        self.pos += 1
        return logits

    def _observation(self, logits: torch.Tensor, ctx: ContextKV | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The next observation's tokens, each top-1 (N, obs_dim), and the logits after them. The native stepper
        takes them in one call (``stop`` is then asked once, before it); the others token by token."""
        first = logits.argmax(dim=-1)
        if isinstance(self.stepper, KernelStepper):
            if self.stop is not None and self.stop():
                raise SearchStopped(f"stopped at window position {self.pos}")
            tokens, logits = self.stepper.top1_run(first, self.pos, self.cfg.obs_dim)
            self.pos += self.cfg.obs_dim
            return tokens, logits
        obs = [first]
        logits = self._append(first, ctx)
        for _ in range(self.cfg.obs_dim - 1):
            obs.append(logits.argmax(dim=-1))
            logits = self._append(obs[-1], ctx)
        return torch.stack(obs, dim=1), logits

    def _draw(self, rows: int) -> torch.Tensor:
        """The next uniform draw of every current row; the draws' columns follow the row order."""
        assert self.uniforms is not None
        u = self.uniforms[self.n_draws].view(self.groups, -1)[:, :rows].flatten()
        self.n_draws += 1
        return u

    def _actions(
        self, logits: torch.Tensor, rows: int, ctx: ContextKV | None, first: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pick the action tokens; returns (tokens (N, act_dim), the values they are acted at (N, act_dim),
        logits after the last one).

        Greedy rows take each dimension's expectation over its bins given the earlier tokens and condition the next
        dimension on that value's bin (``decoding='bin'``: the argmax token, acted at its centre). Sampled rows draw
        each token (cdf-filtered) and are acted at their bins' centres, what the search scores; with
        ``act='expectation'`` a sampled row is acted at each dimension's expectation given its earlier tokens
        instead. In the first step of a beam search with ``act='scored'`` each group's first row is greedy: the
        search scores the greedy action beside the sampled ones. A discrete action is its token."""
        picked, values = [], []
        continuous = not self.cfg.n_actions
        greedy_mode = self.config.mode == "greedy"
        greedy_rows = None  # beam search: the rows decoded greedily among the sampled ones
        if first and not greedy_mode and self.config.act == "scored":
            greedy_rows = torch.arange(self.groups * rows, device=logits.device) % rows == 0
        for k in range(self.cfg.act_dim):
            if self.legal is not None:
                logits = logits.masked_fill(~self.legal.repeat_interleave(rows, dim=0), float("-inf"))
            col = self.cfg.obs_dim + k
            centers = self._centers(col, rows) if continuous else None
            value = expectation(logits, centers) if centers is not None else None
            if greedy_mode or greedy_rows is not None:
                best = self._greedy_token(logits, value, col, rows)
            if greedy_mode:
                token = best
            else:
                assert self.uniforms is not None  # drawn for every mode but greedy
                token = sample(logits, self._draw(rows), self.config.cdf_act)
                if greedy_rows is not None:
                    token = torch.where(greedy_rows, best, token)
            if centers is None or value is None:
                acted = token.float()
            elif greedy_mode:
                acted = value if self.config.decoding == "expectation" else centers.gather(1, token[:, None])[:, 0]
            elif self.config.act == "expectation" and self.config.decoding == "expectation":
                acted = value
            else:
                acted = centers.gather(1, token[:, None])[:, 0]
                if greedy_rows is not None and self.config.decoding == "expectation":
                    acted = torch.where(greedy_rows, value, acted)
            picked.append(token)
            values.append(acted)
            logits = self._append(token, ctx)
        return torch.stack(picked, dim=1), torch.stack(values, dim=1), logits

    def _greedy_token(self, logits: torch.Tensor, value: torch.Tensor | None, col: int, rows: int) -> torch.Tensor:
        """COMAT-BC's token: the bin the expected value falls in (``decoding='expectation'``), else the argmax."""
        if value is not None and self.config.decoding == "expectation":
            edges = self.inner_edges[self.agent, col].repeat_interleave(rows, dim=0)  # (N, n_bins - 1)
            return (value[:, None] >= edges).sum(dim=-1)  # the bin the acted value falls in
        return logits.argmax(dim=-1)

    def _scores(self, rewards: torch.Tensor, value: torch.Tensor, t: int) -> torch.Tensor:
        """Each row's predicted return after step ``t``: the discounted expected rewards r_0..r_t, then the
        discounted value at step t, each reward counted once. A 'discounted' value V_t starts at r_{t+1}, so it
        follows r_t at discount^(t+1); a 'sum' value R_t already holds r_t, so it replaces it, at discount^t."""
        discounts = self.discount ** torch.arange(t + 2, device=rewards.device, dtype=torch.float32)
        if self.value.target == "discounted":
            return (rewards[:, : t + 1] * discounts[: t + 1]).sum(dim=-1) + value * discounts[t + 1]
        return (rewards[:, :t] * discounts[:t]).sum(dim=-1) + value * discounts[t]

    def run(self) -> _Found:
        cfg, w, e = self.cfg, self.width, self.expand_by
        rew_col, val_col = cfg.transition_dim - 2, cfg.transition_dim - 1
        logits = self.stepper.first_logits(w * e)  # (G*W*E, V)
        rewards = torch.zeros(self.groups * w * e, self.n_steps, device=logits.device)
        history: list[torch.Tensor] = []  # generated tokens per row, reordered with the beams
        ctx = self.ctx  # one per group: the aggregator shares it among the group's consecutive rows
        for t in range(self.n_steps):
            acts, act_values, logits = self._actions(logits, w * e, ctx, first=t == 0)
            if t == 0:
                first_actions, first_values = acts, act_values
            rewards[:, t] = expectation(logits, self._centers(rew_col, w * e))
            r_token = logits.argmax(dim=-1)
            logits = self._append(r_token, ctx)
            value = expectation(logits, self._centers(val_col, w * e))
            last = t == self.n_steps - 1
            if not last:  # the value placeholder only matters for the next step's observation
                logits = self._append(torch.zeros_like(r_token), ctx)
            history.append(torch.cat([acts, r_token[:, None], torch.zeros_like(r_token)[:, None]], dim=1))
            values = self._scores(rewards, value, t).view(self.groups, w * e)
            scores, keep = values.topk(w, dim=-1)  # (G, W), best first
            flat = (keep + torch.arange(self.groups, device=keep.device)[:, None] * (w * e)).flatten()
            first_actions, first_values, history = first_actions[flat], first_values[flat], [h[flat] for h in history]
            if last:
                break
            rewards, logits = rewards[flat], logits[flat]
            self.stepper.select(flat)
            obs, logits = self._observation(logits, ctx)
            history.append(obs)
            again = torch.arange(self.groups * w, device=logits.device).repeat_interleave(e)
            rewards, first_actions, first_values = rewards[again], first_actions[again], first_values[again]
            logits = logits[again]
            history = [h[again] for h in history]
            self.stepper.expand()
        rows = torch.arange(self.groups, device=scores.device) * w  # topk sorts: each group's best beam is its first
        traj = None
        if self.config.return_trajectory:
            traj = self._trajectory(history, rows)
        return first_actions[rows], first_values[rows], scores[:, 0], traj

    def _trajectory(self, history: list[torch.Tensor], rows: torch.Tensor) -> torch.Tensor:
        """Tokens of the best beams from the current observation on, (G, n_steps * transition_dim)."""
        gen = torch.cat([h[rows] for h in history], dim=1)
        return torch.cat([self.current_obs, gen], dim=1)
