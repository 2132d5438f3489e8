"""(Re)train the MuJoCo behaviour policies with stable-baselines3 PPO and export them as safetensors + JSON.

One run trains a single-agent policy (for example ``HalfCheetah-v5``, the robot 2-halfcheetah splits
between its agents), and along the way:

* evaluates it every ``eval_every`` steps with our own numpy forward (so the exported file is what is tested),
* keeps ``n_snapshots`` policy snapshots and the raw transitions the learner saw until it first reaches
  ``medium_return`` (the medium-replay data, D4RL's "replay buffer of the medium policy's training"),
* exports ``<name>-medium`` at that point and ``<name>-expert`` (the best later evaluation) at the end,
* writes a resumable checkpoint (safetensors + JSON, no pickle) after every evaluation.

Run ``python -m comat_lab.behaviour.train_mujoco --help``; the extra ``comat[rl]`` must be installed.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from comat_core import tiny
from comat_core.envs.policies import MLPPolicy, policies_dir
from comat_lab.behaviour.flags import add_fields, settings_of

CHECKPOINT = "checkpoint"


@dataclass
class Args:
    """Command-line settings of a behaviour-policy training run."""

    env_id: str = "HalfCheetah-v5"
    """The single-agent Gymnasium MuJoCo task."""
    name: str = "2-halfcheetah"
    """Prefix of the exported policy files (the multi-agent task name)."""
    run_dir: str = "runs/behaviour/HalfCheetah-v5"
    """Checkpoints, logs and the recorded medium-replay transitions."""
    export_dir: str = ""
    """Where to write the policies (default: the package's assets/policies)."""
    medium_return: float = 4500.0
    """Export 'medium' once a sampled (stochastic) evaluation episode reaches this return."""
    max_minutes: float = 40.0
    """Total wall-clock budget of the run, resumptions included."""
    eval_every: int = 40960
    n_snapshots: int = 6
    """Policy snapshots kept, evenly spaced, up to the medium policy (rebuild medium-replay from them)."""
    snapshot_every: int = 81920
    n_envs: int = 8
    seed: int = 0
    learning_rate: float = 1e-4
    n_steps: int = 512
    batch_size: int = 256
    n_epochs: int = 10
    gamma: float = 0.98
    gae_lambda: float = 0.92
    clip_range: float = 0.1
    log_std_init: float = -2.0
    hidden: int = 256
    export_replay: str = ""
    """Instead of training: write the recorded medium-replay transitions of ``run_dir`` to this D4RL-layout
    HDF5 file (convert it with ``comat data import d4rl``)."""


def parse_args(argv: list[str] | None = None) -> Args:
    """Parse the command line into :class:`Args` (one flag per field)."""
    parser = argparse.ArgumentParser(prog="python -m comat_lab.behaviour.train_mujoco", description=__doc__)
    add_fields(parser, Args)
    args: Args = settings_of(Args, tiny.shrink(parser.parse_args(argv), "python -m comat_lab.behaviour.train_mujoco"))
    return args


def export_policy(model: Any, venv: Any, info: dict[str, Any]) -> MLPPolicy:
    """Turn an SB3 PPO MlpPolicy and its VecNormalize statistics into our :class:`MLPPolicy`."""
    sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.policy.state_dict().items()}
    hidden = {k.rsplit(".", 1)[0] for k in sd if k.startswith("mlp_extractor.policy_net.")}
    linear = [*sorted(hidden, key=lambda k: int(k.rsplit(".", 1)[1])), "action_net"]
    layers = [(sd[f"{k}.weight"], sd[f"{k}.bias"]) for k in linear]
    return MLPPolicy(
        layers=layers,
        log_std=sd["log_std"],
        obs_mean=np.asarray(venv.obs_rms.mean, dtype=np.float64),
        obs_var=np.asarray(venv.obs_rms.var, dtype=np.float64),
        clip_obs=float(venv.clip_obs),
        epsilon=float(venv.epsilon),
        activation="relu",
        info=info,
    )


