"""``comat-eval``: play episodes of a task with a published COMAT model and report returns, scores and latency.

The episode loop is :func:`comat_core.episode.play_episodes` for every transport (:mod:`comat_eval.transports`):
each step every agent gets its plan (in-process, over REST, or over gRPC with one stream per agent in its own
thread), and the environment steps once every agent has answered. In-process (``--local``) the episodes play
in lockstep, one planner call per step for all of them (``--batch``). Step ``t`` of the episode with
environment seed ``s`` is planned with seed ``step_seed(step_seed(planner_seed, s), t)`` (``= step_seed(s, t)``
for the default planner seed 0), so the same seeds give the same returns over every transport.

The JSON it writes (``--out``)::

    env, model {name, version}, transport, planner (the overrides sent), planner_resolved (local only),
    planner_seed, max_steps, episode_limit,
    episodes [{seed, session_seed, return, length, capped, normalized_score, win, smac_return}],
    n_episodes, return_mean, return_std, normalized_mean, normalized_std, normalization, win_rate,
    smac_return_mean, smac_return_std,
    latency_ms {p50, p90, p99, mean, n} (per agent decision), wall_s, lockstep (episodes per planner call), frames

``normalized_score`` is D4RL's 100 * (return - random) / (expert - random) (null for tasks without
references). A *capped* episode (cut by ``--max-steps`` before the task ended it) is scored on its return
scaled to the task's episode length (return * episode_limit / length), and ``normalization`` says so. ``win``
and ``win_rate`` are set for the SMAC-style (discrete) tasks only; ``smac_return`` (a battle's return on SMAC's
0-20 scale) for the SMAX maps where it is exact (``comat_core.envs.smax``), its mean and std when every battle
has one.
"""

from __future__ import annotations

import os

# Before torch loads its OpenMP runtime: spinning worker threads make small ops far slower on busy cores.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from comat_core.envs.base import MultiAgentEnv
from comat_core.episode import AgentState, Decision, EpisodeResult, StepHook, play_episodes, step_seed
from comat_core.errors import ComatError
from comat_core.planning.settings import add_planner_flags, planner_flags
from comat_eval.transports import TRANSPORTS, Transport, open_transport


class FrameRecorder:
    """Offscreen MuJoCo rendering of an episode to ``frame_00000.png``, ... (EGL or OSMesa, no display)."""

    def __init__(self, env: MultiAgentEnv, out_dir: Path, width: int = 480, height: int = 320, every: int = 1):
        raw = getattr(getattr(env, "_raw", None), "single_agent_env", None)
        if raw is None:
            raise ComatError(f"--frames: {env.spec.name} is not a MuJoCo task; only MuJoCo tasks render frames")
        import mujoco

        sim = raw.unwrapped
        self.data, self.every, self.out_dir, self.count = sim.data, max(1, every), out_dir, 0
        try:
            self.renderer = mujoco.Renderer(sim.model, height, width)
        except Exception as exc:  # no GL platform: say which one was tried
            backend = os.environ.get("MUJOCO_GL", "(unset)")
            raise ComatError(
                f"--frames: MuJoCo offscreen rendering is not available here (MUJOCO_GL={backend}: {exc}); "
                "install EGL or OSMesa and set MUJOCO_GL=egl or osmesa, or drop --frames"
            ) from exc
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.camera.trackbodyid, self.camera.distance = 1, 5.0  # follow the torso
        self.camera.azimuth, self.camera.elevation = 90.0, -15.0  # from the side
        out_dir.mkdir(parents=True, exist_ok=True)

    def capture(self, t: int) -> None:
        if t % self.every:
            return
        import matplotlib.image

        self.renderer.update_scene(self.data, camera=self.camera)
        matplotlib.image.imsave(self.out_dir / f"frame_{t:05d}.png", self.renderer.render())
        self.count += 1

    def close(self) -> None:
        self.renderer.close()


