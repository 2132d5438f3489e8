"""Property-based fuzzing of the planning path itself, over REST and gRPC, on real servers.

Generated names never resolve, so schema-driven fuzzing alone stops at the 404s and 422s in front of the planner.
Here every request names a model the server holds (the bundled ``halfcheetah-medium``: 2 agents, its obs_dim,
act_dim, T_p and T_h read from its manifest) and about half are valid: an observation of the right length,
histories of 0..T_p steps with matching lengths, planner overrides drawn from the settings table's ranges (small
searches: beam_width 1..4, n_expand 1..2, horizon 0..T_h, so each plan takes milliseconds). The others are one
near-valid mutation of a valid request each: a wrong length, a NaN or an infinity (JSON's ``NaN`` and
``Infinity``, a ``1e400`` that overflows, a double beyond float32), a setting out of its range or of the wrong
type, an unknown key, a bad agent index, an unknown or malformed model reference, an oversized body.

Whatever is sent: never a server error (bar the 504 a deadline of 0 may get). Valid requests plan (200, gRPC
OK) finite actions of the model's shape within its action bounds; invalid ones are refused naming the field (422
``invalid_request``, gRPC INVALID_ARGUMENT with ``comat-field``), an unknown model is a 404 / NOT_FOUND, an
oversized body a 413 / RESOURCE_EXHAUSTED. The same strategies drive ``POST /v1/plan`` and gRPC ``Plan``,
decentralized cases ``POST /v1/plan/agent`` and ``PlanAgent``, and generated episodes ``PlanStream`` sessions.
Every run draws the same cases (derandomized): CI never flakes on a lucky draw.
"""

from __future__ import annotations

import itertools
import json
import math
import random
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from servers import GrpcTestServer, rest_server

from client.grpc import PlannerGrpcClient
from comat_core.bundled import BUNDLED_NAME, publish_bundled
from comat_core.episode import AgentState
from comat_core.errors import InvalidRequest, NonFinitePlan, SessionAborted
from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.planning.settings import SETTING, SETTINGS
from comat_core.registry import Registry, open_registry
from comat_wire.agents import Message, message_shape
from comat_wire.grpc import messages as convert
from comat_wire.grpc._gen import planner_pb2 as pb
from comat_wire.grpc._gen import planner_pb2_grpc as pb_grpc
from service.rest.deps import AppOptions
from service.settings import Settings