def evaluate(policy: MLPPolicy, env_id: str, seed: int, stochastic: bool) -> float:
    """Return of one episode of ``policy`` on the single-agent task."""
    import gymnasium as gym

    env = gym.make(env_id)
    rng = np.random.default_rng(seed) if stochastic else None
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(policy.act(obs, rng))
        total += float(reward)
        done = bool(terminated or truncated)
    env.close()
    return total


class Recorder:
    """Wraps one environment and keeps its finished episodes' raw transitions while ``on`` is set."""

    def __init__(self) -> None:
        self.on = True
        self.done_episodes: list[dict[str, np.ndarray]] = []
        self._current: dict[int, list[tuple[np.ndarray, np.ndarray, float, bool, bool]]] = {}

    def wrap(self, env: Any) -> Any:
        import gymnasium as gym

        recorder, slot = self, len(self._current)
        self._current[slot] = []

        class _Recording(gym.Wrapper):
            def reset(self, **kwargs: Any) -> Any:
                obs, info = self.env.reset(**kwargs)
                recorder._current[slot] = []
                self._last = obs
                return obs, info

            def step(self, action: Any) -> Any:
                obs, reward, terminated, truncated, info = self.env.step(action)
                if recorder.on:
                    recorder.add(slot, self._last, action, float(reward), bool(terminated), bool(truncated))
                self._last = obs
                return obs, reward, terminated, truncated, info

        return _Recording(env)

    def add(self, slot: int, obs: np.ndarray, action: np.ndarray, reward: float, term: bool, trunc: bool) -> None:
        """Append one transition of environment ``slot``; a finished episode moves to ``done_episodes``."""
        steps = self._current[slot]
        steps.append((np.asarray(obs, np.float32), np.asarray(action, np.float32), reward, term, trunc))
        if term or trunc:
            self._current[slot] = []
            self.done_episodes.append(
                {
                    "observations": np.stack([s[0] for s in steps]),
                    "actions": np.stack([s[1] for s in steps]),
                    "rewards": np.asarray([s[2] for s in steps], np.float32),
                    "terminals": np.asarray([s[3] for s in steps], bool),
                    "truncations": np.asarray([s[4] for s in steps], bool),
                }
            )

    def flush(self, folder: Path, index: int) -> int:
        """Write the finished episodes to ``folder/chunk_<index>.npz``; returns how many were written."""
        if not self.done_episodes:
            return 0
        folder.mkdir(parents=True, exist_ok=True)
        eps = self.done_episodes
        self.done_episodes = []
        arrays = {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}
        np.savez_compressed(folder / f"chunk_{index:05d}.npz", allow_pickle=False, **arrays)
        return len(eps)


def save_checkpoint(run_dir: Path, model: Any, venv: Any, state: dict[str, Any]) -> None:
    """Policy and Adam state as safetensors, normalization statistics and progress as JSON."""
    from safetensors.torch import save_file

    tensors = {f"policy.{k}": v.detach().cpu().contiguous() for k, v in model.policy.state_dict().items()}
    opt = model.policy.optimizer.state_dict()
    for idx, st in opt["state"].items():
        for key, val in st.items():
            tensors[f"opt.{idx}.{key}"] = val.detach().cpu().reshape(-1).contiguous()
    save_file(tensors, str(run_dir / f"{CHECKPOINT}.safetensors.tmp"))
    stats = {
        "obs_mean": venv.obs_rms.mean.tolist(),
        "obs_var": venv.obs_rms.var.tolist(),
        "obs_count": float(venv.obs_rms.count),
        "ret_mean": float(venv.ret_rms.mean),
        "ret_var": float(venv.ret_rms.var),
        "ret_count": float(venv.ret_rms.count),
    }
    payload = {"state": state, "vecnormalize": stats, "param_groups": opt["param_groups"]}
    (run_dir / f"{CHECKPOINT}.json.tmp").write_text(json.dumps(payload))
    (run_dir / f"{CHECKPOINT}.safetensors.tmp").replace(run_dir / f"{CHECKPOINT}.safetensors")
    (run_dir / f"{CHECKPOINT}.json.tmp").replace(run_dir / f"{CHECKPOINT}.json")


