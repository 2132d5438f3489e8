"""BC-MLP as a planner: :class:`BCPolicy` answers the planner's ``plan`` call, so the same episode loop and
``comat-eval`` evaluate COMAT and its sanity baseline alike."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from comat_core.bc_artifact import META, load_bc_mlp
from comat_core.config import EnvSpec
from comat_core.episode import AgentState
from comat_core.model.bc_mlp import BCMLP
from comat_core.planning.planner import AgentPlan, JointPlan
from comat_core.planning.settings import PlannerConfig


def is_bc_mlp(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` holds a BC-MLP artifact (rather than a COMAT one)."""
    from pathlib import Path

    return (Path(path) / META).exists()


class BCPolicy:
    """A trained BC-MLP that answers :meth:`comat_core.planning.planner.Planner.plan`'s call (the planner settings are
    ignored: it has no search). It reads each agent's current observation only."""

    history_len = 0

    def __init__(self, model: BCMLP, spec: EnvSpec, meta: dict[str, Any]) -> None:
        self.model = model.eval().requires_grad_(False)
        self.spec = spec
        self.meta = meta

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> BCPolicy:
        return cls(*load_bc_mlp(path))

    @torch.inference_mode()
    def plan(self, requests: list[list[AgentState]], config: PlannerConfig | None = None, *,
             seeds: Sequence[int | None] | None = None, only: Sequence[Sequence[int] | None] | None = None,
             ) -> list[JointPlan]:
        del config, seeds  # no search, nothing random
        obs = torch.as_tensor(np.array([[a.observation for a in agents] for agents in requests]), dtype=torch.float32)
        out = self.model(obs)  # (R, A, out)
        t0 = time.perf_counter()
        plans = []
        for r, agents in enumerate(requests):
            chosen = range(len(agents)) if only is None or only[r] is None else sorted(set(only[r] or ()))
            answers = []
            for i in chosen:
                if self.spec.discrete:
                    logits = out[r, i]
                    if agents[i].legal is not None:
                        logits = logits.masked_fill(~torch.as_tensor(np.asarray(agents[i].legal, bool)), -math.inf)
                    action: Any = int(logits.argmax())
                else:
                    action = out[r, i].clamp(self.spec.action_low, self.spec.action_high).numpy().astype(np.float32)
                answers.append(AgentPlan(i, action, 0.0))
            plans.append(JointPlan(answers, {"total_s": time.perf_counter() - t0}))
        return plans
