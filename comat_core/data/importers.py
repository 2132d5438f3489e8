"""Turn other offline-RL formats into :class:`MultiAgentDataset`.

* **D4RL** (HDF5 with ``observations, actions, rewards, terminals, timeouts``): single-agent MuJoCo data,
  split into the multi-agent task's per-agent observations and actions through MaMuJoCo's exact maps
  (for example 17-dim HalfCheetah -> 2-halfcheetah, 2 x 12 observations and 2 x 3 actions).
* **Minari** (a locally stored dataset, ``<root>/<id>/data/main_data.hdf5`` with one group per episode):
  single-agent MuJoCo data as for D4RL; read with h5py, the minari package is not needed.
* **OG-MARL** vault exports: one ``.npy`` per experience key in a folder (``observations``, ``actions``,
  ``rewards``, ``terminals``, ``truncations``, optional ``legals`` and ``states``), time-major with agents on
  the second axis, optionally with the vault's leading batch axis of size 1.

Nothing is unpickled: ``.npy`` files are read with ``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from comat_core.config import EnvSpec
from comat_core.data.dataset import MultiAgentDataset, open_hdf5, read_arrays
from comat_core.errors import DatasetError

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
OG_MARL_KEYS = ("observations", "actions", "rewards", "terminals", "truncations")
_QUALITY = re.compile(r"(medium-replay|medium-expert|medium|expert|random|good|poor)")


def guess_quality(name: str) -> str:
    """The quality label a file or dataset name carries (``halfcheetah-medium-v2`` -> ``medium``)."""
    match = _QUALITY.search(name.replace("_", "-").lower())
    return match.group(1) if match else "unknown"


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _finish(ds: MultiAgentDataset, spec: EnvSpec, quality: str, source: dict[str, Any]) -> MultiAgentDataset:
    returns = ds.episode_returns()
    ds.metadata = {
        "env": spec.name,
        "env_spec": spec.to_dict(),
        "quality": quality,
        "behaviour_policy": f"imported from {source['format']}",
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "seed": None,
        "source": source,
    }
    from comat_core.envs.scores import has_references, normalized_score

    if has_references(spec.name):
        ds.metadata["normalized_score"] = normalized_score(spec.name, ds.metadata["return_mean"])
    return ds


def split_single_agent(
    env_name: str, observations: np.ndarray, actions: np.ndarray, source: str
) -> tuple[np.ndarray, np.ndarray, EnvSpec]:
    """Per-agent (N, n_agents, obs_dim) observations and (N, n_agents, act_dim) actions of a MaMuJoCo task."""
    from comat_core.envs.mamujoco import MaMuJoCoEnv
    from comat_core.envs.registry import make_env

    with make_env(env_name) as env:
        if not isinstance(env, MaMuJoCoEnv):
            raise DatasetError(f"{source}: single-agent MuJoCo data converts only to a MuJoCo task, not {env_name}")
        for name, arr, size in (
            ("observations", observations, env.global_obs_dim),
            ("actions", actions, env.global_act_dim),
        ):
            if arr.ndim != 2 or arr.shape[1] != size:
                raise DatasetError(
                    f"{source}: array '{name}' expected shape (N, {size}) for {env.single_agent_id} "
                    f"({env_name}), got {arr.shape}"
                )
        local_obs = env.global_to_local_obs(observations.astype(np.float32))
        local_act = env.global_to_local_action(actions.astype(np.float32))
        return local_obs, local_act, env.spec


def import_d4rl(path: str | os.PathLike[str], env_name: str = "2-halfcheetah", quality: str = "") -> MultiAgentDataset:
    """Read a D4RL-layout HDF5 file of single-agent MuJoCo data as the multi-agent task ``env_name``."""
    path = Path(path)
    with open_hdf5(path) as f:
        arrays = read_arrays(f, path, D4RL_KEYS, kind="D4RL", hint=f"expected {list(D4RL_KEYS)}")
    n = arrays["observations"].shape[0]
    for key in ("rewards", "terminals", "timeouts"):
        if arrays[key].reshape(-1).shape != (n,):
            raise DatasetError(f"{path}: array '{key}' expected shape ({n},), got {arrays[key].shape}")
    obs, act, spec = split_single_agent(env_name, arrays["observations"], arrays["actions"], str(path))
    terminals = arrays["terminals"].reshape(-1).astype(bool)
    ds = MultiAgentDataset(
        observations=obs,
        actions=act,
        rewards=arrays["rewards"].reshape(-1).astype(np.float32),
        terminals=terminals,
        truncations=arrays["timeouts"].reshape(-1).astype(bool) & ~terminals,
        states=arrays["observations"].astype(np.float32),
    )
    source = {"format": "d4rl", "file": path.name, "file_sha256": _file_sha256(path)}
    return _finish(ds, spec, quality or guess_quality(path.name), source)


def minari_root() -> Path:
    """Where Minari keeps local datasets: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def _minari_env(dataset_id: str) -> str:
    lowered = dataset_id.lower()
    if "halfcheetah" in lowered:
        return "2-halfcheetah"
    if "ant" in lowered.replace("antmaze", "maze"):
        return "4-ant"
    raise DatasetError(f"minari dataset {dataset_id!r}: cannot tell its task; pass env explicitly")


