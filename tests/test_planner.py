"""The planner: cached search equals the naive reference, greedy/BC mode, masks, context routing, errors."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import agent_states, plan_results, planner_model
from hypothesis import given
from hypothesis import strategies as st

from comat_core.episode import AgentState
from comat_core.errors import InvalidRequest
from comat_core.planning.planner import Planner, PlannerConfig


def make_planner(n_agents: int = 2, discrete: bool = False, context: str = "attention", seed: int = 0) -> Planner:
    return Planner(planner_model(n_agents, discrete, context, seed))


def make_agents(planner: Planner, h: int, seed: int = 0, legal: np.ndarray | None = None) -> list[AgentState]:
    return agent_states(planner.model.config, h, seed, legal)


@pytest.mark.parametrize("n_agents", [2, 4])
@pytest.mark.parametrize("discrete", [False, True])
@pytest.mark.parametrize(("beam_width", "horizon"), [(1, 0), (4, 1), (6, 2)])
def test_cached_search_equals_naive(n_agents: int, discrete: bool, beam_width: int, horizon: int) -> None:
    planner = make_planner(n_agents, discrete)
    requests = [make_agents(planner, 3, seed=1), make_agents(planner, 1, seed=2)]
    results = {}
    for mode in ("beam", "naive"):
        for decoding in ("bin", "expectation"):
            cfg = PlannerConfig(precision="fp32", beam_width=beam_width, horizon=horizon, seed=7, mode=mode,  # type: ignore[arg-type]
                                decoding=decoding)  # type: ignore[arg-type]
            results[mode, decoding] = plan_results(planner.plan(requests, cfg))
    # The chosen tokens are the same bit for bit; the expected values they decode to, up to float rounding.
    np.testing.assert_array_equal(results["beam", "bin"][0], results["naive", "bin"][0])
    np.testing.assert_allclose(results["beam", "bin"][1], results["naive", "bin"][1], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(results["beam", "expectation"][0], results["naive", "expectation"][0], atol=1e-5)


@pytest.mark.parametrize("discrete", [False, True])
def test_beam_of_one_with_top1_is_greedy(discrete: bool) -> None:
    planner = make_planner(3, discrete)
    requests = [make_agents(planner, 2, seed=3)]
    greedy = plan_results(planner.plan(requests, PlannerConfig(mode="greedy", decoding="bin")))[0]
    narrow = PlannerConfig(beam_width=1, n_expand=1, cdf_act=0.999999, horizon=2, seed=0, decoding="bin")
    np.testing.assert_array_equal(plan_results(planner.plan(requests, narrow))[0], greedy)


@given(
    st.lists(st.lists(st.booleans(), min_size=5, max_size=5).filter(any), min_size=2, max_size=2), st.integers(0, 1000)
)
def test_legal_masks_are_respected(masks: list[list[bool]], seed: int) -> None:
    planner = PLANNER_DISCRETE
    legal = np.array(masks)
    for mode in ("beam", "greedy"):
        cfg = PlannerConfig(beam_width=4, horizon=1, seed=seed, mode=mode)  # type: ignore[arg-type]
        plan = planner.plan([make_agents(planner, 2, seed=seed, legal=legal)], cfg)[0]
        for i, agent in enumerate(plan.agents):
            assert legal[i, int(agent.action)], (masks, agent.action)


PLANNER_DISCRETE = make_planner(2, discrete=True)


def test_context_from_neighbours_only() -> None:
    planner = make_planner(4)  # cyclic: agent 0's neighbours are 1 and 3, agent 2 is not one
    cfg = PlannerConfig(beam_width=4, horizon=1, seed=3)
    base = make_agents(planner, 3, seed=4)
    ref = planner.plan([base], cfg)[0].agents[0].predicted_return

    def changed(j: int) -> float:
        agents = make_agents(planner, 3, seed=4)
        agents[j].history_observations = agents[j].history_observations + 2.0
        return planner.plan([agents], cfg)[0].agents[0].predicted_return

    assert changed(1) != pytest.approx(ref, abs=1e-7)
    assert changed(3) != pytest.approx(ref, abs=1e-7)
    assert changed(2) == pytest.approx(ref, abs=1e-6)


def test_mat_ignores_other_agents() -> None:
    planner = make_planner(4, context="none")
    cfg = PlannerConfig(beam_width=4, horizon=1, seed=3)
    ref = planner.plan([make_agents(planner, 3, seed=4)], cfg)[0].agents[0].predicted_return
    agents = make_agents(planner, 3, seed=4)
    agents[1].history_observations = agents[1].history_observations + 2.0
    assert planner.plan([agents], cfg)[0].agents[0].predicted_return == pytest.approx(ref, abs=1e-6)


def test_seed_reproduces_and_no_seed_varies() -> None:
    planner = make_planner(2)
    requests = [make_agents(planner, 2, seed=5)]
    a = plan_results(planner.plan(requests, PlannerConfig(beam_width=4, horizon=1, seed=11)))
    b = plan_results(planner.plan(requests, PlannerConfig(beam_width=4, horizon=1, seed=11)))
    np.testing.assert_array_equal(a[0], b[0])
    unseeded = {
        plan_results(planner.plan(requests, PlannerConfig(beam_width=4, horizon=1)))[0].tobytes()
        for _ in range(8)
    }
    assert len(unseeded) > 1


@pytest.mark.parametrize("discrete", [False, True])
def test_an_agent_planned_alone_gets_its_joint_plan(discrete: bool) -> None:
    planner = make_planner(4, discrete)
    agents = make_agents(planner, 3, seed=6)
    cfg = PlannerConfig(beam_width=4, horizon=1, seed=21)
    joint = planner.plan([agents], cfg)[0].agents
    for i in range(4):
        others = [
            a if j == i else AgentState(np.zeros(3), a.history_observations, a.history_actions, a.history_rewards)
            for j, a in enumerate(agents)
        ]  # the others' current observations are not needed
        alone = planner.plan([others], cfg, only=[[i]])[0].agents
        assert [p.agent for p in alone] == [i]
        np.testing.assert_allclose(np.atleast_1d(alone[0].action), np.atleast_1d(joint[i].action))
        assert alone[0].predicted_return == pytest.approx(joint[i].predicted_return, abs=1e-5)


def test_a_seeded_plan_does_not_depend_on_its_batch() -> None:
    planner = make_planner(2)
    mine, other = make_agents(planner, 2, seed=8), make_agents(planner, 3, seed=9)
    cfg = PlannerConfig(beam_width=4, horizon=2)
    alone = plan_results(planner.plan([mine], cfg, seeds=[5]))
    batched = planner.plan([other, mine, other], cfg, seeds=[None, 5, 1], only=[None, None, [1]])
    assert [len(p.agents) for p in batched] == [2, 2, 1]
    together = plan_results(batched[1:2])
    np.testing.assert_allclose(alone[0], together[0])
    np.testing.assert_allclose(alone[1], together[1], atol=1e-5)


def test_search_workers_give_the_same_plans() -> None:
    planner = make_planner(4)
    parallel = Planner(planner.loaded, workers=3)
    requests = [make_agents(planner, 2, seed=10), make_agents(planner, 3, seed=11)]
    cfg = PlannerConfig(beam_width=4, horizon=2, seed=4, return_trajectory=True)
    one, three = planner.plan(requests, cfg), parallel.plan(requests, cfg)
    np.testing.assert_allclose(plan_results(one)[0], plan_results(three)[0])
    np.testing.assert_allclose(plan_results(one)[1], plan_results(three)[1], atol=1e-5)
    traj_one, traj_three = one[1].agents[3].trajectory, three[1].agents[3].trajectory
    assert traj_one is not None and traj_three is not None
    for key, values in traj_one.items():
        np.testing.assert_allclose(values, traj_three[key], atol=1e-5)
    with pytest.raises(ValueError, match="workers"):
        Planner(planner.loaded, workers=0)


@pytest.mark.parametrize("native", [False, None], ids=["torch-stepper", "default-stepper"])
def test_the_bundled_model_plans_an_agent_alike_alone_in_a_thread_or_jointly(native: bool | None) -> None:
    """Exactly, with the shipped model (it has the context aggregator): the gRPC streams plan each agent alone,
    ``Planner(workers=2)`` searches each in a thread of its own, the joint plan searches them together."""
    from comat_core.artifact import load_artifact
    from comat_core.bundled import bundled_model_dir

    with bundled_model_dir() as path:
        assert path is not None
        loaded = load_artifact(path)
    cfg = loaded.model.config
    teams = [agent_states(cfg, cfg.context_len, seed=s) for s in (4, 5)]
    plan_cfg = PlannerConfig(beam_width=16, horizon=2, seed=11)
    one = Planner(loaded, native=native)
    joint = plan_results(one.plan(teams, plan_cfg))
    threaded = plan_results(Planner(loaded, native=native, workers=2).plan(teams, plan_cfg))
    alone = plan_results([p for team in teams for i in range(cfg.n_agents)
                          for p in one.plan([team], plan_cfg, only=[[i]])])
    for other in (threaded, alone):
        np.testing.assert_array_equal(other[0], joint[0])
        np.testing.assert_array_equal(other[1], joint[1])


def test_plan_agents_out_of_range_is_refused() -> None:
    planner = make_planner(2)
    with pytest.raises(InvalidRequest) as err:
        planner.plan([make_agents(planner, 1)], PlannerConfig(beam_width=2, horizon=1, seed=0), only=[[2]])
    assert err.value.field == "plan_agents"


def test_episode_start_without_history_and_trajectory() -> None:
    planner = make_planner(2)
    agents = [AgentState.start(np.zeros(3), act_dim=2) for _ in range(2)]
    plan = planner.plan([agents], PlannerConfig(beam_width=4, horizon=2, seed=0, return_trajectory=True))[0]
    traj = plan.agents[0].trajectory
    assert traj is not None and len(traj["actions"]) == 3 and len(traj["observations"]) == 3
    assert np.isfinite(plan.agents[0].predicted_return)


def test_bf16_plans_are_finite() -> None:
    planner = make_planner(2)
    plan = planner.plan([make_agents(planner, 3)], PlannerConfig(beam_width=4, horizon=1, seed=0, precision="bf16"))
    assert all(np.isfinite(a.predicted_return) for a in plan[0].agents)


def test_auto_precision_plans_as_the_precision_the_machine_picks(monkeypatch: pytest.MonkeyPatch) -> None:
    """'auto' is bf16 only with bf16 hardware: the same plans as asking for that precision (fp32 is the default)."""
    from comat_core import hardware

    planner = make_planner(2)
    requests = [make_agents(planner, 3)]
    assert PlannerConfig().precision == "fp32"
    for flags, want in ((frozenset({"avx512f"}), "fp32"), (frozenset({"avx512f", "amx_bf16"}), "bf16")):
        monkeypatch.setattr(hardware, "cpu_info", lambda flags=flags: ("test cpu", flags))
        assert planner.resolve_precision("auto") == want
        auto = plan_results(planner.plan(requests, PlannerConfig(beam_width=4, horizon=1, seed=5, precision="auto")))
        pinned = plan_results(planner.plan(requests, PlannerConfig(beam_width=4, horizon=1, seed=5, precision=want)))
        assert all(np.array_equal(a, b) for a, b in zip(auto, pinned, strict=True))


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda a: setattr(a[0], "observation", np.zeros(4)), "agents[0].observation"),
        (lambda a: a[1].observation.__setitem__(0, np.nan), "agents[1].observation"),
        # float32 arrays of the right shape, as in-process callers pass them (the quick path)
        (lambda a: setattr(a[1], "observation", np.asarray(a[1].observation, np.float32) * np.float32(np.inf)),
         "agents[1].observation"),
        (lambda a: setattr(a[0], "history_rewards", np.full(2, np.inf, np.float32)), "agents[0].history.rewards"),
        (lambda a: setattr(a[0], "history_observations", np.zeros((4, 3))), "agents[0].history"),
        (lambda a: setattr(a[0], "history_rewards", np.zeros(1)), "agents[0].history.rewards"),
        (lambda a: a.pop(), "agents"),
    ],
)
def test_bad_inputs_name_the_field(mutate, field: str) -> None:  # type: ignore[no-untyped-def]
    planner = make_planner(2)
    agents = make_agents(planner, 2)
    mutate(agents)
    with pytest.raises(InvalidRequest) as err:
        planner.plan([agents], PlannerConfig(beam_width=2, horizon=1, seed=0))
    assert err.value.field == field


def test_fully_masked_agent_and_long_horizon_are_errors() -> None:
    planner = PLANNER_DISCRETE
    legal = np.ones((2, 5), bool)
    legal[1] = False
    with pytest.raises(InvalidRequest, match="masked") as err:
        planner.plan([make_agents(planner, 1, legal=legal)], PlannerConfig(horizon=1, seed=0))
    assert err.value.field == "agents[1].legal"
    with pytest.raises(InvalidRequest) as err:
        planner.plan([make_agents(planner, 1)], PlannerConfig(horizon=5, seed=0))
    assert err.value.field == "planner.horizon"


def test_a_stop_check_ends_the_search_between_tokens() -> None:
    from comat_core.planning.planner import SearchStopped

    planner = make_planner(2)
    asked = []

    def stop() -> bool:
        asked.append(1)
        return len(asked) > 3  # three tokens, then stop

    with pytest.raises(SearchStopped):
        planner.plan([make_agents(planner, 3)], PlannerConfig(beam_width=4, horizon=1, seed=0), stop=stop)
    assert len(asked) == 4
    assert planner.plan([make_agents(planner, 3)], PlannerConfig(beam_width=4, horizon=1, seed=0),
                        stop=lambda: False)[0].agents


ROWS_BY_PLACE = """
import os
import comat_core  # noqa: F401  (before any product, as a program that plans does)
import torch
torch.manual_seed(0)
w, x = torch.randn(16, 11), torch.randn(16, 16)
ref = x @ w
moved = sum(int((torch.roll(torch.roll(x, s, 0) @ w, -s, 0) != ref).any(dim=1).sum()) for s in range(1, 16))
print(os.environ.get("MKL_CBWR"), moved)
"""


@pytest.mark.parametrize("preset", [None, "COMPATIBLE"])
def test_importing_the_library_asks_mkl_for_rows_that_round_alike_wherever_they_sit(preset: str | None) -> None:
    """A plan must not depend on what shares its batch: importing comat_core asks MKL for its strict mode (a row
    of a product rounds the same at any place in the matrix), unless the environment already chose a mode."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"} | ({"MKL_CBWR": preset} if preset else {})
    out = subprocess.run([sys.executable, "-c", ROWS_BY_PLACE], env=env, capture_output=True, text=True, check=True)
    mode, moved = out.stdout.split()
    assert mode == (preset or "AUTO,STRICT")
    assert int(moved) == 0  # rows of a (16 x 16) @ (16 x 11) product, rolled through every place in the batch