MAX_BEAM_WIDTH = 16
"""The test servers' --max-beam-width (a request above it is refused)."""
MAX_N_EXPAND = 4
"""The test servers' --max-n-expand."""
MAX_BODY = 4 * 1024 * 1024
"""Largest REST body and gRPC message (comat-serve's default)."""
FUZZ = settings(max_examples=80, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
"""Bounded and deterministic: the same 80 cases on every run."""
INT32 = 2**31 - 1


# -- the model the requests are for --


@dataclass(frozen=True)
class Target:
    """What a valid request for one published model looks like, read from its manifest."""

    name: str
    version: int
    n_agents: int
    obs_dim: int
    act_dim: int
    context_len: int
    horizon: int
    neighbours: tuple[tuple[int, ...], ...]
    message: tuple[int, int] | None
    """(Tc, D) of a decentralized request's context messages (None: the model exchanges none)."""
    bounds: tuple[float, float] | None
    """The env's action bounds that planned actions stay within (None: not checked)."""
    max_beam_width: int
    max_n_expand: int
    allow_naive: bool
    """The serving planning service's limits."""

    @classmethod
    def of(cls, registry: Registry, ref: str, config: ServiceConfig, check_bounds: bool = True) -> Target:
        """The version ``ref`` names, as a service with ``config`` serves it."""
        version = registry.resolve(ref)
        manifest = registry.manifest(version.ref)
        cfg, spec = manifest["model_config"], manifest["env_spec"]
        assert spec["action_kind"] == "continuous", "the strategies write continuous actions"
        neighbours = cfg.get("neighbours") or spec["neighbours"]
        return cls(
            name=version.name, version=version.version, n_agents=int(cfg["n_agents"]), obs_dim=int(cfg["obs_dim"]),
            act_dim=int(cfg["act_dim"]), context_len=int(cfg["context_len"]), horizon=int(cfg["horizon"]),
            neighbours=tuple(tuple(int(j) for j in n) for n in neighbours), message=message_shape(cfg),
            bounds=(float(spec["action_low"]), float(spec["action_high"])) if check_bounds else None,
            max_beam_width=config.max_beam_width, max_n_expand=config.max_n_expand, allow_naive=config.allow_naive,
        )

    @property
    def refs(self) -> tuple[str, ...]:
        """References that name this version."""
        return self.name, f"{self.name}:{self.version}", f"{self.name}@default"


@dataclass(frozen=True)
class Case:
    """One generated request and the answer it must get."""

    body: dict[str, Any]
    """The REST body (NaN and infinities are sent as JSON's ``NaN`` / ``Infinity`` tokens)."""
    kind: str = "valid"
    """'valid' or the mutation's name."""
    status: int = 200
    """The REST status it must get: 200, 404, 413 or 422."""
    field: str | None = None
    """The field a 422 names (a prefix: pydantic also names the element, e.g. ``agents[0].observation[3]``)."""
    grpc: bool = True
    """Whether the request can be written as a protobuf message (wrong types and unknown keys cannot)."""
    grpc_field: str | None = None
    """The field gRPC names where it differs (a prefix; gRPC counts history steps by their rewards)."""
    also: tuple[int, ...] = ()
    """Other statuses it may get (a zero deadline may pass before or after the plan)."""
    overflow_literal: bool = False
    """Write infinities as ``1e400`` (JSON that parses to an infinity) instead of ``Infinity``."""

    def json(self) -> bytes:
        text = json.dumps(self.body)
        if self.overflow_literal:
            text = text.replace("Infinity", "1e400")
        return text.encode()


def names_field(got: str | None, want: str | None) -> bool:
    """Whether an error's field ``got`` is ``want`` or lies inside it (``want[0]``, ``want.part``)."""
    if want is None or got is None:
        return got == want
    return got == want or got.startswith((want + "[", want + "."))


# -- strategies: valid requests --


NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
BEYOND_FLOAT32 = st.sampled_from([3.5e38, -1e39, 1e300, -1.7e308])
"""Finite doubles that float32 cannot hold."""


def floats32() -> st.SearchStrategy[float]:
    """Finite float32 values: mostly the size of real observations, sometimes anything up to float32's limit."""
    return st.one_of(st.floats(-10, 10, width=32), st.floats(allow_nan=False, allow_infinity=False, width=32))


def vectors(n: int, values: st.SearchStrategy[float] | None = None) -> st.SearchStrategy[list[float]]:
    return st.lists(floats32() if values is None else values, min_size=n, max_size=n)


@st.composite
def histories(draw: st.DrawFn, model: Target, steps: int | None = None) -> dict[str, Any]:
    """An agent's own last h <= T_p steps (h drawn unless given), every part h long."""
    h = draw(st.integers(0, model.context_len)) if steps is None else steps
    return {
        "observations": [draw(vectors(model.obs_dim)) for _ in range(h)],
        "actions": [draw(vectors(model.act_dim)) for _ in range(h)],
        "rewards": draw(st.lists(floats32(), min_size=h, max_size=h)),
    }


@st.composite
def agent_inputs(draw: st.DrawFn, model: Target) -> dict[str, Any]:
    agent: dict[str, Any] = {"observation": draw(vectors(model.obs_dim))}
    history = draw(histories(model))
    if history["rewards"] or draw(st.booleans()):  # an empty history may be left out
        agent["history"] = history
    return agent


def planner_overrides(model: Target) -> st.SearchStrategy[dict[str, Any]]:
    """Overrides from the settings table's ranges, the search kept small: beam_width and n_expand always set
    (the planner's defaults, 64 x 2, are larger searches than a fuzz run needs), the others sometimes."""
    optional: dict[str, st.SearchStrategy[Any]] = {
        "horizon": st.none() | st.integers(0, model.horizon),
        "cdf_act": st.floats(0.0, 1.0, exclude_max=True),
        "discount": st.none() | st.floats(0.0, 1.0, exclude_min=True),
        **{s.name: st.sampled_from(s.choices) for s in SETTINGS if s.choices and s.name != "mode"},
        "mode": st.sampled_from([m for m in SETTING["mode"].choices if model.allow_naive or m != "naive"]),
        "seed": st.none() | st.integers(0, 2**62 - 1),
        "return_trajectory": st.booleans(),
    }
    assert set(optional) | {"beam_width", "n_expand"} == set(SETTING), "a setting the strategy does not draw"
    return st.fixed_dictionaries({"beam_width": st.integers(1, 4), "n_expand": st.integers(1, 2)},
                                 optional=optional)


@st.composite
def plan_bodies(draw: st.DrawFn, model: Target) -> dict[str, Any]:
    """A valid ``POST /v1/plan`` body for ``model``."""
    body: dict[str, Any] = {"agents": [draw(agent_inputs(model)) for _ in range(model.n_agents)],
                            "planner": draw(planner_overrides(model))}
    ref = draw(st.sampled_from((None, *model.refs)))
    if ref is not None:
        body["model"] = ref
    if draw(st.booleans()):
        order = draw(st.permutations(range(model.n_agents)))
        body["plan_agents"] = order[: draw(st.integers(1, model.n_agents))]
    if draw(st.booleans()):
        body["deadline_ms"] = draw(st.sampled_from([None, 60_000.0, 600_000]))
    return body


@st.composite
def messages_for(draw: st.DrawFn, model: Target, agent: int) -> list[dict[str, Any]]:
    """One context message from every neighbour of ``agent``, in the model's message shape (values of the size
    a model sends)."""
    assert model.message is not None
    tc, d = model.message
    return [{"sender": j, "context": [draw(vectors(d, st.floats(-100, 100, width=32))) for _ in range(tc)],
             "valid": draw(st.lists(st.booleans(), min_size=tc, max_size=tc))}
            for j in draw(st.permutations(model.neighbours[agent]))]


@st.composite
def agent_bodies(draw: st.DrawFn, model: Target) -> dict[str, Any]:
    """A valid ``POST /v1/plan/agent`` body: one agent's state and, once it has history, its neighbours'
    messages (at an episode's first step they may be sent or not)."""
    agent = draw(st.integers(0, model.n_agents - 1))
    state = draw(agent_inputs(model))
    body: dict[str, Any] = {"agent": agent, "state": state, "planner": draw(planner_overrides(model))}
    if model.message is not None and (history_steps(state) or draw(st.booleans())):
        body["messages"] = draw(messages_for(model, agent))
    ref = draw(st.sampled_from((None, *model.refs)))
    if ref is not None:
        body["model"] = ref
    return body


def history_steps(agent: Mapping[str, Any]) -> int:
    return len(agent.get("history", {}).get("rewards", []))


def pick_kind(draw: st.DrawFn, body: Mapping[str, Any], names: Sequence[str]) -> str:
    """'valid' about half the time, else one of ``names``, spread evenly over them: hypothesis draws small
    integers (and repeats earlier draws) far more often than others, so the choice goes through a PRNG seeded by
    the body drawn and one more integer."""
    seed = zlib.crc32(json.dumps(body).encode()) ^ draw(st.integers(0, 2**32 - 1))
    rng = random.Random(seed)
    kind = "valid" if rng.random() < 0.5 else rng.choice(list(names))
    event(kind)
    return kind


# -- strategies: near-valid mutations, one per case --


Mutation = Callable[[st.DrawFn, Target, dict[str, Any], str], Case]
"""Mutates one part of a request body in place (an agent input named ``where``, or the whole body) and says what
the request must get (its ``body`` left empty, filled by the caller)."""


def _with_history(draw: st.DrawFn, model: Target, agent: dict[str, Any], low: int = 1) -> dict[str, Any]:
    """Give ``agent`` a fresh valid history of at least ``low`` steps (at most T_p)."""
    history = agent["history"] = draw(histories(model, draw(st.integers(low, model.context_len))))
    return history


def _non_finite(draw: st.DrawFn, values: list[Any], kind: str, want: str) -> Case:
    value = draw(NON_FINITE | BEYOND_FLOAT32)
    values[draw(st.integers(0, len(values) - 1))] = value
    return Case({}, kind, 422, want, overflow_literal=math.isinf(value) and draw(st.booleans()))


def observation_length(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    n = draw(st.integers(0, 2 * model.obs_dim).filter(lambda k: k != model.obs_dim))
    agent["observation"] = (agent["observation"] * 2)[:n]
    return Case({}, "observation_length", 422, f"{where}.observation")


def observation_not_finite(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    """NaN or an infinity (JSON's tokens or ``1e400``), or a double float32 cannot hold."""
    return _non_finite(draw, agent["observation"], "observation_not_finite", f"{where}.observation")


def history_too_long(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    agent["history"] = draw(histories(model, model.context_len + draw(st.integers(1, 2))))
    return Case({}, "history_too_long", 422, f"{where}.history")


def history_lengths(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    """One part of the history a step longer or shorter than the others."""
    history = _with_history(draw, model, agent, low=0)
    part = draw(st.sampled_from(["observations", "actions", "rewards"]))
    h = len(history["rewards"])
    n = draw(st.integers(0, model.context_len).filter(lambda k: k != h))
    width = model.act_dim if part == "actions" else model.obs_dim
    history[part] = [0.25] * n if part == "rewards" else [[0.25] * width for _ in range(n)]
    # REST counts the steps by the observations (none: an empty list of no width), gRPC by the rewards
    want = f"{where}.history" if part == "observations" or h == 0 else f"{where}.history.{part}"
    return Case({}, "history_lengths", 422, want, grpc_field=f"{where}.history")


def history_row_width(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    history = _with_history(draw, model, agent)
    part = draw(st.sampled_from(["observations", "actions"]))
    row = history[part][draw(st.integers(0, len(history[part]) - 1))]
    if draw(st.booleans()):
        row.append(0.5)
    else:
        row.pop()
    return Case({}, "history_row_width", 422, f"{where}.history.{part}", grpc_field=f"{where}.history")


def history_not_finite(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    history = _with_history(draw, model, agent)
    part = draw(st.sampled_from(["observations", "actions", "rewards"]))
    values = history[part] if part == "rewards" else history[part][draw(st.integers(0, len(history[part]) - 1))]
    return _non_finite(draw, values, "history_not_finite", f"{where}.history.{part}")


def history_discrete_actions(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    """Action indices for a continuous model."""
    history = _with_history(draw, model, agent)
    h = len(history["rewards"])
    history["actions"] = draw(st.lists(st.integers(0, 10), min_size=h, max_size=h))
    return Case({}, "history_discrete_actions", 422, f"{where}.history.actions", grpc_field=f"{where}.history")


def legal_mask(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    """A legal-action mask for a continuous model (which takes none)."""
    agent["legal"] = draw(st.lists(st.booleans(), min_size=1, max_size=8))
    return Case({}, "legal_mask", 422, f"{where}.legal")


def agent_extra_key(draw: st.DrawFn, model: Target, agent: dict[str, Any], where: str) -> Case:
    key = draw(st.sampled_from(["obs", "mask", "reward", "observations"]))
    agent[key] = [0.0]
    return Case({}, "agent_extra_key", 422, f"{where}.{key}", grpc=False)


AGENT_MUTATIONS: dict[str, Mutation] = {m.__name__: m for m in (
    observation_length, observation_not_finite, history_too_long, history_lengths, history_row_width,
    history_not_finite, history_discrete_actions, legal_mask, agent_extra_key)}
"""Mutations of one agent's input (``where``: its field, ``agents[i]`` or ``state``)."""


def _bad_setting(model: Target) -> st.SearchStrategy[tuple[str, Any]]:
    """A setting and a value of its type outside its range or choices (each can be written in protobuf)."""
    ints = {"beam_width": st.integers(-INT32 - 1, 0) | st.integers(model.max_beam_width + 1, INT32),
            "n_expand": st.integers(-INT32 - 1, 0) | st.integers(model.max_n_expand + 1, INT32),
            "horizon": st.integers(-INT32 - 1, -1) | st.integers(model.horizon + 1, INT32),
            "seed": st.integers(-(2**63), -1) | st.integers(2**62, 2**63 - 1)}
    floats = {"cdf_act": st.floats(max_value=0.0, exclude_max=True, allow_nan=False) | st.floats(min_value=1.0),
              "discount": st.floats(max_value=0.0, allow_nan=False) | st.floats(min_value=1.0, exclude_min=True)}
    return st.one_of(
        *(st.tuples(st.just(name), values) for name, values in ints.items()),
        *(st.tuples(st.just(name), values | st.just(math.nan)) for name, values in floats.items()),
        *(st.tuples(st.just(s.name), _not_one_of(s.choices)) for s in SETTINGS if s.choices),
    )


def _not_one_of(choices: Sequence[str]) -> st.SearchStrategy[str]:
    return st.text(max_size=12).filter(lambda v: v not in choices)


WRONG_TYPES: dict[type, list[Any]] = {int: ["4", 2.0, True, [1]], float: ["0.5", True, [0.5]],
                                      str: [3, True, ["beam"]], bool: [1, "true", 0.0]}
"""JSON values of another type than the setting's (strict: none stands in for another)."""


def setting_out_of_range(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    name, value = draw(_bad_setting(model))
    body["planner"][name] = value
    return Case({}, "setting_out_of_range", 422, f"planner.{name}",
                overflow_literal=isinstance(value, float) and math.isinf(value) and draw(st.booleans()))


def setting_wrong_type(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    setting = draw(st.sampled_from(SETTINGS))
    body["planner"][setting.name] = draw(st.sampled_from(WRONG_TYPES[setting.type]))
    return Case({}, "setting_wrong_type", 422, f"planner.{setting.name}", grpc=False)


def setting_unknown(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    key = draw(st.from_regex(r"[a-z][a-z_]{0,11}", fullmatch=True).filter(lambda k: k not in SETTING))
    body["planner"][key] = draw(st.sampled_from([1, 0.5, "beam", True]))
    return Case({}, "setting_unknown", 422, f"planner.{key}", grpc=False)


def setting_null(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    """null is the planner's default (beam_width 64, even on a server whose limit is lower: a server's limit
    binds what a request asks for, not the default), still a valid plan; gRPC leaves the field unset."""
    body["planner"].update(beam_width=None, horizon=0, mode=draw(st.sampled_from(["beam", "greedy"])))
    return Case({}, "setting_null")


def model_unknown(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    body["model"] = draw(st.sampled_from([f"{model.name}:{model.version + 1}", f"{model.name}@nope",
                                          "no-such-model", f"{model.name}:{INT32}", f"{model.name}-x"]))
    return Case({}, "model_unknown", 404)


def model_malformed(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    body["model"] = draw(st.sampled_from(["", "bad name", f"{model.name}:0", f"{model.name}:99999999999",
                                          f"{model.name}@", "-x", "a" * 129, f"{model.name}:-1"]))
    return Case({}, "model_malformed", 422, "model")


def deadline_bad(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    body["deadline_ms"] = draw(st.sampled_from([-1.0, -1e-9, 600_000.5, 1e300, math.nan, math.inf, -math.inf]))
    return Case({}, "deadline_bad", 422, "deadline_ms", grpc=False)  # gRPC's deadline is the call's


def deadline_zero(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    """The deadline has passed on arrival: planned before the worker looks at the clock, or a 504."""
    body["deadline_ms"] = 0
    return Case({}, "deadline_zero", also=(504,), grpc=False)


def extra_key(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    key = draw(st.sampled_from(["agent_count", "models", "seed", "timeout"]))
    body[key] = 1
    return Case({}, "extra_key", 422, key, grpc=False)


def oversized(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    """An observation of a million values: a body (a message) over the servers' limit."""
    (body["agents"][0] if where == "agents" else body["state"])["observation"] = [0.0] * (MAX_BODY // 4 + 1)
    return Case({}, "oversized", 413)


REQUEST_MUTATIONS: dict[str, Mutation] = {m.__name__: m for m in (
    setting_out_of_range, setting_wrong_type, setting_unknown, setting_null, model_unknown, model_malformed,
    deadline_bad, deadline_zero, extra_key, oversized)}
"""Mutations of the parts a joint and a decentralized request share (``where``: the agents' field)."""


def agent_count(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    body["agents"] = (body["agents"] * 4)[: draw(st.sampled_from([0, 1, model.n_agents + 1, model.n_agents + 3]))]
    return Case({}, "agent_count", 422, "agents")


def plan_agents(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    value = draw(st.sampled_from([[model.n_agents], [0, model.n_agents + 5], [0, 0], [-1], [INT32], [1024], []]))
    body["plan_agents"] = value
    return Case({}, "plan_agents", 422, "plan_agents", grpc=bool(value))  # gRPC: none listed means all


JOINT_MUTATIONS: dict[str, Mutation] = {"agent_count": agent_count, "plan_agents": plan_agents}
REST_ONLY = {"agent_extra_key", "setting_wrong_type", "setting_unknown", "deadline_bad", "deadline_zero",
             "extra_key"}
"""Mutations protobuf cannot carry (the gRPC tests leave them out rather than filter half their cases away)."""


def _names(names: Sequence[str], grpc: bool) -> list[str]:
    return [k for k in names if not (grpc and k in REST_ONLY)]


@st.composite
def plan_cases(draw: st.DrawFn, model: Target, grpc: bool = False) -> Case:
    """A ``POST /v1/plan`` case (``grpc``: one protobuf can carry): about half valid requests, the others one
    near-valid mutation each."""
    body = draw(plan_bodies(model))
    kind = pick_kind(draw, body, _names([*AGENT_MUTATIONS, *REQUEST_MUTATIONS, *JOINT_MUTATIONS], grpc))
    if kind == "valid":
        return Case(body)
    if kind in AGENT_MUTATIONS:
        i = draw(st.integers(0, model.n_agents - 1))
        case = AGENT_MUTATIONS[kind](draw, model, body["agents"][i], f"agents[{i}]")
    else:
        case = {**REQUEST_MUTATIONS, **JOINT_MUTATIONS}[kind](draw, model, body, "agents")
    return replace(case, body=body)


def agent_index(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    body["agent"] = draw(st.integers(model.n_agents, 1023) | st.integers(-INT32 - 1, -1))
    return Case({}, "agent_index", 422, "agent")


def _messages(draw: st.DrawFn, model: Target, body: dict[str, Any]) -> list[dict[str, Any]]:
    """The body's messages, with a history so that every neighbour's message is needed."""
    if not history_steps(body["state"]):
        _with_history(draw, model, body["state"])
    messages: list[dict[str, Any]] = body.get("messages") or draw(messages_for(model, body["agent"]))
    body["messages"] = messages
    return messages


def message_missing(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    messages = _messages(draw, model, body)
    messages.pop(draw(st.integers(0, len(messages) - 1)))
    return Case({}, "message_missing", 422, "messages")


def message_sender(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    """A message from an agent that is no neighbour (itself, another, or none of the model's)."""
    messages = _messages(draw, model, body)
    k = draw(st.integers(0, len(messages) - 1))
    messages[k]["sender"] = draw(st.sampled_from(
        [j for j in range(model.n_agents + 2) if j not in model.neighbours[body["agent"]]]))
    return Case({}, "message_sender", 422, f"messages[{k}]")


def message_shape_wrong(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    messages = _messages(draw, model, body)
    k = draw(st.integers(0, len(messages) - 1))
    what = draw(st.sampled_from(["rows", "width", "valid"]))
    if what == "rows":
        messages[k]["context"].append(messages[k]["context"][0])
    elif what == "width":
        for row in messages[k]["context"]:
            row.append(0.5)
    else:
        messages[k]["valid"].append(True)
    # gRPC splits the context into one row per valid flag: a count that does not divide is "messages"
    return Case({}, "message_shape_wrong", 422, f"messages[{k}]", grpc_field="messages")


def message_not_finite(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    messages = _messages(draw, model, body)
    k = draw(st.integers(0, len(messages) - 1))
    context = messages[k]["context"]
    return _non_finite(draw, context[draw(st.integers(0, len(context) - 1))], "message_not_finite",
                       f"messages[{k}].context")


def message_too_large(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    """A finite float32 context value far beyond any a model sends (from 1e20 on, the receiver's layer norm
    overflows to NaN)."""
    messages = _messages(draw, model, body)
    k = draw(st.integers(0, len(messages) - 1))
    context = messages[k]["context"]
    row = context[draw(st.integers(0, len(context) - 1))]
    row[draw(st.integers(0, len(row) - 1))] = draw(st.sampled_from([1e7, -1e20, 3e38]))
    return Case({}, "message_too_large", 422, f"messages[{k}].context")


def message_duplicate(draw: st.DrawFn, model: Target, body: dict[str, Any], where: str) -> Case:
    messages = _messages(draw, model, body)
    messages.append(json.loads(json.dumps(messages[draw(st.integers(0, len(messages) - 1))])))
    return Case({}, "message_duplicate", 422, "messages")


MESSAGE_MUTATIONS: dict[str, Mutation] = {m.__name__: m for m in (
    agent_index, message_missing, message_sender, message_shape_wrong, message_not_finite, message_too_large,
    message_duplicate)}
"""Mutations of a decentralized request's agent index and messages."""


@st.composite
def agent_cases(draw: st.DrawFn, model: Target, grpc: bool = False) -> Case:
    """A ``POST /v1/plan/agent`` case (``grpc``: one protobuf can carry): about half valid, the others one
    mutation each (of the state, the messages, the agent index or the rest)."""
    body = draw(agent_bodies(model))
    message_kinds = [k for k in MESSAGE_MUTATIONS if model.message is not None or k == "agent_index"]
    kind = pick_kind(draw, body, _names([*AGENT_MUTATIONS, *REQUEST_MUTATIONS, *message_kinds], grpc))
    if kind == "valid":
        return Case(body)
    if kind in AGENT_MUTATIONS:
        case = AGENT_MUTATIONS[kind](draw, model, body["state"], "state")
        if model.message is not None and history_steps(body["state"]) and not body.get("messages"):
            body["messages"] = draw(messages_for(model, body["agent"]))  # only the state is wrong
    else:
        case = {**REQUEST_MUTATIONS, **MESSAGE_MUTATIONS}[kind](draw, model, body, "state")
    return replace(case, body=body)


# -- servers --


@dataclass
class Servers:
    model: Target
    url: str
    grpc: GrpcTestServer


@pytest.fixture(scope="module")
def servers(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Servers]:
    """REST and gRPC over one planning service with comat-serve's defaults (limits lowered, naive on) and the
    bundled model, as a first start publishes it."""
    root: Path = tmp_path_factory.mktemp("fuzz")
    registry = open_registry(root / "home")
    assert publish_bundled(registry) is not None, "the bundled model is not installed"
    config = Settings.model_validate({"max_beam_width": MAX_BEAM_WIDTH, "max_n_expand": MAX_N_EXPAND,
                                      "allow_naive": True, "max_wait_ms": 0.0}).service_config()
    service = PlanningService(registry, config)
    grpc_server = GrpcTestServer(service, max_message_bytes=MAX_BODY)
    try:
        with rest_server(service, AppOptions(default_model=BUNDLED_NAME, max_body_bytes=MAX_BODY)) as rest:
            yield Servers(Target.of(registry, BUNDLED_NAME, config), rest.url, grpc_server)
    finally:
        grpc_server.stop()
        service.close()


# -- what an answer must hold --


def check_action(action: Any, model: Target) -> None:
    assert isinstance(action, list) and len(action) == model.act_dim, action
    assert all(isinstance(x, float) and math.isfinite(x) for x in action), action
    if model.bounds is not None:
        low, high = model.bounds
        assert all(low - 1e-6 <= x <= high + 1e-6 for x in action), (action, model.bounds)


def check_agent_plan(plan: Mapping[str, Any], planner: Mapping[str, Any], model: Target) -> None:
    """One planned agent: a finite action in bounds and return, its trajectory exactly when asked for."""
    check_action(plan["action"], model)
    assert math.isfinite(plan["predicted_return"]), plan
    trajectory = plan["trajectory"]
    if not planner.get("return_trajectory"):
        assert trajectory is None
        return
    horizon = model.horizon if planner.get("horizon") is None else planner["horizon"]
    steps = 1 if planner.get("mode") == "greedy" else horizon + 1
    assert trajectory is not None, "return_trajectory asked for a trajectory"
    assert np.shape(trajectory["observations"]) == (steps, model.obs_dim)
    assert np.shape(trajectory["actions"]) == (steps, model.act_dim)
    assert len(trajectory["rewards"]) == len(trajectory["values"]) == steps
    assert all(np.isfinite(np.asarray(trajectory[k], float)).all() for k in trajectory)


def check_plan(answer: Mapping[str, Any], body: Mapping[str, Any], model: Target) -> None:
    """A joint plan: the model's version, every asked-for agent once (ascending), finite actions in bounds."""
    assert answer["model"] == {"name": model.name, "version": model.version}
    assert [a["agent"] for a in answer["agents"]] == sorted(body.get("plan_agents") or range(model.n_agents))
    for plan in answer["agents"]:
        check_agent_plan(plan, body["planner"], model)
    timings = answer["timings"]
    assert all(math.isfinite(timings[k]) and timings[k] >= 0 for k in ("queue_ms", "plan_ms", "total_ms"))
    assert timings["batch_size"] >= 1


def check_agent_answer(answer: Mapping[str, Any], body: Mapping[str, Any], model: Target,
                       messages: Sequence[Mapping[str, Any]]) -> None:
    """A decentralized plan: that agent's action, and one finite message for each neighbour in the model's
    shape."""
    assert answer["model"] == {"name": model.name, "version": model.version}
    assert answer["agent"]["agent"] == body["agent"]
    check_agent_plan(answer["agent"], body["planner"], model)
    if model.message is not None:
        assert sorted(m["receiver"] for m in messages) == sorted(model.neighbours[body["agent"]])
        for m in messages:
            assert np.shape(m["context"]) == model.message and len(m["valid"]) == model.message[0]
            assert np.isfinite(np.asarray(m["context"], float)).all()


def report(what: str, stats: Counter[str]) -> None:
    """Print where the cases went (``pytest -s`` shows it) and hold that the planner was reached."""
    total = sum(stats.values())
    planned = sum(n for k, n in stats.items() if k.endswith((" 200", " OK")))
    print(f"\n{what}: {total} cases, {planned} planned ({planned / max(total, 1):.0%})")
    for key, n in sorted(stats.items()):
        print(f"  {key}: {n}")
    assert total >= 50 and planned >= 0.3 * total, stats


# -- REST --


REST_CODES = {404: "model_not_found", 413: "payload_too_large", 422: "invalid_request", 504: "deadline_exceeded"}


def rest_answer(client: httpx.Client, path: str, case: Case, stats: Counter[str]) -> dict[str, Any] | None:
    """Send the case, check the answer's status and error; the answer's JSON when it planned."""
    response = client.post(path, content=case.json(), headers={"content-type": "application/json"})
    status = response.status_code
    stats[f"{case.kind} {status}"] += 1
    assert status == case.status or status in case.also, f"{case.kind}: {status} {response.text[:500]}"
    body = response.json()
    if status == 200:
        return dict(body)
    error = body["error"]
    assert error["code"] == REST_CODES[status], error
    if status == 422:
        assert names_field(error["field"], case.field), (error, case.field)
    return None


def test_rest_plans_fuzzed_requests(servers: Servers) -> None:
    """``POST /v1/plan``: 80 generated cases, about half of them planned."""
    model, stats = servers.model, Counter[str]()
    with httpx.Client(base_url=servers.url, timeout=60.0) as client:

        @given(case=plan_cases(model))
        @FUZZ
        def check(case: Case) -> None:
            answer = rest_answer(client, "/v1/plan", case, stats)
            if answer is not None:
                check_plan(answer, case.body, model)

        check()
    report("REST POST /v1/plan", stats)


def test_rest_plans_fuzzed_agent_requests(servers: Servers) -> None:
    """``POST /v1/plan/agent``: 80 generated decentralized cases."""
    model, stats = servers.model, Counter[str]()
    with httpx.Client(base_url=servers.url, timeout=60.0) as client:

        @given(case=agent_cases(model))
        @FUZZ
        def check(case: Case) -> None:
            answer = rest_answer(client, "/v1/plan/agent", case, stats)
            if answer is not None:
                check_agent_answer(answer, case.body, model, answer["messages"])

        check()
    report("REST POST /v1/plan/agent", stats)


# -- gRPC --


def _flat(rows: Sequence[Any]) -> list[Any]:
    return [x for row in rows for x in (row if isinstance(row, list) else [row])]


def agent_message(agent: Mapping[str, Any]) -> pb.AgentInput:
    """A REST agent input as an ``AgentInput`` (rows flattened, integer actions as ``discrete_actions``)."""
    history = agent.get("history", {})
    actions = history.get("actions", [])
    msg = pb.History(observations=_flat(history.get("observations", [])), rewards=history.get("rewards", []))
    if actions and all(isinstance(a, int) for a in actions):
        msg.discrete_actions.extend(actions)
    else:
        msg.actions.extend(_flat(actions))
    return pb.AgentInput(observation=agent["observation"], history=msg, legal=agent.get("legal") or [])


def planner_message(planner: Mapping[str, Any]) -> pb.PlannerOverrides:
    return pb.PlannerOverrides(**{k: v for k, v in planner.items() if v is not None})


def plan_message(body: Mapping[str, Any], model: Target) -> pb.PlanRequest:
    return pb.PlanRequest(model=body.get("model", model.name), agents=[agent_message(a) for a in body["agents"]],
                          plan_agents=body.get("plan_agents") or [], planner=planner_message(body["planner"]))


def agent_plan_message(body: Mapping[str, Any], model: Target) -> pb.AgentPlanRequest:
    return pb.AgentPlanRequest(
        model=body.get("model", model.name), agent=body["agent"], state=agent_message(body["state"]),
        messages=[pb.ContextMessage(sender=m["sender"], receiver=body["agent"], context=_flat(m["context"]),
                                    valid=m["valid"]) for m in body.get("messages", [])],
        planner=planner_message(body["planner"]))


GRPC_CODES = {200: grpc.StatusCode.OK, 404: grpc.StatusCode.NOT_FOUND, 413: grpc.StatusCode.RESOURCE_EXHAUSTED,
              422: grpc.StatusCode.INVALID_ARGUMENT}


def grpc_answer(call: Callable[[], Any], case: Case, stats: Counter[str]) -> Any:
    """Make the call, check its status (and the field it names) against the case; the response when it planned."""
    response, code, meta, details = None, grpc.StatusCode.OK, {}, ""
    try:
        response = call()
    except grpc.RpcError as err:
        failed: Any = err
        code, details = failed.code(), failed.details() or ""
        meta = dict(failed.trailing_metadata() or ())
    stats[f"{case.kind} {code.name}"] += 1
    assert code == GRPC_CODES[case.status], f"{case.kind}: {code} {details[:300]} {meta}"
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        want = case.grpc_field or case.field
        assert names_field(meta.get("comat-field"), want), (details[:300], meta, want)
    if code == grpc.StatusCode.NOT_FOUND:
        assert meta.get("comat-error") == "ModelNotFound", meta
    return response


@pytest.fixture(scope="module")
def stub(servers: Servers) -> Iterator[pb_grpc.PlannerStub]:
    """A raw stub whose channel sends up to 64 MiB, so that the server's own limit is what refuses a message."""
    big = 64 * 1024 * 1024
    with grpc.insecure_channel(servers.grpc.target, options=[("grpc.max_send_message_length", big),
                                                             ("grpc.max_receive_message_length", big)]) as channel:
        yield pb_grpc.PlannerStub(channel)


def test_grpc_plans_fuzzed_requests(servers: Servers, stub: pb_grpc.PlannerStub) -> None:
    """gRPC ``Plan``: the same strategy, the cases protobuf can carry."""
    model, stats = servers.model, Counter[str]()

    @given(case=plan_cases(model, grpc=True).filter(lambda c: c.grpc))
    @FUZZ
    def check(case: Case) -> None:
        response = grpc_answer(lambda: stub.Plan(plan_message(case.body, model), timeout=60), case, stats)
        if response is not None:
            check_plan(convert.response_dict(response), case.body, model)

    check()
    report("gRPC Plan", stats)


def test_grpc_plans_fuzzed_agent_requests(servers: Servers, stub: pb_grpc.PlannerStub) -> None:
    """gRPC ``PlanAgent``: the decentralized cases protobuf can carry."""
    model, stats = servers.model, Counter[str]()

    @given(case=agent_cases(model, grpc=True).filter(lambda c: c.grpc))
    @FUZZ
    def check(case: Case) -> None:
        response = grpc_answer(lambda: stub.PlanAgent(agent_plan_message(case.body, model), timeout=60), case,
                               stats)
        if response is not None:
            messages = [{"receiver": m.receiver, "context": np.asarray(m.context).reshape(len(m.valid), -1),
                         "valid": list(m.valid)} for m in response.messages]
            check_agent_answer(convert.agent_response_dict(response), case.body, model, messages)

    check()
    report("gRPC PlanAgent", stats)


# -- gRPC streaming sessions --


@dataclass(frozen=True)
class Episode:
    """A generated episode of every agent's stream, and perhaps one bad step that must end it."""

    planner: dict[str, Any]
    seed: int | None
    steps: list[list[dict[str, Any]]]
    """steps[t][i]: agent i's step t (``observation``, ``reward``, ``action_taken``)."""
    bad: tuple[int, dict[str, Any], str] | None = None
    """(agent, its next step's arguments, the field its refusal names), sent after ``steps``."""


@st.composite
def bad_steps(draw: st.DrawFn, model: Target, t: int) -> tuple[dict[str, Any], str]:
    """Step ``t``'s arguments with one thing wrong, and the field its refusal names."""
    step: dict[str, Any] = {"observation": draw(vectors(model.obs_dim)), "reward": 1.0}
    what = draw(st.sampled_from(["observation", "observation", "reward", "reward", "action_taken",
                                 "discrete_action_taken", "legal", "t"]))
    if what == "observation":
        if draw(st.booleans()):
            step["observation"] = step["observation"][: draw(st.integers(0, model.obs_dim - 1))]
        else:
            step["observation"][draw(st.integers(0, model.obs_dim - 1))] = draw(NON_FINITE | BEYOND_FLOAT32)
    elif what == "reward":  # missing after step 0, or not finite (beyond float32: an infinity on the wire)
        step["reward"] = draw(st.none() | NON_FINITE | BEYOND_FLOAT32)
    elif what == "action_taken":
        step["action_taken"] = draw(st.lists(floats32(), min_size=1, max_size=model.act_dim + 2).filter(
            lambda a: len(a) != model.act_dim))
    elif what == "discrete_action_taken":  # an index for a continuous model
        step["action_taken"] = draw(st.integers(0, 5))
    elif what == "legal":
        step["legal"] = draw(st.lists(st.booleans(), min_size=1, max_size=6))
    else:
        step["t"] = draw(st.sampled_from([-1, t + 1, INT32, t - 1 if t else 5]))
    return step, f"step.{what}"


@st.composite
def episodes(draw: st.DrawFn, model: Target) -> Episode:
    planner = draw(planner_overrides(model))
    planner.pop("seed", None)  # the session's seed is its own
    n_steps = draw(st.integers(1, model.context_len + 2))  # past T_p: the session forgets what it no longer reads
    steps = []
    for t in range(n_steps):
        row = []
        for _ in range(model.n_agents):
            step: dict[str, Any] = {"observation": draw(vectors(model.obs_dim))}
            if t:
                step["reward"] = draw(floats32())
                if draw(st.integers(0, 3)) == 0:  # it executed another action than the planned one
                    step["action_taken"] = draw(vectors(model.act_dim))
            row.append(step)
        steps.append(row)
    seed = draw(st.none() | st.integers(0, 2**62 - 1))
    if draw(st.integers(0, 2)) == 0:
        return Episode(planner, seed, steps)
    agent = draw(st.integers(0, model.n_agents - 1))
    bad, where = draw(bad_steps(model, n_steps))
    return Episode(planner, seed, steps, (agent, bad, where))


def test_grpc_streams_fuzzed_episodes(servers: Servers) -> None:
    """``PlanStream``: 12 generated episodes, each agent on its own stream of one session, stepped in turn with
    generated observations, rewards and executed actions; most end with a bad step, which is refused naming the
    field and takes the session down (its other streams' next step is ABORTED). No session outlives its
    episode."""
    model, stats = servers.model, Counter[str]()
    ids = itertools.count()

    with PlannerGrpcClient(servers.grpc.target) as client:

        @given(episode=episodes(model))
        @settings(FUZZ, max_examples=12)
        def check(episode: Episode) -> None:
            session = f"fuzz-{next(ids)}"
            streams = [client.agent_stream(session, model.name, i, model.n_agents,
                                           planner=episode.planner, seed=episode.seed, timeout_s=60)
                       for i in range(model.n_agents)]
            try:
                for t, row in enumerate(episode.steps):
                    for i, (stream, step) in enumerate(zip(streams, row, strict=True)):
                        reply = stream.step(**step)
                        stats["step OK"] += 1
                        assert (reply["t"], reply["agent"]) == (t, i)
                        assert reply["model"] == {"name": model.name, "version": model.version}
                        check_action(reply["action"], model)
                        assert math.isfinite(reply["predicted_return"])
                if episode.bad is not None:
                    agent, bad, where = episode.bad
                    stream = streams[agent]
                    stream.t = bad.pop("t", stream.t)
                    with pytest.raises(InvalidRequest) as refused, np.errstate(over="ignore"):
                        stream.step(**bad)  # a value beyond float32 is an infinity on the wire
                    stats["bad step INVALID_ARGUMENT"] += 1
                    assert refused.value.field == where, (refused.value, where)
                    servers.grpc.wait_gone(session)
                    for other in streams:
                        if other is not stream:
                            with pytest.raises(SessionAborted):
                                other.step(**episode.steps[-1][other.agent])
                            stats["peer ABORTED"] += 1
            finally:
                for stream in streams:
                    stream.close()
            servers.grpc.wait_gone(session)

        check()
    print(f"\ngRPC PlanStream: {dict(stats)}")
    assert stats["step OK"] >= 12 * model.n_agents and stats["bad step INVALID_ARGUMENT"] >= 4, stats


# -- what the fuzzing found --


def _decentralized_body(model: Target, agent: int = 1, **planner: Any) -> dict[str, Any]:
    """A valid mid-episode ``POST /v1/plan/agent`` body: a full history and every neighbour's message."""
    rng = np.random.default_rng(0)
    assert model.message is not None
    tc, d = model.message
    h = model.context_len
    return {
        "model": model.name, "agent": agent,
        "state": {"observation": rng.normal(size=model.obs_dim).tolist(),
                  "history": {"observations": rng.normal(size=(h, model.obs_dim)).tolist(),
                              "actions": rng.uniform(-1, 1, size=(h, model.act_dim)).tolist(),
                              "rewards": rng.normal(size=h).tolist()}},
        "messages": [{"sender": j, "context": rng.normal(size=(tc, d)).tolist(), "valid": [True] * tc}
                     for j in model.neighbours[agent]],
        "planner": {"beam_width": 2, "n_expand": 1, "horizon": 1, "seed": 0, **planner},
    }


@pytest.mark.parametrize("mode", ["beam", "greedy"])
@pytest.mark.parametrize("value", [1e20, -3e38])
def test_a_message_value_far_beyond_a_models_is_refused_naming_it(servers: Servers, stub: pb_grpc.PlannerStub,
                                                                  mode: str, value: float) -> None:
    """A finite float32 message value from about 1e19 on overflowed the receiver's layer norm: the plan came out
    NaN, and the request failed with a 500 ``non_finite_plan`` blaming the model's weights (or, where the NaN
    reached the action, a 422 naming ``agents[0].history.actions``, a field the request does not have). It is the
    caller's input: a 422 / INVALID_ARGUMENT naming the message's context."""
    model = servers.model
    body = _decentralized_body(model, mode=mode)
    assert httpx.post(f"{servers.url}/v1/plan/agent", json=body, timeout=60).status_code == 200
    body["messages"][0]["context"][1][5] = value
    response = httpx.post(f"{servers.url}/v1/plan/agent", json=body, timeout=60)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == "messages[0].context"
    with pytest.raises(grpc.RpcError) as refused:
        stub.PlanAgent(agent_plan_message(body, model), timeout=60)
    failed: Any = refused.value
    assert failed.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert ("comat-field", "messages[0].context") in tuple(failed.trailing_metadata())


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda s: s.update(observation=s["observation"][:5]), "state.observation"),
    (lambda s: s["history"]["observations"][0].__setitem__(2, 1e39), "state.history.observations"),
    (lambda s: s["history"].update(rewards=s["history"]["rewards"][:1]), "state.history"),
    (lambda s: s.update(legal=[True, False]), "state.legal"),
])
def test_a_decentralized_request_s_bad_state_is_named_state(servers: Servers, stub: pb_grpc.PlannerStub,
                                                            mutate: Callable[[dict[str, Any]], Any],
                                                            field: str) -> None:
    """``POST /v1/plan/agent`` and ``PlanAgent`` carry one ``state``; its errors named ``agents[0]`` (REST, for
    whichever agent it was) or ``agents[<agent>]`` (gRPC), fields neither request has."""
    model = servers.model
    body = _decentralized_body(model)
    mutate(body["state"])
    response = httpx.post(f"{servers.url}/v1/plan/agent", json=body, timeout=60)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert names_field(error["field"], field) and error["message"].startswith(error["field"]), error
    with pytest.raises(grpc.RpcError) as refused, np.errstate(over="ignore"):
        stub.PlanAgent(agent_plan_message(body, model), timeout=60)
    failed: Any = refused.value
    meta = dict(failed.trailing_metadata())
    assert failed.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert names_field(meta["comat-field"], field) and failed.details().startswith(meta["comat-field"]), meta


def test_a_non_finite_decentralized_plan_is_withheld_not_refused(tmp_path: Path) -> None:
    """A decentralized plan whose action came out NaN (bad weights) failed inside the batch, computing the
    messages it would send from a window holding that action: an InvalidRequest (422) naming
    ``agents[0].history.actions``. It is the model's fault, withheld as every non-finite answer is."""
    registry = open_registry(tmp_path / "home")
    version = publish_bundled(registry)
    assert version is not None
    model = Target.of(registry, version.ref, ServiceConfig())
    body = _decentralized_body(model, agent=0)
    state = AgentState(np.asarray(body["state"]["observation"]),
                       *(np.asarray(body["state"]["history"][k]) for k in ("observations", "actions", "rewards")))
    messages = [Message(m["sender"], 0, np.asarray(m["context"], np.float32), np.asarray(m["valid"]))
                for m in body["messages"]]
    with torch.no_grad():
        registry.load(version.ref).model.head_w.fill_(math.nan)  # the weights the service's worker will plan with
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as service:
        for mode in ("beam", "greedy"):
            future = service.submit_agent(version.ref, 0, state, messages, {**body["planner"], "mode": mode})
            with pytest.raises(NonFinitePlan, match=f"{version.ref}: the model answered a non-finite"):
                future.result(60)
