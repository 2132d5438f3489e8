"""Train a SMAX team with MAPPO (shared actor, centralized critic) in JAX and export it as a TeamPolicy.

The actor is one MLP every agent shares (its own observation -> logits over its legal actions); the critic
reads SMAX's world state and values the team's shared reward. Rollouts run ``n_envs`` environments vmapped
inside one jitted update (collect ``n_steps`` steps, GAE, ``epochs`` x ``minibatches`` PPO passes), as in
PureJaxRL and JaxMARL's baselines, whose SMAX settings (learning rate 4e-3 annealed, clip 0.05, entropy 0.01,
gradient norm 0.25) are the defaults here.

Every ``checkpoint_every`` updates the run writes a resumable checkpoint (parameters, optimizer state and
counters as safetensors + JSON, no pickle), an actor snapshot, and a line of ``curve.jsonl`` (win rate of
the episodes finished since the last line, against environment steps and wall time). Stop it at any time and
start it again with the same ``--run-dir``: it goes on from the last checkpoint.

    python -m comat_lab.behaviour.train_smax --map 5m_vs_6m --run-dir runs/smax/5m_vs_6m --minutes 60
    python -m comat_lab.behaviour.train_smax --map 5m_vs_6m --run-dir runs/smax/5m_vs_6m --export

``--export`` evaluates the last snapshot and the saved ones through :class:`~comat_core.envs.smax.SMAXEnv`
with the numpy forward and ships the final team and a medium and a poor one (by win rate) next to the MuJoCo
behaviour policies.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from comat_core import tiny
from comat_core.envs.smax import team_arrays
from comat_core.envs.team_policy import TeamPolicy, gru_cell, team_path
from comat_lab.behaviour.flags import add_fields, settings_of

CHECKPOINT = "checkpoint"
ACTORS = ("mlp", "gru")
CRITICS = ("mlp", "gru")
OPTIMIZERS = ("shared", "separate")
CHOICES = {"actor": ACTORS, "critic": CRITICS, "optimizers": OPTIMIZERS}


@dataclass
class Args:
    """Settings of a SMAX team training run."""

    map: str = "5m_vs_6m"
    run_dir: str = "runs/smax/5m_vs_6m"
    total_steps: int = 10_000_000
    """Environment steps (of one env, all agents together) over the whole run."""
    minutes: float = 60.0
    """Wall-clock budget of this invocation; the run resumes where it stopped."""
    n_envs: int = 64
    n_steps: int = 128
    epochs: int = 4
    minibatches: int = 4
    lr: float = 4e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.05
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.25
    hidden: int = 128
    actor: str = "mlp"
    """'mlp': two hidden layers on the current observation; 'gru': a layer, a GRU cell carried through the
    battle, a hidden layer and the output (JaxMARL's recurrent SMAX actor), so an agent can act on what it saw
    earlier."""
    critic: str = "mlp"
    """'mlp': two hidden layers on the world state, one value for the team; 'gru': JaxMARL's MAPPO critic, a
    layer, a GRU cell carried through the battle, a hidden layer and the output, on the world state with each
    agent's one-hot id, a value per agent."""
    optimizers: str = "shared"
    """'shared': one Adam and one gradient-norm clip over the actor's and the critic's gradients together;
    'separate': each network its own Adam and its own clip, as JaxMARL's MAPPO trains them."""
    seed: int = 0
    checkpoint_every: int = 10
    """Updates between checkpoints, snapshots and learning-curve lines."""


def _jax() -> Any:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from comat_core.envs.smax import import_jaxmarl

    jax, _ = import_jaxmarl()
    return jax


def _init_mlp(jax: Any, key: Any, sizes: list[int], last_scale: float) -> list[dict[str, Any]]:
    jnp = jax.numpy
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        scale = last_scale if i == len(sizes) - 2 else float(np.sqrt(2.0))
        w = jax.nn.initializers.orthogonal(scale)(keys[i], (n_in, n_out), jnp.float32)
        layers.append({"w": w, "b": jnp.zeros((n_out,), jnp.float32)})
    return layers


def _mlp(jax: Any, layers: list[dict[str, Any]], x: Any) -> Any:
    for i, layer in enumerate(layers):
        x = x @ layer["w"] + layer["b"]
        if i < len(layers) - 1:
            x = jax.nn.relu(x)
    return x


def _init_gru(jax: Any, key: Any, n_in: int, h: int) -> dict[str, Any]:
    """A GRU cell in torch's layout (gates r, z, n stacked along the output axis), weights as (in, 3h)."""
    jnp = jax.numpy
    k_i, k_h = jax.random.split(key)
    return {"w_ih": jax.nn.initializers.orthogonal(1.0)(k_i, (n_in, 3 * h), jnp.float32),
            "w_hh": jax.nn.initializers.orthogonal(1.0)(k_h, (h, 3 * h), jnp.float32),
            "b_ih": jnp.zeros((3 * h,), jnp.float32), "b_hh": jnp.zeros((3 * h,), jnp.float32)}


def _gru(jax: Any, cell: dict[str, Any], x: Any, h: Any) -> Any:
    """One GRU step, the function the shipped numpy forward computes (weights kept as (in, 3h) here)."""
    return gru_cell(jax.numpy, x, h, cell["w_ih"].T, cell["w_hh"].T, cell["b_ih"], cell["b_hh"])


def _init_recurrent(jax: Any, key: Any, n_in: int, h: int, n_out: int, last_scale: float) -> dict[str, Any]:
    """A layer, a GRU cell and two layers (JaxMARL's recurrent SMAX networks): ``embed``, ``gru``, ``head``."""
    k_in, k_cell, k_out = jax.random.split(key, 3)
    return {"embed": _init_mlp(jax, k_in, [n_in, h], float(np.sqrt(2.0))), "gru": _init_gru(jax, k_cell, h, h),
            "head": _init_mlp(jax, k_out, [h, h, n_out], last_scale)}


def _recurrent(jax: Any, p: dict[str, Any], x: Any, hidden: Any, first: Any) -> tuple[Any, Any]:
    """One step of :func:`_init_recurrent`'s network on ``x`` (..., A, in) with ``hidden`` (..., A, h): the
    output and the next hidden state. ``first`` (...) marks envs whose battle starts here (the state restarts
    from zeros)."""
    hidden = jax.numpy.where(first[..., None, None], 0.0, hidden)
    hidden = _gru(jax, p["gru"], jax.nn.relu(_mlp(jax, p["embed"], x)), hidden)
    return _mlp(jax, p["head"], hidden), hidden


class Trainer:
    """One MAPPO run: build with :class:`Args`, then :meth:`run`."""

    def __init__(self, args: Args) -> None:
        import optax

        for name, choices in CHOICES.items():
            if getattr(args, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(args, name)!r}")
        jax = self.jax = _jax()
        from jaxmarl.environments import smax

        self.args = args
        self.env = smax.HeuristicEnemySMAX(scenario=smax.map_name_to_scenario(args.map))
        self.agents = list(self.env.agents)
        self.n_agents = len(self.agents)
        self.obs_dim = int(self.env.observation_spaces[self.agents[0]].shape[0])
        self.n_actions = int(self.env.action_spaces[self.agents[0]].n)
        obs, _ = self.env.reset(jax.random.PRNGKey(0))
        self.state_dim = int(obs["world_state"].shape[0])
        self.n_updates = max(1, args.total_steps // (args.n_envs * args.n_steps))
        schedule = optax.linear_schedule(args.lr, 0.0, self.n_updates * args.epochs * args.minibatches)
        def adam() -> Any:
            return optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.adam(schedule, eps=1e-5))

        if args.optimizers == "shared":
            self.tx = adam()
        else:  # the critic's gradient no longer sets how far the clip shrinks the actor's step
            self.tx = optax.multi_transform({"actor": adam(), "critic": adam()},
                                            lambda params: {k: k for k in params})
        self._update = jax.jit(self._update_fn)
        self._reset = jax.jit(jax.vmap(self._env_reset))

    # ------------------------------------------------------------------ environment
    def _env_reset(self, key: Any) -> tuple[Any, Any, Any, Any]:
        obs, state = self.env.reset(key)
        return (state, *team_arrays(self.env, obs, state))

    def _env_step(self, key: Any, state: Any, actions: Any) -> tuple[Any, ...]:
        jax, jnp = self.jax, self.jax.numpy
        k_step, k_reset = jax.random.split(key)
        acts = {a: actions[i] for i, a in enumerate(self.agents)}
        obs, nxt, rewards, dones, _ = self.env.step_env(k_step, state, acts)
        done = dones["__all__"]
        won = done & ~nxt.state.unit_alive[self.n_agents:].any()
        obs0, state0 = self.env.reset(k_reset)
        nxt = jax.tree.map(lambda a, b: jnp.where(done, a, b), state0, nxt)
        obs = jax.tree.map(lambda a, b: jnp.where(done, a, b), obs0, obs)
        return (nxt, *team_arrays(self.env, obs, nxt), rewards[self.agents[0]], done, won)

    def _fresh_envs(self, key: Any) -> Any:
        """``n_envs`` reset environments, their arrays strongly typed as the update returns them: SMAX's reset
        leaves a weakly typed counter that would make the jitted update compile a second time."""
        envs = self._reset(self.jax.random.split(key, self.args.n_envs))
        return self.jax.tree.map(lambda x: x.astype(x.dtype), envs)

    # ------------------------------------------------------------------ parameters
    def init(self) -> dict[str, Any]:
        jax = self.jax
        k_actor, k_critic, k_env, k_run = jax.random.split(jax.random.PRNGKey(self.args.seed), 4)
        h = self.args.hidden
        if self.args.actor == "gru":
            actor: Any = _init_recurrent(jax, k_actor, self.obs_dim, h, self.n_actions, 0.01)
        else:
            actor = _init_mlp(jax, k_actor, [self.obs_dim, h, h, self.n_actions], 0.01)
        if self.args.critic == "gru":
            critic: Any = _init_recurrent(jax, k_critic, self.state_dim + self.n_agents, h, 1, 1.0)
        else:
            critic = _init_mlp(jax, k_critic, [self.state_dim, h, h, 1], 1.0)
        params = {"actor": actor, "critic": critic}
        jnp = jax.numpy
        return {"params": params, "opt": self.tx.init(params), "key": k_run, "update": 0, "steps": 0,
                "wall_s": 0.0, "env": self._fresh_envs(k_env),
                "ep_return": jnp.zeros(self.args.n_envs),
                # the actor's and the critic's hidden states per env and agent, and whether each env's next
                # step starts a battle
                "hidden": {net: jnp.zeros((self.args.n_envs, self.n_agents, h if kind == "gru" else 1))
                           for net, kind in (("actor", self.args.actor), ("critic", self.args.critic))},
                "first": jnp.ones((self.args.n_envs,), bool)}

    # ------------------------------------------------------------------ one update
    def _actor_step(self, p: Any, obs: Any, legal: Any, hidden: Any, first: Any) -> tuple[Any, Any]:
        """Masked logits (..., A, n) and the next hidden state; ``first`` marks envs whose battle starts here
        (their hidden state restarts from zeros)."""
        jax, jnp = self.jax, self.jax.numpy
        if self.args.actor == "gru":
            logits, hidden = _recurrent(jax, p, obs, hidden, first)
        else:
            logits = _mlp(jax, p, obs)
        return jnp.where(legal, logits, -1e9), hidden

    def _critic_step(self, p: Any, ws: Any, hidden: Any, first: Any) -> tuple[Any, Any]:
        """Values and the next hidden state: (...) for the team from the world state ``ws`` (..., S), or with the
        recurrent critic (..., A), one per agent, from the world state and the agent's one-hot id."""
        jax, jnp = self.jax, self.jax.numpy
        if self.args.critic != "gru":
            return _mlp(jax, p, ws)[..., 0], hidden
        n = self.n_agents
        ids = jnp.broadcast_to(jnp.eye(n, dtype=ws.dtype), (*ws.shape[:-1], n, n))
        x = jnp.concatenate([jnp.broadcast_to(ws[..., None, :], (*ws.shape[:-1], n, ws.shape[-1])), ids], -1)
        values, hidden = _recurrent(jax, p, x, hidden, first)
        return values[..., 0], hidden

    def _replay_actor(self, p: Any, batch: Any) -> Any:
        """The masked logits of a minibatch of the rollout. A recurrent minibatch holds whole rollouts of some
        envs, (T, envs, ...): the GRU replays them from the hidden state each env had when the rollout began."""
        if self.args.actor != "gru":
            return self._actor_step(p, batch["obs"], batch["legal"], None, None)[0]

        def run(h: Any, t: Any) -> tuple[Any, Any]:
            logits, h = self._actor_step(p, t["obs"], t["legal"], h, t["first"])
            return h, logits

        inputs = {k: batch[k] for k in ("obs", "legal", "first")}
        return self.jax.lax.scan(run, batch["hidden0"]["actor"], inputs)[1]

    def _replay_critic(self, p: Any, batch: Any) -> Any:
        """The values of a minibatch of the rollout, replayed like the actor's logits."""
        if self.args.critic != "gru":
            return self._critic_step(p, batch["ws"], None, None)[0]

        def run(h: Any, t: Any) -> tuple[Any, Any]:
            value, h = self._critic_step(p, t["ws"], h, t["first"])
            return h, value

        return self.jax.lax.scan(run, batch["hidden0"]["critic"], {k: batch[k] for k in ("ws", "first")})[1]

    def _update_fn(self, params: Any, opt: Any, key: Any, env: Any, ep_return: Any, hidden: Any,
                   first: Any) -> tuple[Any, ...]:
        import optax

        jax, jnp, a = self.jax, self.jax.numpy, self.args
        step_envs = jax.vmap(self._env_step)
        hidden0 = hidden

        def collect(carry: Any, _: Any) -> tuple[Any, Any]:
            key, env, ep_return, hidden, first = carry
            state, obs, ws, legal = env
            key, k_act, k_env = jax.random.split(key, 3)
            logits, h_actor = self._actor_step(params["actor"], obs, legal, hidden["actor"], first)
            value, h_critic = self._critic_step(params["critic"], ws, hidden["critic"], first)
            hidden = {"actor": h_actor, "critic": h_critic}
            actions = jax.random.categorical(k_act, logits)
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits), actions[..., None], -1)[..., 0]
            nxt, n_obs, n_ws, n_legal, reward, done, won = step_envs(jax.random.split(k_env, a.n_envs), state, actions)
            ep_return = ep_return + reward
            out = {"obs": obs, "ws": ws, "legal": legal, "action": actions, "logp": logp, "value": value,
                   "first": first, "reward": reward, "done": done, "won": won,
                   "finished_return": jnp.where(done, ep_return, 0.0)}
            return (key, (nxt, n_obs, n_ws, n_legal), jnp.where(done, 0.0, ep_return), hidden, done), out

        (key, env, ep_return, hidden, first), traj = jax.lax.scan(
            collect, (key, env, ep_return, hidden, first), None, length=a.n_steps)
        last_value = self._critic_step(params["critic"], env[2], hidden["critic"], first)[0]
        recurrent = a.actor == "gru" or a.critic == "gru"

        def gae(carry: Any, t: Any) -> tuple[Any, Any]:
            adv, next_value = carry
            # the team's reward and end of battle, once per agent when the critic values each agent
            reward, done = (x.reshape(x.shape + (1,) * (t["value"].ndim - x.ndim)) for x in (t["reward"], t["done"]))
            delta = reward + a.gamma * next_value * (1.0 - done) - t["value"]
            adv = delta + a.gamma * a.gae_lambda * (1.0 - done) * adv
            return (adv, t["value"]), adv

        _, advantages = jax.lax.scan(gae, (jnp.zeros_like(last_value), last_value),
                                     {k: traj[k] for k in ("reward", "done", "value")}, reverse=True)
        returns = advantages + traj["value"]

        def loss_fn(p: Any, batch: Any) -> tuple[Any, Any]:
            logits = self._replay_actor(p["actor"], batch)  # (..., A, n)
            logp_all = jax.nn.log_softmax(logits)
            logp = jnp.take_along_axis(logp_all, batch["action"][..., None], -1)[..., 0]
            ratio = jnp.exp(logp - batch["logp"])
            adv = batch["adv"] if a.critic == "gru" else batch["adv"][..., None]  # per agent, or the team's
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            actor = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - a.clip, 1 + a.clip) * adv).mean()
            probs = jnp.exp(logp_all)
            entropy = -(jnp.where(batch["legal"], probs * logp_all, 0.0)).sum(-1).mean()
            value = self._replay_critic(p["critic"], batch)
            clipped = batch["value"] + jnp.clip(value - batch["value"], -a.clip, a.clip)
            critic = 0.5 * jnp.maximum((value - batch["ret"]) ** 2, (clipped - batch["ret"]) ** 2).mean()
            # how far the policy has moved from the one that played the rollout: 0 before its first step, so
            # also a check that the update replays what was played
            approx_kl = ((ratio - 1.0) - (logp - batch["logp"])).mean()
            clip_frac = (jnp.abs(ratio - 1.0) > a.clip).mean()
            # likewise for the critic: how far its values have moved from the rollout's
            value_drift = jnp.abs(value - batch["value"]).mean()
            return actor + a.vf_coef * critic - a.ent_coef * entropy, (actor, critic, entropy, approx_kl, clip_frac,
                                                                       value_drift)

        data = {"obs": traj["obs"], "ws": traj["ws"], "legal": traj["legal"], "action": traj["action"],
                "logp": traj["logp"], "value": traj["value"], "adv": advantages, "ret": returns,
                "first": traj["first"]}
        if recurrent:
            # minibatches of whole env rollouts: time stays the leading axis, envs are shuffled
            n = a.n_envs
            data = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), data)  # (envs, T, ...)
            data["hidden0"] = hidden0
        else:
            n = a.n_steps * a.n_envs
            data = jax.tree.map(lambda x: x.reshape((n, *x.shape[2:])), data)

        def epoch(carry: Any, _: Any) -> tuple[Any, Any]:
            p, o, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, n)
            shuffled = jax.tree.map(lambda x: x[perm].reshape((a.minibatches, -1, *x.shape[1:])), data)
            if recurrent:  # back to (T, envs, ...) inside each minibatch
                shuffled = {k: v if k == "hidden0" else jnp.swapaxes(v, 1, 2) for k, v in shuffled.items()}

            def minibatch(c: Any, batch: Any) -> tuple[Any, Any]:
                p, o = c
                (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, batch)
                updates, o = self.tx.update(grads, o, p)
                return (optax.apply_updates(p, updates), o), aux

            (p, o), aux = jax.lax.scan(minibatch, (p, o), shuffled)
            return (p, o, key), aux

        (params, opt, key), aux = jax.lax.scan(epoch, (params, opt, key), None, length=a.epochs)
        episodes = traj["done"].sum()
        metrics = {"episodes": episodes, "wins": traj["won"].sum(), "return_sum": traj["finished_return"].sum(),
                   "actor_loss": aux[0].mean(), "critic_loss": aux[1].mean(), "entropy": aux[2].mean(),
                   "approx_kl": aux[3].mean(), "clip_frac": aux[4].mean(), "value_drift": aux[5].mean()}
        return params, opt, key, env, ep_return, hidden, first, metrics

    # ------------------------------------------------------------------ checkpoints
    def _leaves(self, tree: Any) -> list[np.ndarray]:
        return [np.ascontiguousarray(x) for x in self.jax.tree.leaves(tree)]

    def save(self, run: dict[str, Any], run_dir: Path) -> None:
        from safetensors.numpy import save_file

        tensors = {f"params.{i:03d}": x for i, x in enumerate(self._leaves(run["params"]))}
        tensors.update({f"opt.{i:03d}": x for i, x in enumerate(self._leaves(run["opt"]))})
        tensors["key"] = np.ascontiguousarray(run["key"])  # a raw uint32 PRNG key
        tmp = run_dir / f"{CHECKPOINT}.tmp.safetensors"
        save_file(tensors, str(tmp))
        meta = {"args": asdict(self.args), "update": run["update"], "steps": run["steps"], "wall_s": run["wall_s"]}
        (run_dir / f"{CHECKPOINT}.tmp.json").write_text(json.dumps(meta, indent=2) + "\n")
        os.replace(tmp, run_dir / f"{CHECKPOINT}.safetensors")
        os.replace(run_dir / f"{CHECKPOINT}.tmp.json", run_dir / f"{CHECKPOINT}.json")

    def restore(self, run: dict[str, Any], run_dir: Path) -> dict[str, Any]:
        from safetensors.numpy import load_file

        meta_path = run_dir / f"{CHECKPOINT}.json"
        if not meta_path.exists():
            return run
        meta = json.loads(meta_path.read_text())
        saved = {k: meta["args"].get(k, getattr(Args, k)) for k in ("map", "actor", "critic", "hidden", "optimizers")}
        asked = {k: getattr(self.args, k) for k in saved}
        if saved != asked:
            raise ValueError(f"{run_dir} holds a run with {saved}, not {asked}: resume it with those settings "
                             "or start another --run-dir")
        tensors = load_file(str(run_dir / f"{CHECKPOINT}.safetensors"))
        jnp = self.jax.numpy

        def fill(tree: Any, prefix: str) -> Any:
            leaves, treedef = self.jax.tree.flatten(tree)
            loaded = []
            for i, want in enumerate(leaves):
                got = tensors[f"{prefix}.{i:03d}"]
                if got.size != want.size:
                    raise ValueError(f"{run_dir}: checkpoint tensor {prefix}.{i:03d} has shape {got.shape}, "
                                     f"this run needs {want.shape}")
                loaded.append(jnp.asarray(got.reshape(want.shape)))  # scalars were written as (1,)
            return self.jax.tree.unflatten(treedef, loaded)

        run = dict(run, params=fill(run["params"], "params"), opt=fill(run["opt"], "opt"),
                   key=jnp.asarray(tensors["key"]), update=meta["update"], steps=meta["steps"], wall_s=meta["wall_s"])
        return run

    def actor_policy(self, params: Any, info: dict[str, Any]) -> TeamPolicy:
        def linear(layers: list[dict[str, Any]]) -> list[tuple[np.ndarray, np.ndarray]]:
            return [(np.asarray(layer["w"]).T, np.asarray(layer["b"])) for layer in layers]

        actor = params["actor"]
        if self.args.actor != "gru":
            return TeamPolicy(linear(actor), info)
        cell = actor["gru"]
        gru = (np.asarray(cell["w_ih"]).T, np.asarray(cell["w_hh"]).T, np.asarray(cell["b_ih"]),
               np.asarray(cell["b_hh"]))
        return TeamPolicy(linear(actor["embed"]) + linear(actor["head"]), info, gru=gru, gru_after=1)

    # ------------------------------------------------------------------ the loop
    def run(self) -> Path:
        from tqdm import tqdm

        a = self.args
        run_dir = Path(a.run_dir)
        (run_dir / "snapshots").mkdir(parents=True, exist_ok=True)
        run = self.restore(self.init(), run_dir)
        start, last = time.monotonic(), run["wall_s"]
        window = {"episodes": 0, "wins": 0, "return_sum": 0.0}
        steps_per_update = a.n_envs * a.n_steps
        bar = tqdm(total=self.n_updates, initial=run["update"], desc=f"MAPPO {a.map}", unit="update")
        while run["update"] < self.n_updates and time.monotonic() - start < a.minutes * 60:
            params, opt, key, env, ep_return, hidden, first, m = self._update(
                run["params"], run["opt"], run["key"], run["env"], run["ep_return"], run["hidden"], run["first"])
            run.update(params=params, opt=opt, key=key, env=env, ep_return=ep_return, hidden=hidden, first=first)
            run["update"] += 1
            run["steps"] += steps_per_update
            for k in window:
                window[k] += float(m[k])
            bar.update(1)
            if run["update"] % a.checkpoint_every == 0 or run["update"] == self.n_updates:
                run["wall_s"] = last + time.monotonic() - start
                eps = max(window["episodes"], 1)
                line = {"update": run["update"], "env_steps": run["steps"], "wall_s": round(run["wall_s"], 1),
                        "episodes": int(window["episodes"]), "win_rate": window["wins"] / eps,
                        "mean_return": window["return_sum"] / eps, "entropy": float(m["entropy"]),
                        "approx_kl": float(m["approx_kl"]), "clip_frac": float(m["clip_frac"])}
                bar.set_postfix(win=f"{line['win_rate']:.2f}", ret=f"{line['mean_return']:.2f}")
                with open(run_dir / "curve.jsonl", "a") as f:
                    f.write(json.dumps(line) + "\n")
                self.actor_policy(run["params"], line).save(run_dir / "snapshots" / f"step-{run['steps']:09d}")
                self.save(run, run_dir)
                window = {k: 0 for k in window}
        bar.close()
        return run_dir


