"""SMAX step rates: our adapter's single jitted step, the raw jitted single-env step, and vmapped batches.

Usage: ``python bench/smax_step.py [--map 5m_vs_6m] [--steps 2000] [--parts env model]
[--out bench/results/smax_step.json]``.

* ``adapter``: :class:`comat_core.envs.smax.SMAXEnv` stepping one env with legal random actions, host arrays in
  and out every step (what data building and ``comat-eval`` do).
* ``jit single``: one env inside a jitted ``lax.scan`` of random legal steps (JaxMARL's "jitted single env").
* ``vmap B``: ``B`` envs vmapped inside the same scan (what the MAPPO trainer does).

Each figure is the median of ``--repeats`` timed runs after a compile run. The CPU model and flags are printed.

``--parts model`` (with ``env``, the default) times the ``smax-cpu`` experiment's model on 5m_vs_6m's shape
(``comat_lab/experiment.py``: n_embd 64, 2 layers, 4 heads, T_p 1, T_h 1, 100 bins; 5 agents, the 85 observation
columns ``comat train`` keeps, 11 actions: 88 tokens a step, 264 a window), random weights and tokens, fp32:

* ``train step``: one optimizer step at the scale's batch of 32 windows and action weight 20
  (``bench/train_throughput.py``'s ``Stepper``), on 1 and 2 torch threads; tokens = batch x agents x window;
* ``plan``: one joint plan of the 5 agents at the scale's search (beam 8, horizon 1, n_expand 2), on one thread,
  through the native stepper (the CPU default) and the torch one; tokens = the positions the model runs over
  (every agent's prefix, then each planned token for beam x n_expand rows).

Each row has its median ms of ``--repeats`` timed steps (after a warm-up one), GFLOP (forward and backward
products and attention as ``bench/_common.py`` counts them; the plan's on the torch stepper, which does the
native stepper's arithmetic), GFLOP/s, and "ceiling": that rate as a share of a plain fp32 (8192 x 128) @ (128 x
512) matmul's on one thread, measured between the training steps (the median), times the row's threads.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from comat_core import tiny
from comat_core.envs import make_env
from comat_core.envs.smax import import_jaxmarl
from comat_core.hardware import describe


def adapter_rate(map_name: str, steps: int) -> float:
    rng = np.random.default_rng(0)
    with make_env(map_name) as env:
        env.reset(seed=0)
        start, done_steps = time.perf_counter(), 0
        while done_steps < steps:
            legal = env.legal_actions()
            assert legal is not None
            actions = np.array([rng.choice(np.flatnonzero(row)) for row in legal])
            out = env.step(actions)
            done_steps += 1
            if out.terminated or out.truncated:
                env.reset(seed=done_steps)
        return steps / (time.perf_counter() - start)


def scan_rates(map_name: str, batches: list[int], steps: int, repeats: int) -> dict[str, float]:
    jax, smax = import_jaxmarl()
    jnp = jax.numpy
    env = smax.HeuristicEnemySMAX(scenario=smax.map_name_to_scenario(map_name))
    agents = env.agents

    def one(key: Any, state: Any) -> tuple[Any, Any]:
        k_act, k_step, key = jax.random.split(key, 3)
        avail = env.get_avail_actions(state)
        logits = jnp.stack([jnp.where(avail[a], 0.0, -1e9) for a in agents])
        acts = jax.random.categorical(k_act, logits)
        _, state, _, _, _ = env.step(k_step, state, {a: acts[i] for i, a in enumerate(agents)})
        return key, state

    out: dict[str, float] = {}
    for batch in batches:
        length = max(10, steps // batch)
        keys = jax.random.split(jax.random.PRNGKey(0), batch)
        _, states = jax.vmap(env.reset)(keys)

        def run(keys: Any, states: Any, length: int = length) -> Any:
            body = lambda carry, _: (jax.vmap(one)(*carry), None)  # noqa: E731
            return jax.lax.scan(body, (keys, states), None, length=length)[0]

        fn = jax.jit(run)
        jax.block_until_ready(fn(keys, states))  # compile
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(fn(keys, states))
            times.append(time.perf_counter() - start)
        out["jit single" if batch == 1 else f"vmap {batch}"] = batch * length / statistics.median(times)
    return out


MODEL_SHAPES = {"5m_vs_6m": {"n_agents": 5, "obs_total": 140, "obs_kept": 85, "n_actions": 11}}
"""The maps whose model steps ``--parts model`` times: agents, observation columns (all, and those ``comat
train`` keeps after dropping constant ones: ``bench/tokens.py`` measured 85 of 140), legal actions."""


def model_steps(map_name: str, repeats: int) -> dict[str, Any]:
    """The ``smax-cpu`` experiment's training step and planner step on ``map_name``'s shape, random weights and
    tokens: tokens (or token positions) per step, ms, GFLOP, GFLOP/s and the share of the plain fp32 matmul's
    rate on one thread ("ceiling"), all in this run."""
    import torch
    from _common import count_flops, matmul_gflops  # bench/, beside this script
    from train_throughput import Stepper

    from comat_core.artifact import LoadedModel
    from comat_core.config import EnvSpec, ModelConfig
    from comat_core.episode import AgentState
    from comat_core.model import COMAT
    from comat_core.planning.planner import Planner, PlannerConfig
    from comat_core.tokenizer import Tokenizer
    from comat_lab.experiment import PRESETS

    shape, scale = MODEL_SHAPES[map_name], PRESETS["smax-cpu"]
    spec = EnvSpec(name=map_name, n_agents=shape["n_agents"], obs_dim=shape["obs_kept"], act_dim=1,
                   action_kind="discrete", n_actions=shape["n_actions"])
    cfg = ModelConfig.for_env(spec, **scale.model)
    batch, c = int(scale.train["batch_size"]), cfg.transition_dim
    torch.set_num_threads(1)
    mm: list[float] = []
    rows: list[dict[str, Any]] = []

    def add(name: str, threads: int, tokens: int, gflop: float, times_ms: list[float]) -> None:
        ms = statistics.median(times_ms)
        gflops = gflop / (ms / 1e3)
        rows.append({"step": name, "threads": threads, "tokens": tokens, "median_ms": ms, "all_ms": times_ms,
                     "gflop": gflop, "gflops": gflops})
        print(f"{map_name:>14}  {name:<24} {threads} thr {tokens:>7,} tokens {ms:>9,.1f} ms {gflop:>7.2f} GFLOP "
              f"{gflops:>6.1f} GFLOP/s", flush=True)

    # the training step: batch 32 windows of (T_p 1, current step, T_h 1) x 88 tokens per agent, action weight 20
    train_tokens = batch * cfg.n_agents * cfg.block_size
    train_flop = count_flops(Stepper(cfg, "fp32", batch, action_weight=scale.train["action_weight"]).forward_backward)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        stepper = Stepper(cfg, "fp32", batch, action_weight=scale.train["action_weight"])
        stepper.step()
        times = []
        for _ in range(repeats):
            times.append(stepper.step() * 1e3)
            torch.set_num_threads(1)
            mm.append(matmul_gflops(torch.float32))
            torch.set_num_threads(threads)
        add("train step", threads, train_tokens, train_flop / 1e9, times)

    # the planner step: one joint plan of every agent, beam 8, horizon 1, n_expand 2 (the scale's planner)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    tokenizer = Tokenizer.fit(rng.normal(size=(2000, cfg.n_agents, c)), spec.obs_dim, 1, cfg.n_bins,
                              n_actions=spec.n_actions)  # the action column is ignored: its tokens are the indices
    model = COMAT(cfg).eval()
    agents = [AgentState(rng.normal(size=spec.obs_dim).astype(np.float32),
                         rng.normal(size=(cfg.context_len, spec.obs_dim)).astype(np.float32),
                         rng.integers(0, spec.n_actions, size=cfg.context_len), rng.normal(size=cfg.context_len),
                         np.ones(spec.n_actions, dtype=bool)) for _ in range(cfg.n_agents)]
    search = PlannerConfig(seed=0, **scale.planner)
    planners = {"torch": Planner(LoadedModel(model, tokenizer, spec, {}), native=False),
                "native": Planner(LoadedModel(model, tokenizer, spec, {}))}
    torch.set_num_threads(1)
    plan_flop = count_flops(lambda: planners["torch"].plan([agents], search))
    steps = search.horizon + 1 if search.horizon is not None else cfg.horizon + 1
    # token positions the model runs over: every agent's prefix (T_p steps and the current observation), then
    # each planned token for beam x n_expand rows
    plan_tokens = cfg.n_agents * (cfg.context_len * c + spec.obs_dim
                                  + search.beam_width * search.n_expand * (steps * c - spec.obs_dim))
    for name, planner in planners.items():
        if name == "native" and not planner.native:
            continue
        planner.plan([agents], search)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            planner.plan([agents], search)
            times.append((time.perf_counter() - t0) * 1e3)
        add(f"plan ({name} stepper)", 1, plan_tokens, plan_flop / 1e9, times)
    rate = statistics.median(mm)
    for row in rows:
        row["ceiling_fraction"] = row["gflops"] / (rate * row["threads"])
    print(f"{map_name:>14}  plain fp32 matmul, 1 thread: {rate:.0f} GFLOP/s; ceiling: " + ", ".join(
        f"{r['step']} {r['threads']} thr {100 * r['ceiling_fraction']:.0f}%" for r in rows))
    return {"model_config": cfg.to_dict(), "batch_size": batch, "planner": scale.planner,
            "matmul_gflops_1_thread": rate, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", default="5m_vs_6m")
    parser.add_argument("--steps", type=int, default=2000, help="environment steps per timed run")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--parts", nargs="+", choices=["env", "model"], default=["env", "model"],
                        help="env: the environment's step rates; model: the smax-cpu model's training and planner "
                        "steps (5m_vs_6m's shape; --repeats timed steps each)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/smax_step.json"))
    args = tiny.shrink(parser.parse_args(), "bench/smax_step.py")
    print(describe())
    rates: dict[str, float] = {}
    if "env" in args.parts:
        rates["adapter"] = statistics.median(adapter_rate(args.map, args.steps // 4) for _ in range(3))
        rates.update(scan_rates(args.map, args.batches, args.steps, args.repeats))
    for name, rate in rates.items():
        print(f"{args.map:>14}  {name:>11}: {rate:>10,.0f} env steps/s")
    steps = model_steps(args.map, args.repeats) if "model" in args.parts and args.map in MODEL_SHAPES else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"map": args.map, "machine": describe(), "python": platform.python_version(),
                                    "env_steps_per_s": rates, "model_steps": steps}, indent=2) + "\n")


if __name__ == "__main__":
    main()
