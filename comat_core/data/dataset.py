"""The MultiAgentDataset: time-major arrays of a team's transitions, one HDF5 file per dataset.

Layout (agents stacked in agent order, as OG-MARL's vaults do)::

    observations  float32 (N, n_agents, obs_dim)
    actions       float32 (N, n_agents, act_dim)  or int64 (N, n_agents) for discrete actions
    rewards       float32 (N,)                    shared by the team
    terminals     bool    (N,)
    truncations   bool    (N,)
    legals        bool    (N, n_agents, n_actions)  optional, discrete actions only
    states        float32 (N, state_dim)            optional

The file attribute ``metadata`` is a JSON object (env name, quality, behaviour policy and its return, library
versions, seed, sha256 of the arrays). An episode ends at every step where ``terminals | truncations``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comat_core.config import EnvSpec
from comat_core.errors import DatasetError

REQUIRED = ("observations", "actions", "rewards", "terminals", "truncations")
OPTIONAL = ("legals", "states")
FORMAT = "comat.multi_agent_dataset/1"


@contextlib.contextmanager
def open_hdf5(path: Path, what: str = "file") -> Iterator[Any]:
    """``path`` open for reading (an ``h5py.File``); DatasetError when there is no such ``what`` or it is not
    HDF5."""
    import h5py

    if not path.exists():
        raise DatasetError(f"{path}: no such {what}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file ({exc})") from exc
    with f:
        yield f


def read_arrays(f: Any, path: Path, required: Sequence[str], optional: Sequence[str] = (), *, kind: str = "",
                hint: str = "") -> dict[str, np.ndarray]:
    """The ``required`` arrays of the open HDF5 file ``f`` and those of ``optional`` it holds; DatasetError naming
    the missing ones (``kind``: whose arrays they are, ``hint``: what such a file holds)."""
    missing = [name for name in required if name not in f]
    if missing:
        raise DatasetError(f"{path}: missing {kind + ' ' if kind else ''}array(s) {missing}; {hint}")
    return {name: np.asarray(f[name][()]) for name in (*required, *optional) if name in f}


def library_versions() -> dict[str, str]:
    """Versions of the libraries whose behaviour a dataset or artifact depends on (installed ones only)."""
    import platform
    from importlib import metadata

    import comat_core

    versions = {"comat": comat_core.__version__, "python": platform.python_version()}
    for dist in (
        "numpy",
        "torch",
        "h5py",
        "safetensors",
        "mujoco",
        "gymnasium",
        "gymnasium-robotics",
        "jax",
        "jaxmarl",
    ):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return versions


@dataclass
class MultiAgentDataset:
    """A team's offline transitions. Construct with arrays; ``validate`` runs on construction."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    truncations: np.ndarray
    legals: np.ndarray | None = None
    states: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ shape checks
    @property
    def n_steps(self) -> int:
        return int(self.observations.shape[0])

    @property
    def n_agents(self) -> int:
        return int(self.observations.shape[1])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[2])

    @property
    def discrete(self) -> bool:
        return self.actions.ndim == 2

    @property
    def act_dim(self) -> int:
        return 1 if self.discrete else int(self.actions.shape[2])

    def validate(self, source: str = "dataset") -> None:
        """Check dtypes and shapes; raise :class:`DatasetError` naming the array, the expected and the actual."""

        def fail(name: str, expected: str, got: Any) -> None:
            raise DatasetError(f"{source}: array '{name}' expected {expected}, got {got}")

        obs = self.observations
        if obs.ndim != 3:
            fail("observations", "shape (N, n_agents, obs_dim)", f"shape {obs.shape}")
        if obs.dtype.kind != "f":
            fail("observations", "a float array", f"dtype {obs.dtype}")
        n, a = obs.shape[:2]
        if n == 0 or a == 0 or obs.shape[2] == 0:
            fail("observations", "a non-empty array", f"shape {obs.shape}")
        self._validate_actions(fail, n, a)
        for name in ("rewards", "terminals", "truncations"):
            arr = getattr(self, name)
            if arr.shape != (n,):
                fail(name, f"shape ({n},)", f"shape {arr.shape}")
        if self.rewards.dtype.kind != "f":
            fail("rewards", "a float array", f"dtype {self.rewards.dtype}")
        for name in ("terminals", "truncations"):
            if getattr(self, name).dtype != np.bool_:
                fail(name, "a bool array", f"dtype {getattr(self, name).dtype}")
        for name in ("observations", "rewards") + (() if self.discrete else ("actions",)):
            if not np.isfinite(getattr(self, name)).all():
                fail(name, "finite values", "NaN or infinity")
        self._validate_optional(fail, n, a)

    def _validate_optional(self, fail: Any, n: int, a: int) -> None:
        act = self.actions
        if self.legals is not None:
            if not self.discrete:
                fail("legals", "no legal-action mask for continuous actions", f"shape {self.legals.shape}")
            if self.legals.ndim != 3 or self.legals.shape[:2] != (n, a):
                fail("legals", f"shape ({n}, {a}, n_actions)", f"shape {self.legals.shape}")
            if self.legals.dtype != np.bool_:
                fail("legals", "a bool array", f"dtype {self.legals.dtype}")
            if int(act.max()) >= self.legals.shape[2]:
                fail("actions", f"indices below n_actions={self.legals.shape[2]}", f"maximum {int(act.max())}")
        if self.states is not None and (self.states.ndim != 2 or self.states.shape[0] != n):
            fail("states", f"shape ({n}, state_dim)", f"shape {self.states.shape}")

    def _validate_actions(self, fail: Any, n: int, a: int) -> None:
        act = self.actions
        if act.ndim == 2:
            if act.shape != (n, a):
                fail("actions", f"shape ({n}, {a}) for discrete actions", f"shape {act.shape}")
            if act.dtype.kind not in "iu":
                fail("actions", "an integer array for (N, n_agents) discrete actions", f"dtype {act.dtype}")
            if act.min() < 0:
                fail("actions", "non-negative discrete action indices", f"minimum {act.min()}")
        elif act.ndim == 3:
            if act.shape[:2] != (n, a):
                fail("actions", f"shape ({n}, {a}, act_dim)", f"shape {act.shape}")
            if act.dtype.kind != "f":
                fail("actions", "a float array for continuous actions", f"dtype {act.dtype}")
        else:
            fail("actions", f"shape ({n}, {a}, act_dim) or ({n}, {a})", f"shape {act.shape}")

    # ------------------------------------------------------------------ episodes
    def episode_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Start (inclusive) and end (exclusive) index of every episode.

        An episode ends where ``terminals | truncations``; trailing steps without an end flag form a last,
        unfinished episode.
        """
        done = np.flatnonzero(self.terminals | self.truncations)
        ends = done + 1
        if ends.size == 0 or ends[-1] != self.n_steps:
            ends = np.append(ends, self.n_steps)
        starts = np.concatenate([[0], ends[:-1]])
        return starts.astype(np.int64), ends.astype(np.int64)

    def episode_returns(self) -> np.ndarray:
        starts, ends = self.episode_bounds()
        csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        return csum[ends] - csum[starts]

    def values(self, target: str = "sum", discount: float = 1.0) -> np.ndarray:
        """The value column a model is trained on, float32 (N,): ``target`` 'sum' is :meth:`reward_to_go`
        (r_t included); 'discounted' the Trajectory Transformer's V_t = sum_{k>=1} discount^(k-1) r_{t+k}, the
        same sum from the next step on (0 at an episode's last step)."""
        rtg = self.reward_to_go(discount)
        if target == "sum":
            return rtg
        if target != "discounted":
            raise ValueError(f"value target must be 'sum' or 'discounted', got {target!r}")
        out = np.zeros_like(rtg)
        out[:-1] = rtg[1:]
        _, ends = self.episode_bounds()
        out[ends - 1] = 0.0  # nothing follows an episode's last step
        return out

    def reward_to_go(self, discount: float = 1.0) -> np.ndarray:
        """R_t = sum_{t' >= t} discount^(t'-t) r_t' within each episode, float32 (N,)."""
        rtg = np.zeros(self.n_steps, dtype=np.float64)
        starts, ends = self.episode_bounds()
        r = self.rewards.astype(np.float64)
        for s, e in zip(starts, ends, strict=True):
            acc = 0.0
            for t in range(e - 1, s - 1, -1):
                acc = r[t] + discount * acc
                rtg[t] = acc
        return rtg.astype(np.float32)

    def env_spec(self) -> EnvSpec:
        """The environment spec the metadata records, or one inferred from the arrays."""
        meta = self.metadata.get("env_spec")
        if meta:
            return EnvSpec.from_dict(meta)
        n_actions = int(self.legals.shape[2]) if self.legals is not None else int(self.actions.max()) + 1
        return EnvSpec(
            name=str(self.metadata.get("env", "unknown")),
            n_agents=self.n_agents,
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            action_kind="discrete" if self.discrete else "continuous",
            n_actions=n_actions if self.discrete else 0,
        )

    # ------------------------------------------------------------------ hashing and files
    def arrays(self) -> dict[str, np.ndarray]:
        out = {name: getattr(self, name) for name in REQUIRED}
        for name in OPTIONAL:
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    def sha256(self) -> str:
        """Content hash of the arrays (names, dtypes, shapes and bytes), independent of the file."""
        h = hashlib.sha256()
        for name, arr in sorted(self.arrays().items()):
            arr = np.ascontiguousarray(arr)
            h.update(f"{name}|{arr.dtype.str}|{arr.shape}|".encode())
            h.update(arr.tobytes())
        return h.hexdigest()

    def save(self, path: str | os.PathLike[str]) -> str:
        """Write the dataset as HDF5 (atomically: temporary file, then rename); returns the sha256."""
        import h5py

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        digest = self.sha256()
        meta = dict(self.metadata)
        meta.setdefault("format", FORMAT)
        meta["sha256"] = digest
        meta.setdefault("versions", library_versions())
        tmp = path.with_name(path.name + ".tmp")
        with h5py.File(tmp, "w") as f:
            for name, arr in self.arrays().items():
                f.create_dataset(name, data=arr, compression="gzip", compression_opts=4, shuffle=True)
            f.attrs["metadata"] = json.dumps(meta, sort_keys=True)
        os.replace(tmp, path)
        self.metadata = meta
        return digest

    @classmethod
    def load(cls, path: str | os.PathLike[str], verify: bool = True) -> MultiAgentDataset:
        """Read and validate a dataset file; with ``verify`` the recorded sha256 must match the arrays."""
        path = Path(path)
        with open_hdf5(path, "dataset file") as f:
            arrays = read_arrays(f, path, REQUIRED, OPTIONAL, hint=f"a dataset needs {list(REQUIRED)}")
            try:
                meta = json.loads(f.attrs.get("metadata", "{}"))
            except (TypeError, json.JSONDecodeError) as exc:
                raise DatasetError(f"{path}: attribute 'metadata' is not valid JSON ({exc})") from exc
        if not isinstance(meta, dict):
            raise DatasetError(f"{path}: attribute 'metadata' must be a JSON object")
        try:
            ds = cls(**arrays, metadata=meta)
        except DatasetError as exc:
            raise DatasetError(str(exc).replace("dataset:", f"{path}:", 1)) from None
        if verify and "sha256" in meta and meta["sha256"] != ds.sha256():
            raise DatasetError(f"{path}: arrays do not match the recorded sha256 {meta['sha256'][:12]}...")
        return ds

    def card(self) -> dict[str, Any]:
        """A summary for people: shapes, episodes, return distribution, quality, hash."""
        returns = self.episode_returns()
        starts, ends = self.episode_bounds()
        return {
            "env": self.metadata.get("env", "unknown"),
            "quality": self.metadata.get("quality", "unknown"),
            "n_agents": self.n_agents,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "action_kind": "discrete" if self.discrete else "continuous",
            "transitions": self.n_steps,
            "episodes": len(starts),
            "episode_length_mean": float(np.mean(ends - starts)),
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
            "return_min": float(returns.min()),
            "return_max": float(returns.max()),
            "sha256": self.sha256(),
        }