# ---------------------------------------------------------------------- export
def evaluate_team(map_name: str, policy: TeamPolicy, episodes: int, seed: int = 0,
                  greedy: bool = False) -> dict[str, float]:
    """Win rate and mean return of ``policy`` over ``episodes`` SMAX battles, through SMAXEnv and the numpy
    forward (what datasets are built with)."""
    from comat_core.data.build import run_episode, team_actor
    from comat_core.envs import make_env

    rng = np.random.default_rng(seed)
    act = team_actor(policy, greedy)
    with make_env(map_name) as env:
        played = [run_episode(env, act, seed + e, rng) for e in range(episodes)]
    wins = sum(ep.won for ep in played)
    returns = [sum(ep.rewards, 0.0) for ep in played]
    return {"episodes": episodes, "win_rate": wins / episodes, "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns))}


def plot_curve(curve: list[dict[str, Any]], path: Path, title: str) -> Path:
    """Training win rate (and mean return) against environment steps and against wall time, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([c["env_steps"] for c in curve]) / 1e6
    wall = np.array([c["wall_s"] for c in curve]) / 60
    win = np.array([c["win_rate"] for c in curve])
    ret = np.array([c["mean_return"] for c in curve])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, x, label in ((axes[0], steps, "environment steps (millions)"), (axes[1], wall, "wall time (minutes)")):
        ax.plot(x, win, label="win rate")
        ax.plot(x, ret, label="mean return", alpha=0.7)
        ax.set_xlabel(label)
        ax.set_ylim(0, max(1.05, float(ret.max()) * 1.05))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("training episodes")
    axes[0].legend(loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def export(args: Args, episodes: int, export_dir: Path | None = None) -> dict[str, Any]:
    """Evaluate the snapshots and ship three teams: ``team`` (the last snapshot), ``medium`` (the first whose
    training win rate reached half the final one) and ``poor`` (the first snapshot)."""
    run_dir = Path(args.run_dir)
    snaps = sorted((run_dir / "snapshots").glob("step-*.json"))
    if not snaps:
        raise SystemExit(f"no snapshots in {run_dir / 'snapshots'}: train first")
    curve = [json.loads(line) for line in (run_dir / "curve.jsonl").read_text().splitlines()]
    rates = [float(json.loads(s.read_text())["info"]["win_rate"]) for s in snaps]  # the JSONs, not the weights
    medium = next((s for s, rate in zip(snaps, rates, strict=True) if rate >= rates[-1] / 2), snaps[len(snaps) // 2])
    chosen = {"team": snaps[-1], "medium": medium, "poor": snaps[0]}
    report: dict[str, Any] = {}
    for level, snap in chosen.items():
        policy = TeamPolicy.load(snap.with_suffix(""))
        stats = evaluate_team(args.map, policy, episodes, seed=50_000)
        policy.info = {"map": args.map, "level": level, "trained_with": "MAPPO (comat_lab.behaviour.train_smax)",
                       "env_steps": policy.info["env_steps"], "wall_s": policy.info["wall_s"],
                       "training_win_rate": policy.info["win_rate"], "evaluation": stats,
                       "settings": {k: v for k, v in asdict(args).items() if k != "run_dir"}}
        out = (export_dir / f"{args.map}-{level}") if export_dir else team_path(args.map, level)
        policy.save(out)
        report[level] = {"snapshot": snap.name, **stats}
        print(f"{level:>6}: {snap.stem}  win rate {stats['win_rate']:.2f}  return {stats['mean_return']:.2f}")
    report["curve"] = curve
    actor = "recurrent (GRU) actor" if args.actor == "gru" else "feed-forward actor"
    plot_curve(curve, run_dir / "curve.png", f"MAPPO on SMAX {args.map}, {actor}")
    (run_dir / "export.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


_HELP = {
    "map": "SMAX map: 5m_vs_6m or 3s5z_vs_3s6z",
    "run_dir": "checkpoints, snapshots and curve.jsonl; the run resumes from here",
    "total_steps": "environment steps over the whole run (the learning rate anneals to 0 at the end)",
    "minutes": "wall-clock budget of this invocation",
    "n_envs": "environments stepped together (vmapped)",
    "n_steps": "steps per environment between updates",
    "epochs": "PPO passes over each batch",
    "minibatches": "minibatches per pass",
    "lr": "Adam learning rate at the start",
    "clip": "PPO ratio clip (and the value clip)",
    "ent_coef": "entropy bonus",
    "max_grad_norm": "gradient norm clip",
    "hidden": "width of the actor's and the critic's two hidden layers (and of the GRU's state)",
    "actor": "mlp (two hidden layers on the current observation) or gru (a layer, a GRU cell carried through "
             "the battle, a hidden layer and the output: JaxMARL's recurrent SMAX actor)",
    "critic": "mlp (two hidden layers on the world state, one value for the team) or gru (JaxMARL's MAPPO "
              "critic: the world state with each agent's one-hot id through a layer, a GRU cell, a hidden layer "
              "and the output, a value per agent)",
    "optimizers": "shared (one Adam and one gradient-norm clip for actor and critic together) or separate (one "
                  "each, as JaxMARL's MAPPO)",
    "checkpoint_every": "updates between checkpoints, snapshots and learning-curve lines",
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m comat_lab.behaviour.train_smax", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_fields(parser, Args, _HELP)
    parser.add_argument("--export", action="store_true", help="evaluate the snapshots and ship the teams")
    parser.add_argument("--eval-episodes", type=int, default=100, help="battles per shipped team (default: 100)")
    parser.add_argument("--export-dir", type=Path, default=None,
                        help="where --export writes the teams (default: the package's assets/policies)")
    ns = tiny.shrink(parser.parse_args(argv), "python -m comat_lab.behaviour.train_smax")
    args: Args = settings_of(Args, ns)
    for name, choices in CHOICES.items():
        if getattr(args, name) not in choices:
            parser.error(f"--{name}: choose from {', '.join(choices)} (got {getattr(args, name)!r})")
    if ns.export:
        export(args, ns.eval_episodes, ns.export_dir)
    else:
        Trainer(args).run()


if __name__ == "__main__":
    main()
