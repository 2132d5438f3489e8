"""comat-eval in-process: a tiny model trained on real 2-halfcheetah data plays short real MuJoCo episodes."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from comat_core.config import ModelConfig, TrainConfig
from comat_core.errors import ComatError, InvalidRequest, ModelNotFound
from comat_core.planning.planner import Planner, PlannerConfig
from comat_core.registry import open_registry
from comat_eval.evaluate import evaluate, latency_summary, main, summary_line
from comat_eval.transports import LocalTransport, default_workers, open_transport
from comat_wire.agents import AgentHistory, step_seed
from comat_wire.models import resolve_remote

pytestmark = pytest.mark.mujoco

RESULT_FIELDS = {
    "env", "model", "transport", "planner", "planner_resolved", "planner_seed", "max_steps", "episode_limit",
    "episodes", "n_episodes", "return_mean", "return_std", "normalized_mean", "normalized_std", "normalization",
    "win_rate", "smac_return_mean", "smac_return_std", "latency_ms", "wall_s", "lockstep",
}
EPISODE_FIELDS = {"seed", "session_seed", "return", "length", "capped", "normalized_score", "win", "smac_return"}


def train_tiny_halfcheetah(out: Path) -> Path:
    """A 1-layer, 16-wide COMAT trained 3 steps on 2 real medium episodes (seconds); returns its artifact dir."""
    from comat_core.data.build import build_dataset
    from comat_core.training.train import train

    dataset = build_dataset("2-halfcheetah", "medium", episodes=2, seed=0)
    model_cfg = ModelConfig.for_env(dataset.env_spec(), n_embd=16, n_layer=1, n_head=2, n_bins=11,
                                    context_len=2, horizon=1, dropout=0.0)
    train_cfg = TrainConfig(batch_size=8, max_steps=3, eval_every=3, checkpoint_every=3, eval_batches=1)
    return train(dataset, model_cfg, train_cfg, out, progress=False, resume=False).artifact_dir


@pytest.fixture(scope="module")
def artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train_tiny_halfcheetah(tmp_path_factory.mktemp("tiny-halfcheetah"))


@pytest.fixture
def model(artifact: Path) -> str:
    """The tiny model published into this test's own registry; its reference."""
    return str(open_registry().publish(artifact, "tiny-hc", aliases=("default",)).ref)


PLANNER = {"beam_width": 4, "horizon": 1, "n_expand": 2}