def load_checkpoint(run_dir: Path, model: Any, venv: Any) -> dict[str, Any] | None:
    """Restore a checkpoint written by :func:`save_checkpoint`; returns its progress state or None."""
    from safetensors.torch import load_file

    if not (run_dir / f"{CHECKPOINT}.json").exists():
        return None
    payload = json.loads((run_dir / f"{CHECKPOINT}.json").read_text())
    tensors = load_file(str(run_dir / f"{CHECKPOINT}.safetensors"))
    model.policy.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("policy.")})
    opt_state: dict[int, dict[str, Any]] = {}
    for key, val in tensors.items():
        if key.startswith("opt."):
            _, index, name = key.split(".", 2)
            opt_state.setdefault(int(index), {})[name] = val.reshape(()) if name == "step" else val
    shapes = [p.shape for group in model.policy.optimizer.param_groups for p in group["params"]]
    for idx, st in opt_state.items():
        for name in ("exp_avg", "exp_avg_sq"):
            st[name] = st[name].reshape(shapes[idx])
    model.policy.optimizer.load_state_dict({"state": opt_state, "param_groups": payload["param_groups"]})
    s = payload["vecnormalize"]
    venv.obs_rms.mean, venv.obs_rms.var = np.asarray(s["obs_mean"]), np.asarray(s["obs_var"])
    venv.obs_rms.count, venv.ret_rms.count = s["obs_count"], s["ret_count"]
    venv.ret_rms.mean, venv.ret_rms.var = s["ret_mean"], s["ret_var"]
    state: dict[str, Any] = payload["state"]
    model.num_timesteps = int(state["timesteps"])
    return state


