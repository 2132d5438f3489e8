"""Request and response bodies of the REST API (pydantic v2); shapes are checked against the model's env spec.

Types and finiteness are checked here (a bad one is a 422 naming its path, e.g. ``agents[0].observation[2]``);
shapes depend on the model and are checked by the planning service (``agents[0].observation``).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, NonNegativeFloat


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class HistoryIn(_Strict):
    """An agent's own last h <= T_p steps, oldest first (empty at an episode's start)."""

    observations: list[list[FiniteFloat]] = Field(default_factory=list, description="(h, obs_dim)")
    actions: list[list[FiniteFloat]] | list[int] = Field(
        default_factory=list, description="(h, act_dim) continuous, or (h,) action indices for discrete actions"
    )
    rewards: list[FiniteFloat] = Field(default_factory=list, description="(h,) team reward after each step")


class AgentIn(_Strict):
    """One agent's view at plan time."""

    observation: list[FiniteFloat] = Field(description="(obs_dim,) current observation")
    history: HistoryIn = Field(default_factory=HistoryIn)
    legal: list[bool] | None = Field(default=None, description="(n_actions,) legal actions (discrete only)")


class PlannerIn(_Strict):
    """Planner overrides; anything left out takes the server's default (the horizon is capped at the model's)."""

    beam_width: int | None = None
    horizon: int | None = None
    n_expand: int | None = None
    cdf_act: FiniteFloat | None = None
    discount: FiniteFloat | None = None
    mode: Literal["beam", "greedy", "naive"] | None = None
    precision: Literal["auto", "fp32", "bf16"] | None = None
    decoding: Literal["expectation", "bin"] | None = Field(
        default=None, description="continuous actions as the expectation over their bins (default) or a bin centre"
    )
    seed: int | None = Field(default=None, description="fixed seed: reproducible plans; null: plans vary")
    return_trajectory: bool | None = None

    def overrides(self) -> dict[str, Any]:
        """The fields the request set (null ones left out)."""
        return self.model_dump(exclude_none=True)


class PlanRequest(_Strict):
    """``POST /v1/plan``: plan the next action of every agent (or of ``plan_agents``) of one joint step."""

    model: str | None = Field(
        default=None, description="'name', 'name:version' or 'name@alias' (default: the server's default model)"
    )
    agents: list[AgentIn] = Field(description="every agent of the model, in agent order")
    plan_agents: list[int] | None = Field(
        default=None, description="agents to plan (default all); the others give their history as context only"
    )
    planner: PlannerIn = Field(default_factory=PlannerIn)
    deadline_ms: NonNegativeFloat | None = Field(default=None, description="budget from arrival, milliseconds")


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


class AliasIn(_Strict):
    version: int = Field(ge=1, description="the version the alias should point to")


class ErrorDetail(BaseModel):
    code: str
    message: str
    field: str | None = None


class ErrorOut(BaseModel):
    error: ErrorDetail


class HealthOut(BaseModel):
    status: str
    detail: str | None = None
