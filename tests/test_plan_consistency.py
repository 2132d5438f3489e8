"""One window gives the same next-token logits through the training forward and through the planner's path
(request encoding, prefix, outgoing and received context, then the cached steppers token by token), at every
history length from the episode start (t = 0, no history) to a full T_p."""

from __future__ import annotations

import pytest
import torch
from helpers import agent_states, planner_model

from comat_core.artifact import LoadedModel
from comat_core.planning import kernels
from comat_core.planning.planner import Planner
from comat_core.planning.request import encode_rows
from comat_core.planning.steppers import CachedStepper, KernelStepper, supports

CONTEXT_LEN = 3


def planner_logits(planner: Planner, loaded: LoadedModel, h: int, stepper: type, future: torch.Tensor):
    """Logits (A, n, V) the planner's stepper gives after the prefix and after each of ``future``'s tokens."""
    model, cfg = planner.model, planner.model.config
    rows = encode_rows(loaded, [agent_states(cfg, h, seed=h)], cfg.horizon)
    emb, cache = model.prefix(rows.prefix, rows.agent, rows.step_valid, capacity=rows.prefix.shape[1])
    ctx = planner._contexts(model, emb, rows.step_valid, 1)
    t0 = rows.prefix.shape[1]
    kwargs = {"workspace": planner._workspace()} if stepper is KernelStepper else {}
    step = stepper(model, rows.prefix, rows.agent, rows.step_valid, (emb, cache), ctx, 1, future.shape[1], 1,
                   **kwargs)
    out = [step.first_logits(1)]
    groups = torch.arange(cfg.n_agents)
    pos, c, o = t0, cfg.transition_dim, cfg.obs_dim
    for k in range(future.shape[1] - 1):
        in_step = (pos - t0 + o) % c  # column of the token being appended
        out.append(step.step(future[:, k], pos, ctx))
        pos += 1
        if in_step == c - 1:  # the step's reward-to-go placeholder is in: the search reorders, then observes
            step.select(groups)
        elif in_step == o - 1:  # the next step's observation is complete: its actions are expanded again
            step.expand()
    return rows, torch.stack(out, dim=1)


@pytest.mark.parametrize("context", ["attention", "mlp", "none"])
@pytest.mark.parametrize("h", list(range(CONTEXT_LEN + 1)))
@pytest.mark.parametrize("native", [False, True])
def test_training_forward_equals_planner_path(context: str, h: int, native: bool) -> None:
    if native and kernels.load() is None:
        pytest.fail(f"the native stepper does not load on this machine: {kernels.status()}")
    loaded = planner_model(2, False, context, seed=1, perturb=True, n_embd=32, context_len=CONTEXT_LEN)
    planner = Planner(loaded, native=native)
    cfg = planner.model.config
    if native:
        assert supports(planner.model)
    g = torch.Generator().manual_seed(h)
    t0 = CONTEXT_LEN * cfg.transition_dim + cfg.obs_dim
    future = torch.randint(0, cfg.n_bins, (cfg.n_agents, cfg.block_size - t0), generator=g)
    rows, got = planner_logits(planner, loaded, h, CachedStepper if not native else KernelStepper, future)

    # The same window as training sees it: missing history steps hold token 0 and are invalid.
    window = torch.cat([rows.prefix, future], dim=1)  # (A, L)
    valid = rows.step_valid  # (A, S): the first T_p - h steps are missing
    invalid_tokens = ~planner.model.token_valid(valid, cfg.block_size)
    window = window.masked_fill(invalid_tokens, 0)
    with torch.no_grad():
        logits, _ = planner.model(window[None], valid[None])
    want = logits[0, :, t0 - 1 : cfg.block_size - 1]  # the logits that predict positions t0 .. L-1
    finite = torch.isfinite(want)
    assert torch.equal(finite, torch.isfinite(got))
    torch.testing.assert_close(got[finite], want[finite], rtol=1e-4, atol=1e-5)