def build(args: Args) -> tuple[Any, Any, Recorder]:
    """The PPO learner over ``n_envs`` recorded, normalized copies of the task."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    recorder = Recorder()
    inner = DummyVecEnv([lambda: recorder.wrap(gym.make(args.env_id)) for _ in range(args.n_envs)])
    inner.seed(args.seed)
    venv = VecNormalize(inner, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=args.gamma)
    policy_kwargs = {
        "net_arch": {"pi": [args.hidden, args.hidden], "vf": [args.hidden, args.hidden]},
        "activation_fn": torch.nn.ReLU,
        "log_std_init": args.log_std_init,
    }
    model = PPO(
        "MlpPolicy",
        venv,
        learning_rate=args.learning_rate,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        clip_range=args.clip_range,
        policy_kwargs=policy_kwargs,
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    return model, venv, recorder


def log(run_dir: Path, record: dict[str, Any]) -> None:
    with open(run_dir / "log.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


def run(args: Args) -> None:
    """Train until ``max_minutes``, exporting medium, snapshots and expert on the way (see module docs)."""
    import stable_baselines3
    import torch

    torch.set_num_threads(1)
    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    export = Path(args.export_dir) if args.export_dir else policies_dir()
    model, venv, recorder = build(args)
    state = load_checkpoint(run_dir, model, venv) or {
        "timesteps": 0,
        "minutes": 0.0,
        "medium_at": None,
        "best_expert": -np.inf,
        "chunks": 0,
        "snapshots": [],
    }
    recorder.on = state["medium_at"] is None
    base_info = {
        "algo": "PPO",
        "env_id": args.env_id,
        "sb3": stable_baselines3.__version__,
        "args": asdict(args),
    }
    start = time.monotonic() - 60.0 * state["minutes"]
    while (time.monotonic() - start) / 60.0 < args.max_minutes:
        model.learn(args.eval_every, reset_num_timesteps=False, progress_bar=False)
        state["timesteps"] = int(model.num_timesteps)
        state["minutes"] = (time.monotonic() - start) / 60.0
        step_evaluation(args, model, venv, recorder, state, export, run_dir, base_info)
        save_checkpoint(run_dir, model, venv, state)
    if state["medium_at"] is None and (run_dir / "best_medium.json").exists():
        export_unreached_medium(args, run_dir, export, state)


def export_unreached_medium(args: Args, run_dir: Path, export: Path, state: dict[str, Any]) -> None:
    """The budget ran out below ``medium_return``: ship the best policy seen as medium, saying so."""
    best = MLPPolicy.load(run_dir / "best_medium")
    best.info["medium_threshold_reached"] = False
    best.save(export / f"{args.name}-medium")
    snaps = [s for s in state["snapshots"] if int(s.split("_")[1]) <= int(best.info["timesteps"])]
    ship_snapshots(run_dir, snaps, export / f"{args.name}-medium-replay", args.n_snapshots)


def step_evaluation(
    args: Args,
    model: Any,
    venv: Any,
    recorder: Recorder,
    state: dict[str, Any],
    export: Path,
    run_dir: Path,
    base_info: dict[str, Any],
) -> None:
    """Evaluate, record, snapshot and export after one training chunk."""
    info = {**base_info, "timesteps": state["timesteps"], "wall_minutes": round(state["minutes"], 2)}
    policy = export_policy(model, venv, info)
    det = float(np.mean([evaluate(policy, args.env_id, 1000 + i, False) for i in range(2)]))
    sto = float(np.mean([evaluate(policy, args.env_id, 2000 + i, True) for i in range(2)]))
    policy.info["eval"] = {"deterministic_return": det, "stochastic_return": sto, "episodes": 2}
    log(run_dir, {"timesteps": state["timesteps"], "minutes": state["minutes"], "det": det, "sto": sto})
    if state["medium_at"] is None:
        state["chunks"] += 1
        recorder.flush(run_dir / "replay", state["chunks"])
        if sto > state.get("best_medium", -np.inf):
            state["best_medium"] = sto
            policy.save(run_dir / "best_medium")
        if state["timesteps"] % args.snapshot_every < args.eval_every or sto >= args.medium_return:
            snap = f"step_{state['timesteps']:08d}"
            policy.save(run_dir / "snapshots" / snap)
            state["snapshots"].append(snap)
        if sto >= args.medium_return:
            policy.save(export / f"{args.name}-medium")
            state["medium_at"] = state["timesteps"]
            recorder.on = False
            ship_snapshots(run_dir, state["snapshots"], export / f"{args.name}-medium-replay", args.n_snapshots)
    elif sto > state["best_expert"]:
        state["best_expert"] = sto
        policy.save(export / f"{args.name}-expert")


def ship_snapshots(run_dir: Path, snaps: list[str], dest: Path, n: int) -> None:
    """Copy ``n`` evenly spaced snapshots (always the first and the last) into ``dest``."""
    import shutil

    picks = sorted({round(i * (len(snaps) - 1) / max(n - 1, 1)) for i in range(n)}) if snaps else []
    dest.mkdir(parents=True, exist_ok=True)
    for i in picks:
        for suffix in (".safetensors", ".json"):
            shutil.copy(run_dir / "snapshots" / f"{snaps[i]}{suffix}", dest / f"{snaps[i]}{suffix}")


def export_replay(run_dir: Path, out: Path) -> int:
    """Concatenate the recorded chunks into a D4RL-layout HDF5 file; returns the number of transitions."""
    import h5py

    chunks = sorted((run_dir / "replay").glob("chunk_*.npz"))
    if not chunks:
        raise SystemExit(f"no recorded transitions under {run_dir / 'replay'}")
    parts = [dict(np.load(c, allow_pickle=False)) for c in chunks]
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(out, "w") as f:
        f["observations"] = arrays["observations"]
        f["actions"] = arrays["actions"]
        f["rewards"] = arrays["rewards"]
        f["terminals"] = arrays["terminals"]
        f["timeouts"] = arrays["truncations"]
    return int(arrays["rewards"].shape[0])


def main(argv: list[str] | None = None) -> None:
    """Train (or, with ``--export-replay``, export the recorded replay) as the flags say."""
    args = parse_args(argv)
    if args.export_replay:
        n = export_replay(Path(args.run_dir), Path(args.export_replay))
        print(f"wrote {n} transitions to {args.export_replay}")
    else:
        run(args)


if __name__ == "__main__":
    main()