def _minari_episodes(path: Path) -> list[dict[str, np.ndarray]]:
    with open_hdf5(path) as f:
        names = sorted((k for k in f if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise DatasetError(f"{path}: no 'episode_<i>' groups; not a Minari HDF5 dataset")
        episodes = []
        for name in names:
            group = f[name]
            keys = ("observations", "actions", "rewards", "terminations", "truncations")
            missing = [k for k in keys if k not in group]
            if missing:
                raise DatasetError(f"{path}: group '{name}' lacks {missing}")
            episodes.append({k: np.asarray(group[k][()]) for k in keys})
    return episodes


def import_minari(
    dataset_id: str, root: str | os.PathLike[str] | None = None, env_name: str = "", quality: str = ""
) -> MultiAgentDataset:
    """Read the locally stored Minari dataset ``dataset_id`` (say ``mujoco/halfcheetah/medium-v0``)."""
    base = Path(root) if root is not None else minari_root()
    path = base / dataset_id / "data" / "main_data.hdf5"
    if not path.exists():
        raise DatasetError(f"minari dataset {dataset_id!r}: no {path.relative_to(base)} under {base}")
    episodes = _minari_episodes(path)
    for i, ep in enumerate(episodes):
        t = ep["actions"].shape[0]
        if ep["observations"].shape[0] != t + 1:
            raise DatasetError(
                f"{path}: episode_{i} has {ep['observations'].shape[0]} observations for {t} actions (expected {t + 1})"
            )
    cat = np.concatenate
    global_obs = cat([ep["observations"][:-1] for ep in episodes])
    obs, act, spec = split_single_agent(
        env_name or _minari_env(dataset_id), global_obs, cat([ep["actions"] for ep in episodes]), str(path)
    )
    terminals = cat([ep["terminations"].astype(bool) for ep in episodes])
    ds = MultiAgentDataset(
        observations=obs,
        actions=act,
        rewards=cat([ep["rewards"] for ep in episodes]).astype(np.float32),
        terminals=terminals,
        truncations=cat([_ends(ep) for ep in episodes]) & ~terminals,
        states=global_obs.astype(np.float32),
    )
    source = {"format": "minari", "id": dataset_id, "file_sha256": _file_sha256(path)}
    return _finish(ds, spec, quality or guess_quality(dataset_id), source)


def _ends(ep: dict[str, np.ndarray]) -> np.ndarray:
    """Minari episodes always end at their last step: truncated there unless terminated."""
    trunc = ep["truncations"].astype(bool).copy()
    trunc[-1] = True
    return trunc


def _load_npy(folder: Path, name: str) -> np.ndarray | None:
    path = folder / f"{name}.npy"
    if not path.exists():
        return None
    try:
        return np.asarray(np.load(path, allow_pickle=False))
    except ValueError as exc:
        raise DatasetError(f"{path}: not a plain numeric .npy array ({exc})") from exc


def _load_vault_arrays(folder: Path) -> dict[str, np.ndarray]:
    """The export's arrays, without the vault's leading batch axis (which must have size 1)."""
    arrays = {k: _load_npy(folder, k) for k in (*OG_MARL_KEYS, "legals", "states")}
    missing = [k for k in OG_MARL_KEYS if arrays[k] is None]
    if missing:
        raise DatasetError(f"{folder}: missing {[m + '.npy' for m in missing]}; an export needs {list(OG_MARL_KEYS)}")
    out = {k: v for k, v in arrays.items() if v is not None}
    if out["observations"].ndim == 4:
        batch = {k: v.shape[0] for k, v in out.items()}
        if set(batch.values()) != {1}:
            raise DatasetError(f"{folder}: a vault export needs a batch axis of size 1, got {batch}")
        out = {k: v[0] for k, v in out.items()}
    if out["observations"].ndim != 3:
        raise DatasetError(
            f"{folder}: array 'observations' expected (T, n_agents, obs_dim), got {out['observations'].shape}"
        )
    return out


def _team_flags(arr: np.ndarray) -> np.ndarray:
    """(N,) or (N, n_agents) episode flags -> (N,) bool: an episode ends when any agent's does."""
    return (arr.reshape(arr.shape[0], -1).any(axis=1) if arr.ndim > 1 else arr).astype(bool)


def import_og_marl(directory: str | os.PathLike[str], env_name: str = "", quality: str = "") -> MultiAgentDataset:
    """Read an OG-MARL vault exported as ``.npy`` arrays (see the module docstring)."""
    folder = Path(directory)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder of OG-MARL .npy arrays")
    arrays = _load_vault_arrays(folder)
    act, rew = arrays["actions"], arrays["rewards"]
    if rew.ndim == 2:
        if not np.allclose(rew, rew[:, :1]):
            raise DatasetError(f"{folder}: array 'rewards' differs between agents; COMAT needs a shared reward")
        rew = rew[:, 0]
    discrete = act.ndim == 2 and act.dtype.kind in "iu"
    legals, states = arrays.get("legals"), arrays.get("states")
    terminals = _team_flags(arrays["terminals"])
    ds = MultiAgentDataset(
        observations=arrays["observations"].astype(np.float32),
        actions=act.astype(np.int64) if discrete else act.astype(np.float32),
        rewards=rew.astype(np.float32),
        terminals=terminals,
        truncations=_team_flags(arrays["truncations"]) & ~terminals,
        legals=legals.astype(bool) if legals is not None and discrete else None,
        states=states.astype(np.float32) if states is not None else None,
    )
    spec = ds.env_spec().replace(name=env_name or folder.name)
    return _finish(ds, spec, quality or guess_quality(folder.name), {"format": "og-marl", "folder": folder.name})
