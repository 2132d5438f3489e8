"""The named tasks: ``make_env(name, seed=...)`` and what is known about each before building it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from comat_core.envs.base import MultiAgentEnv
from comat_core.errors import ComatError


@dataclass(frozen=True)
class TaskInfo:
    """A named task: how to build it and its dataset quality levels."""

    name: str
    family: str
    """'mamujoco' or 'smax'."""
    qualities: tuple[str, ...]
    build: Callable[[], MultiAgentEnv]


def _mamujoco(name: str, scenario: str, conf: str) -> Callable[[], MultiAgentEnv]:
    def build() -> MultiAgentEnv:
        from comat_core.envs.mamujoco import MaMuJoCoEnv

        return MaMuJoCoEnv(name, scenario, conf, agent_obsk=1)

    return build


def _smax(name: str) -> Callable[[], MultiAgentEnv]:
    def build() -> MultiAgentEnv:
        from comat_core.envs.smax import SMAXEnv

        return SMAXEnv(name)

    return build


MUJOCO_QUALITIES = ("expert", "medium", "medium-replay", "medium-expert")
SMAX_QUALITIES = ("good", "medium", "poor")
TASKS: dict[str, TaskInfo] = {
    "2-halfcheetah": TaskInfo(
        "2-halfcheetah", "mamujoco", MUJOCO_QUALITIES, _mamujoco("2-halfcheetah", "HalfCheetah", "2x3")
    ),
    "4-ant": TaskInfo("4-ant", "mamujoco", MUJOCO_QUALITIES, _mamujoco("4-ant", "Ant", "4x2")),
    "5m_vs_6m": TaskInfo("5m_vs_6m", "smax", SMAX_QUALITIES, _smax("5m_vs_6m")),
    "3s5z_vs_3s6z": TaskInfo("3s5z_vs_3s6z", "smax", SMAX_QUALITIES, _smax("3s5z_vs_3s6z")),
    # SMAX maps without a shipped team: their levels are SMAX's scripted heuristic with random legal actions
    "3m": TaskInfo("3m", "smax", SMAX_QUALITIES, _smax("3m")),
    "8m": TaskInfo("8m", "smax", SMAX_QUALITIES, _smax("8m")),
    "2s3z": TaskInfo("2s3z", "smax", SMAX_QUALITIES, _smax("2s3z")),
}


def task_info(name: str) -> TaskInfo:
    """The registry entry of ``name``; raises ComatError listing the known names otherwise."""
    if name not in TASKS:
        raise ComatError(f"unknown environment {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]


def make_env(name: str, seed: int | None = None) -> MultiAgentEnv:
    """Build the task ``name`` (one of :data:`TASKS`); with ``seed`` it is reset once with that seed."""
    env = task_info(name).build()
    if seed is not None:
        env.reset(seed=seed)
    return env
