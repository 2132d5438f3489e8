"""Request and response bodies of the REST API (pydantic v2); shapes are checked against the model's env spec.

Types and finiteness are checked here (a bad one is a 422 naming its path, e.g. ``agents[0].observation[2]``);
shapes depend on the model and are checked by the planning service (``agents[0].observation``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, FiniteFloat, Strict, create_model

from comat_core.planning.settings import SETTINGS, Setting
from comat_wire.models import MAX_VERSION, NAME_PATTERN, REF_PATTERN

MAX_VALUES = 4096
"""Longest observation, history or legal mask a request may carry (the server checks shapes against the
model's)."""
ActionIndex = Annotated[int, Field(ge=0, le=2**31 - 1)]
AgentIndex = Annotated[int, Field(ge=0, le=1023)]
Name = Annotated[str, Field(pattern=rf"^{NAME_PATTERN}$", max_length=128)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class HistoryIn(_Strict):
    """An agent's own last h <= T_p steps, oldest first (empty at an episode's start)."""

    observations: list[Annotated[list[FiniteFloat], Field(max_length=MAX_VALUES)]] = Field(
        default_factory=list, max_length=MAX_VALUES, description="(h, obs_dim)")
    actions: list[Annotated[list[FiniteFloat], Field(max_length=MAX_VALUES)]] | list[ActionIndex] = Field(
        default_factory=list, max_length=MAX_VALUES,
        description="(h, act_dim) continuous, or (h,) action indices for discrete actions",
    )
    rewards: list[FiniteFloat] = Field(default_factory=list, max_length=MAX_VALUES,
                                       description="(h,) team reward after each step")


class AgentIn(_Strict):
    """One agent's view at plan time."""

    observation: list[FiniteFloat] = Field(max_length=MAX_VALUES, description="(obs_dim,) current observation")
    history: HistoryIn = Field(default_factory=HistoryIn)
    legal: list[bool] | None = Field(default=None, max_length=MAX_VALUES,
                                     description="(n_actions,) legal actions (discrete only)")


class _PlannerOverrides(_Strict):
    """Planner overrides; anything left out takes the planner's default (the model's own horizon and discount)."""

    def overrides(self) -> dict[str, Any]:
        """The fields the request set (null ones left out)."""
        return self.model_dump(exclude_none=True)


def _planner_field(s: Setting) -> tuple[Any, Any]:
    """A planner setting as a strictly typed, optional pydantic field with its bounds and help."""
    kind: Any = Literal[s.choices] if s.choices else Annotated[s.type, Strict()]
    if s.type is float:
        kind = Annotated[float, Strict(), AllowInfNan(False)]
    bounds: dict[str, Any] = {}
    if s.low is not None:
        bounds["gt" if s.low_open else "ge"] = s.low
    if s.high is not None:
        bounds["lt" if s.high_open else "le"] = s.high
    return kind | None, Field(default=None, description=f"{s.help}; {s.describe()}", **bounds)


if TYPE_CHECKING:
    PlannerIn = _PlannerOverrides
else:  # one field per row of the planner's settings table
    PlannerIn = create_model("PlannerIn", __base__=_PlannerOverrides, __doc__=_PlannerOverrides.__doc__,
                             **{s.name: _planner_field(s) for s in SETTINGS})


class PlanRequest(_Strict):
    """``POST /v1/plan``: plan the next action of every agent (or of ``plan_agents``) of one joint step."""

    model: str | None = Field(
        default=None, pattern=rf"^{REF_PATTERN}$", max_length=300,
        description="'name', 'name:version' or 'name@alias' (default: the server's default model)",
    )
    agents: list[AgentIn] = Field(min_length=1, max_length=1024,
                                  description="every agent of the model, in agent order (the server's --max-agents "
                                  "may be lower)")
    plan_agents: list[AgentIndex] | None = Field(
        default=None, min_length=1, max_length=1024,
        description="agents to plan (default all); the others give their history as context only",
    )
    planner: PlannerIn = Field(default_factory=PlannerIn)
    deadline_ms: FiniteFloat | None = Field(default=None, ge=0, le=600_000,
                                            description="budget from arrival, milliseconds (at most 10 minutes)")


class MessageIn(_Strict):
    """A context message this agent received from a neighbour for this step (that neighbour's last answer)."""

    sender: AgentIndex = Field(description="the neighbour that sent it")
    context: list[Annotated[list[FiniteFloat], Field(max_length=MAX_VALUES)]] = Field(
        max_length=MAX_VALUES, description="[Tc][D] floats, as the model's message_shape says")
    valid: list[bool] = Field(max_length=MAX_VALUES, description="[Tc]: entries from real history steps")


class AgentPlanRequest(_Strict):
    """``POST /v1/plan/agent``: plan one agent from its own window and the messages its neighbours sent it.

    Stateless: everything the plan needs is in the request, so any replica can answer any step. The answer's
    ``messages`` go to the neighbours, who send them with their requests of the next step. At an episode's
    start (no history yet) there are no messages: send none.
    """

    model: str | None = Field(
        default=None, pattern=rf"^{REF_PATTERN}$", max_length=300,
        description="'name', 'name:version' or 'name@alias' (pin a version across an episode's steps)",
    )
    agent: AgentIndex = Field(description="which agent of the model this is")
    state: AgentIn = Field(description="its current observation, its own last h <= T_p steps, its legal mask")
    messages: list[MessageIn] = Field(default_factory=list, max_length=1024,
                                      description="the messages its neighbours sent it for this step")
    planner: PlannerIn = Field(default_factory=PlannerIn)
    deadline_ms: FiniteFloat | None = Field(default=None, ge=0, le=600_000,
                                            description="budget from arrival, milliseconds (at most 10 minutes)")


class MessageOut(BaseModel):
    receiver: int = Field(description="the neighbour to send it to")
    context: list[list[float]]
    valid: list[bool]


class ModelRefOut(BaseModel):
    name: str
    version: int


class AgentPlanOut(BaseModel):
    agent: int
    action: list[float] | int = Field(description="(act_dim,) continuous action, or a discrete action index")
    predicted_return: float
    trajectory: dict[str, list[list[float]] | list[float]] | None = None


class TimingsOut(BaseModel):
    queue_ms: float
    plan_ms: float
    total_ms: float
    batch_size: int


class PlanResponse(BaseModel):
    model: ModelRefOut
    agents: list[AgentPlanOut]
    timings: TimingsOut


class AgentPlanResponse(BaseModel):
    model: ModelRefOut
    agent: AgentPlanOut
    messages: list[MessageOut] = Field(description="what this agent sends each neighbour for the next step")
    timings: TimingsOut


class ModelSummaryOut(BaseModel):
    name: str
    n_versions: int
    latest_version: int | None
    aliases: dict[str, int]
    updated_at: float


class ModelListOut(BaseModel):
    models: list[ModelSummaryOut]


class ModelVersionOut(BaseModel):
    name: str
    version: int
    weights_sha256: str
    manifest_sha256: str
    weights_size: int
    created_at: float
    aliases: list[str]
    tags: dict[str, str]
    metrics: dict[str, float]


class ModelDetailOut(BaseModel):
    name: str
    aliases: dict[str, int]
    versions: list[ModelVersionOut]


class ModelVersionDetailOut(ModelVersionOut):
    env_spec: dict[str, Any] = Field(description="the environment the model plans for (agents, dims, actions)")
    config: dict[str, Any] = Field(description="the model's ModelConfig (context_len is T_p, horizon T_h)")
    message_shape: list[int] | None = Field(
        default=None, description="[Tc, D] of one context message of POST /v1/plan/agent (null: the model "
        "exchanges none, MAT)")


class AliasIn(_Strict):
    """``PUT /v1/models/{name}/aliases/{alias}``, a write: strictly typed, so ``"1"``, ``1.0`` or ``true`` is a 422
    naming ``version``, never coerced to a version."""

    version: Annotated[int, Strict()] = Field(ge=1, le=MAX_VERSION, description="the version the alias should point to")


class ErrorDetail(BaseModel):
    code: str
    message: str
    field: str | None = None


class ErrorOut(BaseModel):
    error: ErrorDetail


class HealthOut(BaseModel):
    status: str
    detail: str | None = None
    registry: dict[str, str] | None = Field(
        None, description="/readyz: each registry store (index, blobs), 'reachable' or 'unreachable: <why>'")