def _normalized(env_name: str, episode_return: float, length: int, limit: int, capped: bool) -> float | None:
    from comat_core.envs.scores import has_references, normalized_score

    if not has_references(env_name):
        return None
    scaled = episode_return * limit / max(length, 1) if capped else episode_return
    return normalized_score(env_name, scaled)


def episode_json(env: MultiAgentEnv, result: EpisodeResult) -> dict[str, Any]:
    """One played episode as it appears in the JSON's ``episodes``."""
    capped = not result.ended and result.length < env.episode_limit
    return {"seed": result.seed, "session_seed": result.session_seed, "return": result.episode_return,
            "length": result.length, "capped": capped,
            "normalized_score": _normalized(env.spec.name, result.episode_return, result.length, env.episode_limit,
                                            capped),
            "win": result.won, "smac_return": result.smac_return}


def play(envs: Sequence[MultiAgentEnv], transport: Transport, seeds: Sequence[int], planner_seed: int = 0,
         max_steps: int | None = None, *, on_step: StepHook | None = None) -> list[EpisodeResult]:
    """Play one episode per seed through ``transport``: all in lockstep (one call per step for every episode)
    when the transport is batched, else one after the other on ``envs[0]``."""
    shape = transport.info.shape
    history_len = (shape.context_len if shape else 0) or 1  # streams keep the history on the server: the rewards
    if transport.batched:
        return play_episodes(envs, seeds, transport.act_many, history_len=history_len, planner_seed=planner_seed,
                             max_steps=max_steps, on_step=on_step)
    results = []
    for k, seed in enumerate(seeds):
        transport.begin_episode(step_seed(planner_seed, seed))
        try:
            def act(t: int, sessions: list[int], teams: list[list[AgentState]]) -> list[Decision]:
                return [transport.act(t, teams[0])]

            def hook(_: int, t: int, env: MultiAgentEnv, actions: np.ndarray, k: int = k) -> None:
                if on_step is not None:
                    on_step(k, t, env, actions)

            results += play_episodes([envs[0]], [seed], act, history_len=history_len, planner_seed=planner_seed,
                                     max_steps=max_steps, on_step=hook)
        finally:
            transport.end_episode()
    return results


