"""Environments behind one multi-agent interface, their behaviour policies and normalized scores.

``make_env(name)`` builds ``2-halfcheetah`` and ``4-ant`` (multi-agent MuJoCo) or ``5m_vs_6m`` and
``3s5z_vs_3s6z`` (JaxMARL's SMAX, the SMAC-style stand-in; installed by the set-up).
"""

from comat_core.envs.base import MultiAgentEnv, Step
from comat_core.envs.policies import MLPPolicy, load_shipped_policy, shipped_policies
from comat_core.envs.registry import TASKS, TaskInfo, make_env, task_info
from comat_core.envs.scores import normalized_score

__all__ = [
    "TASKS",
    "MLPPolicy",
    "MultiAgentEnv",
    "Step",
    "TaskInfo",
    "load_shipped_policy",
    "make_env",
    "normalized_score",
    "shipped_policies",
    "task_info",
]
