"""SMAX step rates: our adapter's single jitted step, the raw jitted single-env step, and vmapped batches.

Usage: ``python bench/smax_step.py [--map 5m_vs_6m] [--steps 2000] [--out bench/results/smax_step.json]``.

* ``adapter``: :class:`comat_core.envs.smax.SMAXEnv` stepping one env with legal random actions, host arrays in
  and out every step (what data building and ``comat-eval`` do).
* ``jit single``: one env inside a jitted ``lax.scan`` of random legal steps (JaxMARL's "jitted single env").
* ``vmap B``: ``B`` envs vmapped inside the same scan (what the MAPPO trainer does).

Each figure is the median of ``--repeats`` timed runs after a compile run. The CPU model and flags are printed.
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", default="5m_vs_6m")
    parser.add_argument("--steps", type=int, default=2000, help="environment steps per timed run")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--out", type=Path, default=Path("bench/results/smax_step.json"))
    args = tiny.shrink(parser.parse_args(), "bench/smax_step.py")
    print(describe())
    rates = {"adapter": statistics.median(adapter_rate(args.map, args.steps // 4) for _ in range(3))}
    rates.update(scan_rates(args.map, args.batches, args.steps, args.repeats))
    for name, rate in rates.items():
        print(f"{args.map:>14}  {name:>11}: {rate:>10,.0f} env steps/s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"map": args.map, "machine": describe(), "python": platform.python_version(),
                                    "env_steps_per_s": rates}, indent=2) + "\n")


if __name__ == "__main__":
    main()