def _stats(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray(values, dtype=np.float64)
    return float(arr.mean()), float(arr.std())


def latency_summary(latencies: Sequence[float]) -> dict[str, float]:
    """p50 / p90 / p99 / mean (ms) and count of the agent decisions."""
    if not latencies:
        return {"p50": 0.0, "p90": 0.0, "p99": 0.0, "mean": 0.0, "n": 0}
    arr = np.asarray(latencies, dtype=np.float64)
    p50, p90, p99 = np.percentile(arr, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "mean": float(arr.mean()), "n": int(arr.size)}


def summarize(env: MultiAgentEnv, transport: Transport, results: list[EpisodeResult], planner_seed: int,
              max_steps: int | None, wall_s: float) -> dict[str, Any]:
    """The documented result JSON (see the module docstring)."""
    records = [episode_json(env, r) for r in results]
    latencies = [ms for r in results for ms in r.latency_ms]
    ret_mean, ret_std = _stats([r.episode_return for r in results])
    scores = [r["normalized_score"] for r in records if r["normalized_score"] is not None]
    norm = _stats(scores) if scores else (None, None)
    smacs = [r.smac_return for r in results if r.smac_return is not None]
    # SMAC's scale only where every battle has it: a capped battle (--max-steps) has none
    smac = _stats(smacs) if results and len(smacs) == len(results) else (None, None)
    resolved = getattr(transport, "config", None)
    return {
        "env": env.spec.name,
        "model": {"name": transport.info.name, "version": transport.info.version},
        "transport": transport.name,
        "planner": dict(transport.planner),
        "planner_resolved": resolved.to_dict() if resolved is not None else None,
        "planner_seed": planner_seed,
        "max_steps": min(max_steps or env.episode_limit, env.episode_limit),
        "episode_limit": env.episode_limit,
        "episodes": records,
        "n_episodes": len(records),
        "return_mean": ret_mean,
        "return_std": ret_std,
        "normalized_mean": norm[0],
        "normalized_std": norm[1],
        "normalization": "d4rl; capped episodes scaled to episode_limit"
        if any(r["capped"] for r in records) else "d4rl",
        "win_rate": float(np.mean([bool(r.won) for r in results])) if env.spec.discrete else None,
        "smac_return_mean": smac[0],
        "smac_return_std": smac[1],
        "latency_ms": latency_summary(latencies),
        "wall_s": wall_s,
    }


def summary_line(result: dict[str, Any]) -> str:
    """The one-line summary ``comat-eval`` prints to stderr: return, normalized score or win rate, latency."""
    model = result["model"]
    norm = "" if result["normalized_mean"] is None else f", normalized {result['normalized_mean']:.1f}"
    win = "" if result["win_rate"] is None else f", win rate {result['win_rate']:.2f}"
    if result.get("smac_return_mean") is not None:
        win += f", SMAC scale {result['smac_return_mean']:.2f} ± {result['smac_return_std']:.2f}"
    lockstep = result["lockstep"]
    shared = f" (a planner call for {lockstep} episodes in lockstep)" if lockstep > 1 else ""
    return (f"{result['env']} {model['name']}:{model['version']} via {result['transport']}: return "
            f"{result['return_mean']:.2f} ± {result['return_std']:.2f} over {result['n_episodes']} episode(s)"
            f"{norm}{win}, p50 {result['latency_ms']['p50']:.1f} ms per agent decision{shared}")


def evaluate(transport: Transport, env_name: str, seeds: Sequence[int], *, planner_seed: int = 0,
             max_steps: int | None = None, progress: bool = True, frames_dir: Path | None = None,
             frame_size: tuple[int, int] = (480, 320), frame_every: int = 1, batch: int | None = None,
             ) -> dict[str, Any]:
    """Play one episode per environment seed through ``transport`` and return the result JSON.

    A batched transport (``--local``) plays ``batch`` episodes at a time in lockstep (default: all of them), one
    environment each; the others play them one after the other. Both give the same returns for the same seeds.
    """
    from contextlib import ExitStack

    from tqdm.auto import tqdm

    from comat_core.envs import make_env

    if not seeds:
        raise ComatError("evaluate: no episodes to play (give at least one seed)")
    if batch is not None and batch < 1:
        raise ComatError(f"evaluate: batch must be at least 1, got {batch}")
    start = time.perf_counter()
    lockstep = (batch or len(seeds)) if transport.batched else 1
    with ExitStack() as stack:
        envs = [stack.enter_context(make_env(env_name)) for _ in range(min(lockstep, len(seeds)))]
        env = envs[0]
        shape = transport.info.shape
        if shape is not None and shape.n_agents != env.spec.n_agents:
            raise ComatError(f"{transport.info.ref} plans for {shape.n_agents} agents, {env_name} has "
                             f"{env.spec.n_agents}")
        frames = FrameRecorder(env, frames_dir, *frame_size, every=frame_every) if frames_dir else None
        if frames is not None:
            stack.callback(frames.close)
        limit = min(max_steps or env.episode_limit, env.episode_limit)
        bar = stack.enter_context(tqdm(total=limit * len(seeds), desc=f"{len(seeds)} episode(s) of {env_name}",
                                       unit="step", disable=not progress, dynamic_ncols=True))
        results: list[EpisodeResult] = []

        def on_step(k: int, t: int, e: MultiAgentEnv, actions: np.ndarray) -> None:
            if frames is not None and k == 0 and not results:  # the first episode only
                frames.capture(t)
            bar.update(1)

        for i in range(0, len(seeds), len(envs)):
            chunk = list(seeds[i : i + len(envs)])
            results += play(envs[: len(chunk)], transport, chunk, planner_seed, max_steps, on_step=on_step)
            bar.set_postfix(ret=f"{np.mean([r.episode_return for r in results]):.1f}")
        bar.update(bar.total - bar.n)  # episodes that ended early
        result = summarize(env, transport, results, planner_seed, max_steps, time.perf_counter() - start)
        result["lockstep"] = len(envs)
        if frames is not None:
            result["frames"] = {"dir": str(frames_dir), "count": frames.count, "episode_seed": seeds[0]}
    return result


def plot_returns(result: dict[str, Any], path: Path) -> None:
    """A PNG of the per-episode returns with their mean (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = result["episodes"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    ax.bar([str(e["seed"]) for e in episodes], [e["return"] for e in episodes], color="#4878a8")
    ax.axhline(result["return_mean"], color="#c44e52", linestyle="--",
               label=f"mean {result['return_mean']:.1f} ± {result['return_std']:.1f}")
    ax.set_xlabel("episode (environment seed)")
    ax.set_ylabel(f"return ({result['max_steps']} steps max)")
    model = result["model"]
    ax.set_title(f"{result['env']}  {model['name']}:{model['version']}  via {result['transport']}", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="comat-eval",
        description="Play episodes of a multi-agent task with a published COMAT model, through a running "
        "comat-serve (REST, or gRPC with one stream per agent) or in-process (--local), and report returns, "
        "normalized scores, win rate and planning latency as JSON.",
        epilog="examples:\n"
        "  comat-eval --local --model halfcheetah-medium --episodes 2 --max-steps 200\n"
        "  comat-eval --transport grpc --target 127.0.0.1:50051 --seeds 0 1 2 --out results.json\n"
        "  comat-eval --transport rest --port-file ports.json --plot returns.png --frames frames/\n"
        "The same --seeds (and --seed) give the same returns over every transport.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--model", default="halfcheetah-medium", help="model reference: name, name:3 or name@alias")
    p.add_argument("--env", default="2-halfcheetah", help="task: 2-halfcheetah, 4-ant, 5m_vs_6m, 3s5z_vs_3s6z")
    p.add_argument("--episodes", type=int, default=4, help="episodes, with environment seeds 0..N-1")
    p.add_argument("--seeds", type=int, nargs="+", help="environment seeds, one episode each (overrides --episodes)")
    p.add_argument("--max-steps", type=int, default=None, help="cap on episode length (default: the task's limit)")
    net = p.add_argument_group("transport")
    net.add_argument("--transport", choices=TRANSPORTS, default="grpc",
                     help="grpc: one PlanStream per agent, each in its own thread; grpc-unary: one joint Plan per "
                     "step; rest: POST /v1/plan per step; decentral: every agent in its own process, planned by "
                     "PlanAgent from its own history and its neighbours' messages; local: in-process (default: grpc)")
    net.add_argument("--local", action="store_const", const="local", dest="transport", help="= --transport local")
    net.add_argument("--url", help="REST base URL (rest; default http://127.0.0.1:8000); the gRPC transports read "
                     "the model's shape from GetModel and need no REST")
    net.add_argument("--target", default="127.0.0.1:50051",
                     help="gRPC host:port; decentral: one or more, comma-separated (replicas of one registry, "
                     "used round-robin)")
    net.add_argument("--port-file", type=Path, help="read the ports from comat-serve's --port-file (waits for it)")
    net.add_argument("--host", default="127.0.0.1", help="host for --port-file")
    net.add_argument("--timeout", type=float, default=60.0, help="seconds per plan call, and to wait for --port-file")
    plan = p.add_argument_group("planner overrides (unset: the planner's defaults)")
    add_planner_flags(plan)
    plan.add_argument("--seed", type=int, default=0, help="planner seed: episode seed s plans step t with "
                      "step_seed(step_seed(SEED, s), t)")
    out = p.add_argument_group("output")
    out.add_argument("--out", type=Path, help="write the result JSON here")
    out.add_argument("--plot", type=Path, help="write a PNG of the per-episode returns")
    out.add_argument("--frames", type=Path, help="render the first episode offscreen (MuJoCo) as PNGs here")
    out.add_argument("--frame-every", type=int, default=1, help="with --frames: keep every k-th step")
    out.add_argument("--no-progress", action="store_true", help="no progress bars")
    out.add_argument("--threads", type=int, default=1, help="torch threads for --local")
    out.add_argument("--workers", type=int, default=None, help="--local: threads that search a step's agents in "
                     "parallel, each with --threads torch threads (agents are independent; the returns do not "
                     "change). Default: 1 for greedy plans, else 2 where there are 2 cores (lockstep beam search "
                     "runs about 1.6x faster with 2 than with 1)")
    out.add_argument("--batch", type=int, default=None, help="--local: episodes played in lockstep, one planner "
                     "call per step for all of them (default: every episode at once); the returns do not change")
    out.add_argument("--device", default="cpu", help="where --local plans: cpu, cuda or cuda:N")
    out.add_argument("--index", metavar="URL", default=None, help="--local: the registry index, "
                     "postgresql://USER:PASSWORD@HOST:PORT/DB or sqlite:///PATH (default: $COMAT_INDEX, else local)")
    out.add_argument("--blobs", metavar="URL", default=None, help="--local: the registry blob store, "
                     "s3://BUCKET/PREFIX or file:///PATH (default: $COMAT_BLOBS, else local)")
    return p


def planner_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The planner overrides given on the command line (unset ones are left to the planner)."""
    return planner_flags(args)


def resolve_endpoints(args: argparse.Namespace) -> None:
    """Fill --url / --target from --port-file, waiting up to --timeout for comat-serve to write it."""
    if args.port_file is None:
        return
    deadline = time.monotonic() + args.timeout
    while True:
        try:
            ports = json.loads(args.port_file.read_text())
            break
        except (FileNotFoundError, json.JSONDecodeError) as exc:
            if time.monotonic() > deadline:
                raise ComatError(f"--port-file: no ports in {args.port_file} after {args.timeout:.0f} s") from exc
            time.sleep(0.1)
    args.url = f"http://{args.host}:{int(ports['http_port'])}"
    args.target = f"{args.host}:{int(ports['grpc_port'])}"


def _transport(args: argparse.Namespace) -> Transport:
    """The transport the command line asks for; ``--local`` with ``--index`` or ``--blobs`` plans from that registry."""
    registry = None
    if args.transport == "local" and (args.index or args.blobs):
        from comat_core.registry import open_registry

        registry = open_registry(index=args.index, blobs=args.blobs)
    return open_transport(args.transport, args.model, planner_overrides(args), url=args.url or "", target=args.target,
                          timeout=args.timeout, device=args.device, workers=args.workers, registry=registry)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluate as the parsed command line asks; returns the result JSON (also written to --out)."""
    if args.frames is not None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo first renders; EGL needs no display
    if args.workers is not None and args.workers < 1:
        raise ComatError(f"--workers: must be at least 1, got {args.workers}")
    if args.transport == "local":
        import torch

        torch.set_num_threads(max(1, args.threads))
    resolve_endpoints(args)
    if args.url is None and args.transport == "rest":
        args.url = "http://127.0.0.1:8000"
    seeds = list(args.seeds) if args.seeds else list(range(args.episodes))
    with _transport(args) as transport:
        result = evaluate(transport, args.env, seeds, planner_seed=args.seed, max_steps=args.max_steps,
                          progress=not args.no_progress, frames_dir=args.frames, frame_every=args.frame_every,
                          batch=args.batch)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.plot is not None:
        plot_returns(result, args.plot)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """The ``comat-eval`` entry point: prints a one-line summary and the result JSON."""
    import httpx

    from comat_core import tiny

    args = tiny.shrink(build_parser().parse_args(argv), "comat-eval")
    try:
        result = run(args)
    except ComatError as exc:
        print(f"comat-eval: error: {exc}", file=sys.stderr)
        return 2
    except httpx.TransportError as exc:
        print(f"comat-eval: error: cannot reach the REST server at {args.url}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("comat-eval: interrupted", file=sys.stderr)
        return 130
    print(summary_line(result), file=sys.stderr)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