def test_a_short_episode_writes_the_documented_json_and_plot(model: str, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out, plot = tmp_path / "r.json", tmp_path / "returns.png"
    code = main(["--local", "--model", "tiny-hc", "--episodes", "2", "--max-steps", "6", "--beam-width", "4",
                 "--horizon", "1", "--out", str(out), "--plot", str(plot), "--no-progress"])
    assert code == 0
    result = json.loads(out.read_text())
    printed = capsys.readouterr()
    assert json.loads(printed.out) == result
    # the summary says what a latency is when the episodes share planner calls, and has no win rate here
    assert printed.err.startswith(f"2-halfcheetah tiny-hc:1 via local: return {result['return_mean']:.2f} ± ")
    assert "over 2 episode(s), normalized " in printed.err and "win rate" not in printed.err
    assert printed.err.rstrip().endswith("ms per agent decision (a planner call for 2 episodes in lockstep)")
    assert set(result) >= RESULT_FIELDS
    assert (result["env"], result["transport"], result["model"]) == ("2-halfcheetah", "local",
                                                                     {"name": "tiny-hc", "version": 1})
    assert result["planner"] == {"beam_width": 4, "horizon": 1}
    assert result["planner_resolved"]["beam_width"] == 4 and result["planner_resolved"]["mode"] == "beam"
    assert [set(e) for e in result["episodes"]] == [EPISODE_FIELDS] * 2
    assert [(e["seed"], e["length"], e["capped"], e["win"], e["smac_return"]) for e in result["episodes"]] == [
        (0, 6, True, None, None), (1, 6, True, None, None)]
    assert result["smac_return_mean"] is None
    returns = [e["return"] for e in result["episodes"]]
    assert result["return_mean"] == pytest.approx(np.mean(returns))
    assert result["return_std"] == pytest.approx(np.std(returns))
    assert all(np.isfinite(e["normalized_score"]) for e in result["episodes"])
    assert result["win_rate"] is None  # continuous task: no wins
    assert result["latency_ms"]["n"] == 2 * 6 * 2  # one decision per agent per step
    assert 0 < result["latency_ms"]["p50"] <= result["latency_ms"]["p90"] <= result["latency_ms"]["p99"]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_summary_line_gives_a_smac_task_its_win_rate_and_one_episode_its_plain_latency() -> None:
    result = {"env": "5m_vs_6m", "model": {"name": "smax", "version": 3}, "transport": "grpc-stream",
              "return_mean": 0.42, "return_std": 0.09, "n_episodes": 32, "normalized_mean": None,
              "win_rate": 0.125, "latency_ms": {"p50": 12.5}, "lockstep": 1}
    assert summary_line(result) == ("5m_vs_6m smax:3 via grpc-stream: return 0.42 ± 0.09 over 32 episode(s), "
                                    "win rate 0.12, p50 12.5 ms per agent decision")


def test_the_same_seeds_give_the_same_returns(model: str) -> None:
    def returns(seed: int = 0) -> list[float]:
        with LocalTransport(model, PLANNER) as transport:
            result = evaluate(transport, "2-halfcheetah", [3, 4], planner_seed=seed, max_steps=5, progress=False)
        return [e["return"] for e in result["episodes"]]

    first = returns()
    assert returns() == first
    assert first[0] != first[1]  # different environment seeds are different episodes


@pytest.mark.parametrize("planner", [PLANNER, {"mode": "greedy"}], ids=["beam", "greedy"])
def test_lockstep_episodes_play_as_they_do_one_after_the_other(model: str, planner: dict[str, object]) -> None:
    """--local plays its episodes side by side, one planner call per step, with the sequential returns."""
    seeds = [3, 4, 5]
    with LocalTransport(model, planner) as transport:
        alone = evaluate(transport, "2-halfcheetah", seeds, max_steps=6, progress=False, batch=1)
        together = evaluate(transport, "2-halfcheetah", seeds, max_steps=6, progress=False)
        pairs = evaluate(transport, "2-halfcheetah", seeds, max_steps=6, progress=False, batch=2)
    before = set(threading.enumerate())
    with LocalTransport(model, planner, workers=2) as transport:  # the agents searched in two threads
        threaded = evaluate(transport, "2-halfcheetah", seeds, max_steps=6, progress=False)
        assert any(t.name.startswith("comat-search") for t in set(threading.enumerate()) - before)
    assert not any(t.name.startswith("comat-search") for t in set(threading.enumerate()) - before)  # stopped
    assert (alone["lockstep"], together["lockstep"], pairs["lockstep"]) == (1, 3, 2)
    assert together["episodes"] == alone["episodes"] == pairs["episodes"] == threaded["episodes"]
    assert len({e["return"] for e in alone["episodes"]}) == 3


def test_local_planning_picks_its_search_threads_by_mode(model: str) -> None:
    """Greedy plans search in the calling thread, beam searches in 2 threads where there are 2 cores."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    assert default_workers("greedy") == 1 and default_workers("beam") == min(2, cores)
    for planner, want in (({"mode": "greedy"}, 1), (PLANNER, min(2, cores)), ({**PLANNER, "mode": "greedy"}, 1)):
        with LocalTransport(model, planner) as transport:
            assert transport.planner_impl.workers == want
    with LocalTransport(model, {"mode": "greedy"}, workers=3) as transport:
        assert transport.planner_impl.workers == 3


def test_step_t_is_planned_with_step_seed_of_the_episode(model: str) -> None:
    """The seeded protocol: replaying an episode by hand with seeds step_seed(s, t) gives the same return."""
    from comat_core.envs import make_env

    with LocalTransport(model, PLANNER) as transport:
        result = evaluate(transport, "2-halfcheetah", [7], max_steps=4, progress=False)
    loaded = open_registry().load(model)
    planner, cfg = Planner(loaded), PlannerConfig(beam_width=4, horizon=1, n_expand=2)
    histories = [AgentHistory(loaded.config.context_len) for _ in range(2)]
    total = 0.0
    with make_env("2-halfcheetah") as env:
        obs = env.reset(seed=7)
        for t in range(4):
            agents = [h.state(obs[i], (3,), None) for i, h in enumerate(histories)]
            plan = planner.plan([agents], cfg, seeds=[step_seed(7, t)])[0]
            actions = np.array([a.action for a in plan.agents])
            step = env.step(actions)
            for i, h in enumerate(histories):
                h.push(obs[i], actions[i], step.reward)
            total, obs = total + step.reward, step.observations
    assert result["episodes"][0]["session_seed"] == step_seed(0, 7) == 7
    assert result["episodes"][0]["return"] == pytest.approx(total, abs=1e-9)


def test_greedy_mode_is_the_bc_variant(model: str) -> None:
    with LocalTransport(model, {"mode": "greedy"}) as transport:
        result = evaluate(transport, "2-halfcheetah", [0], max_steps=3, progress=False)
    assert result["planner_resolved"]["mode"] == "greedy"
    assert result["episodes"][0]["length"] == 3


def test_clear_errors(model: str) -> None:
    with pytest.raises(ModelNotFound):
        LocalTransport("no-such-model")
    for planner, field in (({"beam_width": 0}, "planner.beam_width"), ({"seed": 3}, "planner.seed")):
        with pytest.raises(InvalidRequest) as bad:
            LocalTransport(model, planner)
        assert bad.value.field == field
    with pytest.raises(InvalidRequest) as bad:
        open_transport("rest", model)
    assert bad.value.field == "url"
    with LocalTransport(model) as transport, pytest.raises(ComatError, match="2 agents"):
        evaluate(transport, "4-ant", [0], max_steps=2, progress=False)
    assert main(["--local", "--model", "no-such-model", "--episodes", "1", "--no-progress"]) == 2
    assert main(["--local", "--model", model, "--episodes", "1", "--no-progress", "--workers", "0"]) == 2


def test_remote_references_resolve_like_the_registry() -> None:
    doc = {"name": "m", "aliases": {"prod": 2}, "versions": [{"version": 1}, {"version": 2}, {"version": 3}]}
    assert resolve_remote(doc, "m") == 3
    assert resolve_remote({**doc, "aliases": {"default": 1}}, "m") == 1
    assert resolve_remote(doc, "m@prod") == 2
    assert resolve_remote(doc, "m:1") == 1
    for missing in ("m:9", "m@nope"):
        with pytest.raises(ModelNotFound):
            resolve_remote(doc, missing)


def test_latency_percentiles() -> None:
    summary = latency_summary([float(x) for x in range(1, 101)])
    assert (summary["p50"], summary["n"]) == (50.5, 100)
    assert summary["p90"] == pytest.approx(90.1) and summary["p99"] == pytest.approx(99.01)
    assert latency_summary([])["n"] == 0


def _eval_frames(artifact: Path, tmp_path: Path, gl: str) -> tuple[subprocess.CompletedProcess[str], Path]:
    """comat-eval --frames in a process of its own (MuJoCo reads MUJOCO_GL once, when it is first imported)."""
    home = tmp_path / "home"
    open_registry(home).publish(artifact, "tiny-hc")
    frames = tmp_path / "frames"
    env = {**os.environ, "COMAT_HOME": str(home), "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1",
           "MUJOCO_GL": gl}
    cmd = [sys.executable, "-m", "comat_eval.evaluate", "--local", "--model", "tiny-hc", "--episodes", "1",
           "--max-steps", "4", "--beam-width", "2", "--horizon", "1", "--frames", str(frames), "--no-progress"]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120), frames


@pytest.mark.slow
def test_frames_are_rendered_offscreen_with_egl(artifact: Path, tmp_path: Path) -> None:
    """EGL (here Mesa's software renderer; no display, no GPU) draws the tracked cheetah into every frame."""
    import matplotlib.image

    proc, frames = _eval_frames(artifact, tmp_path, "egl")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    pngs = sorted(frames.glob("frame_*.png"))
    assert [p.name for p in pngs] == [f"frame_{t:05d}.png" for t in range(4)]
    assert result["frames"]["count"] == 4
    images = [matplotlib.image.imread(p) for p in pngs]
    assert all(im.shape[:2] == (320, 480) and im[..., :3].std() > 0.02 for im in images)  # a scene, not a blank
    assert all(not np.array_equal(a, b) for a, b in itertools.pairwise(images))  # the cheetah moves


@pytest.mark.slow
def test_frames_are_refused_clearly_without_an_offscreen_platform(artifact: Path, tmp_path: Path) -> None:
    """With no GL platform (MUJOCO_GL=disable, as in the service image) comat-eval says so and exits 2 before
    playing, writing no frames."""
    proc, frames = _eval_frames(artifact, tmp_path, "disable")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "offscreen rendering is not available here (MUJOCO_GL=disable" in proc.stderr
    assert not list(frames.glob("*.png")) and proc.stdout == ""
