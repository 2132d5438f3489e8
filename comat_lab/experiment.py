"""The reproduction runner behind ``comat experiment``: the paper's grid, resumable, cell by cell.

A grid is environments x datasets (quality levels) x variants x training seeds. Each variant is a model
context and a planner mode (the paper's Section IV-D):

* ``COMAT``: cross-attention context, beam-search planning.
* ``COMAT-MLP``: the two-layer MLP context encoder (mean over neighbours), beam search.
* ``MAT``: no context at all, beam search.
* ``COMAT-BC``: the COMAT model of the same seed planned greedily (no search); it reuses that trained model, so
  it is never trained twice.
* ``BC-MLP``: the sanity baseline, a per-agent MLP from the current local observation to the action
  (:mod:`comat_core.training.bc_mlp`), trained on the same split and evaluated in-process through the same episode
  loop; it is not published to the registry.

For each cell the runner builds (or reuses) the dataset, trains (or reuses a finished run, resuming an
interrupted one), publishes the model to the registry as ``exp-<env>-<quality>-<variant>-s<seed>`` with its
training and evaluation metrics, evaluates it through the same episode loop as ``comat-eval`` (in-process by
default, or through a server), and rewrites ``results.json`` and ``results.md`` (a table shaped like the
paper's Tables I-III). ``state.json`` records every finished cell, so a rerun skips them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from comat_core.errors import ComatError
from comat_core.training.recipes import RECIPES

STATE_FILE = "state.json"
EVAL_SEED_BASE = 10_000
"""Evaluation episodes use environment seeds 10000, 10001, ...: never a seed a dataset episode was reset with."""


@dataclass(frozen=True)
class Variant:
    """One column of Table II: how the model is built and how it plans."""

    name: str
    context: str
    """ModelConfig.context: attention, mlp or none."""
    mode: str
    """PlannerConfig.mode: beam or greedy."""


VARIANTS: dict[str, Variant] = {
    "COMAT": Variant("COMAT", "attention", "beam"),
    "COMAT-MLP": Variant("COMAT-MLP", "mlp", "beam"),
    "MAT": Variant("MAT", "none", "beam"),
    "COMAT-BC": Variant("COMAT-BC", "attention", "greedy"),
    "BC-MLP": Variant("BC-MLP", "bc-mlp", "greedy"),
}


@dataclass(frozen=True)
class Scale:
    """Every size of an experiment: data, model, training, evaluation and the default grid."""

    name: str
    envs: tuple[str, ...]
    qualities: tuple[str, ...]
    variants: tuple[str, ...]
    seeds: tuple[int, ...]
    dataset_episodes: int
    model: dict[str, Any]
    """ModelConfig overrides (n_embd, n_layer, n_head, n_bins, context_len, horizon, dropout)."""
    train: dict[str, Any]
    """TrainConfig overrides (batch_size, max_steps or epochs, ...)."""
    eval_episodes: int
    eval_max_steps: int | None
    """Cap on evaluation episode length (None: the task's own limit)."""
    planner: dict[str, Any]
    """Planner overrides for the beam variants (beam_width, horizon, n_expand)."""
    notes: tuple[str, ...] = ()
    """How this scale departs from the paper's protocol (printed with the results)."""
    bc_mlp: dict[str, Any] = field(default_factory=dict)
    """BCConfig overrides of the BC-MLP baseline (hidden, layers, max_steps, shared, ...)."""
    dataset_batch: int = 0
    """SMAX only: build the datasets this many battles at a time in one jitted, vmapped loop (0: one by one)."""

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


PAPER_MODEL = dict(n_embd=128, n_layer=4, n_head=4, n_bins=100, context_len=5, horizon=3, dropout=0.1)
PRESETS: dict[str, Scale] = {
    "tiny": Scale(
        "tiny", ("2-halfcheetah",), ("medium",), ("COMAT", "MAT", "COMAT-BC", "BC-MLP"), (0,), dataset_episodes=2,
        model=dict(n_embd=16, n_layer=1, n_head=2, n_bins=11, context_len=2, horizon=1, dropout=0.0),
        train=dict(batch_size=8, max_steps=4, eval_every=4, checkpoint_every=4, eval_batches=1),
        eval_episodes=1, eval_max_steps=8, planner=dict(beam_width=4, horizon=1, n_expand=2),
        notes=("tiny: a smoke test of the machinery, not a result",), bc_mlp=dict(hidden=16, max_steps=20),
    ),
    "cpu": Scale(
        "cpu", ("2-halfcheetah",), ("medium", "expert"), ("COMAT", "COMAT-MLP", "MAT", "COMAT-BC", "BC-MLP"), (0, 1),
        dataset_episodes=1000, model=dict(RECIPES["cpu"].model),
        train={k: v for k, v in RECIPES["cpu"].train.items() if k != "snapshot_every"},
        eval_episodes=4, eval_max_steps=None, planner=dict(beam_width=16, horizon=2, n_expand=2),
        notes=(
            "the CPU recipe (comat train --preset cpu, docs/training.md): n_embd 64, 2 layers, T_p 3, T_h 2, "
            "no dropout, 4,500 steps of 64 windows (paper: 128 x 4, T_p 5, T_h 3, 50 epochs of 256)",
            "evaluation: 2 training seeds x 4 full episodes (paper: 3 x 32)",
            "planner: beam 16, horizon 2 (paper: beam 64, horizon 3)",
            "about half an hour of training per cell on 2 cores",
        ),
    ),
    "smax-cpu": Scale(
        "smax-cpu", ("3m", "5m_vs_6m"), ("good", "medium"), ("COMAT", "MAT", "COMAT-BC", "BC-MLP"), (0, 1),
        dataset_episodes=10_000, dataset_batch=256,
        model=dict(n_embd=64, n_layer=2, n_head=4, context_len=1, horizon=1, dropout=0.0),
        train=dict(batch_size=32, learning_rate=1e-3, max_steps=1500, val_fraction=0.05, precision="fp32",
                   eval_every=250, checkpoint_every=250, action_weight=20.0),
        eval_episodes=32, eval_max_steps=None, planner=dict(beam_width=8, horizon=1, n_expand=2),
        notes=(
            "Table III's shape on SMAX 5m_vs_6m (the SMAC stand-in) and on 3m, the easy map whose shipped team "
            "wins 93% of its battles; levels from the shipped MAPPO teams (docs/datasets.md)",
            "n_embd 64, 2 layers, T_p 1, T_h 1 (paper: 128 x 4, T_p 5, T_h 3): a 5m_vs_6m step is 88 tokens per "
            "agent once the constant observation columns are dropped (143 with them), a 3m step 48",
            "1,500 steps of 32 windows: on one core about an hour per 5m_vs_6m sequence-model cell, 10 minutes "
            "per 3m one",
            "evaluation: 2 training seeds x 32 battles with legal-action masks; planner beam 8, horizon 1",
            "datasets of 10,000 battles (5m_vs_6m about 185,000 steps, 3m 142,000; OG-MARL's are larger still), "
            "built 256 at a time",
            "BC-MLP: one MLP shared by a team's marines, with a one-hot agent index (parameter sharing)",
            "the action token weighted 20 in the loss: it is 1 of a step's 88 tokens (paper: every token 1)",
        ),
        bc_mlp=dict(max_steps=6000, shared=True),
    ),
    "full": Scale(
        "full", ("2-halfcheetah", "4-ant"), ("expert", "medium", "medium-replay", "medium-expert"),
        ("COMAT", "COMAT-MLP", "COMAT-BC", "MAT"), (0, 1, 2), dataset_episodes=1000, model=dict(PAPER_MODEL),
        train=dict(batch_size=256, epochs=50.0, eval_every=2000, checkpoint_every=2000),
        eval_episodes=32, eval_max_steps=None, planner=dict(beam_width=64, horizon=3, n_expand=2),
        notes=("the paper's protocol: 3 training seeds x 32 full episodes; meant for a GPU (--device cuda)",),
    ),
}


@dataclass(frozen=True)
class Cell:
    """One (environment, quality, variant, training seed) of the grid."""

    env: str
    quality: str
    variant: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.env}/{self.quality}/{self.variant}/s{self.seed}"

    @property
    def model_name(self) -> str:
        return f"exp-{self.env}-{self.quality}-{self.variant}-s{self.seed}"


def grid(scale: Scale) -> list[Cell]:
    """Every cell, trained variants of a seed before the ones that reuse their model (COMAT before COMAT-BC)."""
    for v in scale.variants:
        if v not in VARIANTS:
            raise ComatError(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    order = sorted(scale.variants, key=lambda v: (VARIANTS[v].mode != "beam", list(VARIANTS).index(v)))
    return [Cell(e, q, v, s) for e in scale.envs for q in scale.qualities for s in scale.seeds for v in order]


@dataclass
class Options:
    """How to run, not what: where evaluation goes, device, threads, progress output."""

    transport: str = "local"
    url: str = ""
    target: str = ""
    device: str = "cpu"
    workers: int | None = None
    """In-process evaluation: search threads of the planner (``comat-eval --workers``; None: its default)."""
    progress: bool = True
    log: Callable[[str], None] = print


@dataclass
class State:
    """What is finished, persisted in ``state.json`` after every phase."""

    scale: dict[str, Any]
    datasets: dict[str, dict[str, Any]] = field(default_factory=dict)
    trained: dict[str, dict[str, Any]] = field(default_factory=dict)
    cells: dict[str, dict[str, Any]] = field(default_factory=dict)
    started_at: float = field(default_factory=time.time)

    @classmethod
    def load_or_new(cls, path: Path, scale: Scale) -> State:
        if not path.exists():
            return cls(scale.to_dict())
        data = json.loads(path.read_text())
        saved, now = data.get("scale", {}), scale.to_dict()
        changed = sorted(k for k in set(saved) | set(now) if k not in ("notes",) and saved.get(k) != now.get(k))
        if changed:
            raise ComatError(f"{path} was written with other settings ({', '.join(changed)} differ); "
                             "use another --out, or the same settings to resume")
        return cls(**data)

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.__dict__, indent=2, sort_keys=True) + "\n")
        tmp.replace(path)


class Experiment:
    """Runs a grid into ``out_dir`` (datasets/, runs/, state.json, results.json, results.md)."""

    def __init__(self, out_dir: str | Path, scale: Scale, options: Options | None = None, registry: Any = None):
        from comat_core.registry import open_registry

        self.out = Path(out_dir)
        self.scale, self.options = scale, options or Options()
        self.registry = registry if registry is not None else open_registry()
        self.out.mkdir(parents=True, exist_ok=True)
        self.state = State.load_or_new(self.out / STATE_FILE, scale)
        self.cells = grid(scale)

    # -------------------------------------------------------------------------------------------- phases

    def dataset(self, env: str, quality: str) -> Any:
        """The cell's dataset, built once (deterministically, seed 0) and cached under datasets/."""
        from comat_core.data.build import build_dataset
        from comat_core.data.dataset import MultiAgentDataset

        path = self.out / "datasets" / f"{env}-{quality}-{self.scale.dataset_episodes}ep.h5"
        if path.exists():
            return MultiAgentDataset.load(path)
        self.options.log(f"building dataset {env} {quality}: {self.scale.dataset_episodes} episodes")
        start = time.perf_counter()
        ds = build_dataset(env, quality, self.scale.dataset_episodes, seed=0, batch=self.scale.dataset_batch)
        path.parent.mkdir(parents=True, exist_ok=True)
        digest = ds.save(path)
        self.state.datasets[f"{env}/{quality}"] = {
            "path": str(path.relative_to(self.out)), "sha256": digest, "transitions": ds.n_steps,
            "build_s": time.perf_counter() - start, **behaviour_reference(ds, self.scale.eval_max_steps),
        }
        self._save()
        return ds

    def trained(self, cell: Cell, dataset: Any) -> tuple[Path, dict[str, Any]]:
        """The run directory of the cell's model; a finished run is reused, an interrupted one resumed."""
        from comat_core.config import ModelConfig, TrainConfig
        from comat_core.training.train import train

        context = VARIANTS[cell.variant].context
        key = f"{cell.env}/{cell.quality}/{context}/s{cell.seed}"
        run_dir = self.out / "runs" / f"{cell.env}-{cell.quality}-{context}-s{cell.seed}"
        if key in self.state.trained and (run_dir / "manifest.json").exists():
            return run_dir, self.state.trained[key]
        model_cfg = ModelConfig.for_env(dataset.env_spec(), **{**self.scale.model, "context": context})
        train_cfg = TrainConfig(**{**self.scale.train, "seed": cell.seed, "device": self.options.device})
        self.options.log(f"training {context} seed {cell.seed} ({train_cfg.max_steps or train_cfg.epochs} "
                         f"{'steps' if train_cfg.max_steps else 'epochs'})")
        start = time.perf_counter()
        result = train(dataset, model_cfg, train_cfg, run_dir, progress=self.options.progress, resume=True)
        info = {"run_dir": str(run_dir.relative_to(self.out)), "train_s": time.perf_counter() - start,
                **{k: float(v) for k, v in result.metrics.items()}}
        self.state.trained[key] = info
        self._save()
        return run_dir, info

    def evaluate(self, cell: Cell, ref: str) -> dict[str, Any]:
        """Play the scale's evaluation episodes with the published model, through the chosen transport."""
        from comat_eval.evaluate import evaluate
        from comat_eval.transports import open_transport

        planner = {**self.scale.planner, "mode": VARIANTS[cell.variant].mode}
        seeds = [EVAL_SEED_BASE + k for k in range(self.scale.eval_episodes)]
        o = self.options
        with open_transport(o.transport, ref, planner, url=o.url, target=o.target, device=o.device,
                            workers=o.workers) as transport:
            return evaluate(transport, cell.env, seeds, max_steps=self.scale.eval_max_steps, progress=o.progress)

    def trained_bc_mlp(self, cell: Cell, dataset: Any) -> tuple[Path, dict[str, Any]]:
        """The BC-MLP baseline of the cell's seed, on the same split as the sequence models (reused when done)."""
        from comat_core.config import BCConfig
        from comat_core.planning.bc_policy import is_bc_mlp
        from comat_core.training.bc_mlp import train_bc_mlp

        key = f"{cell.env}/{cell.quality}/bc-mlp/s{cell.seed}"
        run_dir = self.out / "runs" / f"{cell.env}-{cell.quality}-bc-mlp-s{cell.seed}"
        if key in self.state.trained and is_bc_mlp(run_dir):
            return run_dir, self.state.trained[key]
        val = float(self.scale.train.get("val_fraction", 0.1))
        config = BCConfig(**{**self.scale.bc_mlp, "seed": cell.seed, "val_fraction": val})
        self.options.log(f"training BC-MLP seed {cell.seed} ({config.max_steps} steps)")
        start = time.perf_counter()
        result = train_bc_mlp(dataset, config, run_dir, progress=self.options.progress)
        info = {"run_dir": str(run_dir.relative_to(self.out)), "train_s": time.perf_counter() - start,
                **{k: float(v) for k, v in result.metrics.items()}}
        self.state.trained[key] = info
        self._save()
        return run_dir, info

    def run_bc_mlp_cell(self, cell: Cell, dataset: Any) -> dict[str, Any]:
        from comat_eval.evaluate import evaluate
        from comat_eval.transports import LocalTransport

        run_dir, trained = self.trained_bc_mlp(cell, dataset)
        seeds = [EVAL_SEED_BASE + k for k in range(self.scale.eval_episodes)]
        start = time.perf_counter()
        with LocalTransport(str(run_dir)) as transport:
            result = evaluate(transport, cell.env, seeds, max_steps=self.scale.eval_max_steps,
                              progress=self.options.progress)
        return {"model": str(run_dir.relative_to(self.out)), "val_loss": trained.get("val_loss"),
                "train_loss": trained.get("train_loss"), "train_s": trained.get("train_s"),
                "eval_s": time.perf_counter() - start, "eval": result}

    def run_cell(self, cell: Cell) -> dict[str, Any]:
        """Dataset, training, publishing, evaluation and metrics of one cell."""
        dataset = self.dataset(cell.env, cell.quality)
        if cell.variant == "BC-MLP":
            return self.run_bc_mlp_cell(cell, dataset)
        run_dir, trained = self.trained(cell, dataset)
        version = self.registry.publish(run_dir, cell.model_name,
                                        tags={"experiment": self.out.name, "variant": cell.variant})
        start = time.perf_counter()
        result = self.evaluate(cell, version.ref)
        eval_s = time.perf_counter() - start
        metrics = {"eval_return_mean": result["return_mean"], "eval_return_std": result["return_std"],
                   "eval_episodes": float(result["n_episodes"]), "eval_max_steps": float(result["max_steps"])}
        if result["normalized_mean"] is not None:
            metrics.update(eval_normalized_mean=result["normalized_mean"], eval_normalized_std=result["normalized_std"])
        if result["win_rate"] is not None:
            metrics["eval_win_rate"] = result["win_rate"]
        if result.get("smac_return_mean") is not None:
            metrics["eval_smac_return_mean"] = result["smac_return_mean"]
        self.registry.add_metrics(version.ref, metrics)
        return {"model": version.ref, "val_loss": trained.get("val_loss"), "train_loss": trained.get("train_loss"),
                "train_s": trained.get("train_s"), "eval_s": eval_s, "eval": result}

    def run(self) -> dict[str, Any]:
        """Every unfinished cell in order; results are rewritten after each. Returns the results document."""
        todo = [c for c in self.cells if c.key not in self.state.cells]
        self.options.log(f"experiment {self.out} (scale {self.scale.name}): {len(self.cells)} cells, "
                         f"{len(self.cells) - len(todo)} already done")
        for i, cell in enumerate(todo):
            self.options.log(f"[{len(self.cells) - len(todo) + i + 1}/{len(self.cells)}] {cell.key}")
            self.state.cells[cell.key] = {**self.run_cell(cell), "finished_at": time.time()}
            self._save()
            self.write_results()
        return self.write_results()

    # -------------------------------------------------------------------------------------------- output

    def _save(self) -> None:
        self.state.save(self.out / STATE_FILE)

    def write_results(self) -> dict[str, Any]:
        """Rewrite results.json and results.md from the state."""
        doc = results_document(self.scale, self.cells, self.state)
        (self.out / "results.json").write_text(json.dumps(doc, indent=2) + "\n")
        (self.out / "results.md").write_text(render_markdown(doc))
        return doc


def behaviour_reference(dataset: Any, max_steps: int | None) -> dict[str, float]:
    """The behaviour policy's return in the dataset, scored like the evaluation episodes.

    With ``max_steps`` each dataset episode is cut to its first ``max_steps`` steps, and its normalized score
    scales that return to the episode's length, as :mod:`comat_eval.evaluate` scores capped episodes.
    """
    from comat_core.envs.scores import has_references, normalized_score

    starts, ends = dataset.episode_bounds()
    full = dataset.episode_returns()
    out = {"behaviour_return_mean": float(full.mean()), "behaviour_return_std": float(full.std())}
    cut = [(s, min(e, s + max_steps) if max_steps else e, e - s) for s, e in zip(starts, ends, strict=True)]
    first = np.array([dataset.rewards[s:c].sum() for s, c, _ in cut], dtype=np.float64)
    if max_steps is not None:
        out.update(behaviour_capped_mean=float(first.mean()), behaviour_capped_std=float(first.std()))
    env = dataset.metadata.get("env", "")
    if "win_rate" in dataset.metadata:
        out["behaviour_win_rate"] = float(dataset.metadata["win_rate"])
    if has_references(env):
        scores = [normalized_score(env, r * n / (c - s)) for r, (s, c, n) in zip(first, cut, strict=True)]
        out.update(behaviour_normalized_mean=float(np.mean(scores)), behaviour_normalized_std=float(np.std(scores)))
    return out


def _mean_std(values: Sequence[float]) -> dict[str, float] | None:
    if not values:
        return None
    arr = np.asarray(values, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std()), "n": int(arr.size)}


def results_document(scale: Scale, cells: list[Cell], state: State) -> dict[str, Any]:
    """Per (env, quality, variant): mean ± std over training seeds of each seed's mean over its episodes."""
    table: dict[str, dict[str, Any]] = {}
    for env, quality in dict.fromkeys((c.env, c.quality) for c in cells):
        row: dict[str, Any] = {"dataset": state.datasets.get(f"{env}/{quality}")}
        for variant in scale.variants:
            done = [state.cells[c.key] for c in cells
                    if (c.env, c.quality, c.variant) == (env, quality, variant) and c.key in state.cells]
            evals = [d["eval"] for d in done]
            row[variant] = {
                "seeds": len(done),
                "return": _mean_std([e["return_mean"] for e in evals]),
                "normalized": _mean_std([e["normalized_mean"] for e in evals if e["normalized_mean"] is not None]),
                "win_rate": _mean_std([e["win_rate"] for e in evals if e["win_rate"] is not None]),
                "smac_return": _mean_std([e["smac_return_mean"] for e in evals
                                          if e.get("smac_return_mean") is not None]),
                "latency_p50_ms": _mean_std([e["latency_ms"]["p50"] for e in evals]),
            }
        table[f"{env}/{quality}"] = row
    phases = {"dataset_s": sum(d.get("build_s", 0.0) for d in state.datasets.values()),
              "train_s": sum(t.get("train_s", 0.0) for t in state.trained.values()),
              "eval_s": sum(c.get("eval_s", 0.0) for c in state.cells.values())}
    return {"scale": scale.to_dict(), "complete": all(c.key in state.cells for c in cells),
            "cells_done": len(state.cells), "cells_total": len(cells), "table": table, "phases_s": phases,
            "cells": state.cells, "trained": state.trained}


def _fmt(stat: dict[str, float] | None, digits: int = 1) -> str:
    return "-" if stat is None else f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _fmt_return(stat: dict[str, float] | None) -> str:
    """A return: two decimals below 10 (SMAX returns are fractions of the enemy's health), one above."""
    return _fmt(stat, 2 if stat is not None and abs(stat["mean"]) < 10 else 1)


def render_markdown(doc: dict[str, Any]) -> str:
    """The results as Markdown: the Table I-III shape (rows env/dataset, columns variants), then details."""
    scale, variants = doc["scale"], doc["scale"]["variants"]
    status = "complete" if doc["complete"] else f"PARTIAL: {doc['cells_done']} of {doc['cells_total']} cells"
    lines = [f"# comat experiment, scale `{scale['name']}` ({status})", "",
             "Normalized score (D4RL references), mean ± std over training seeds of each seed's mean over its "
             "evaluation episodes; the return (same statistics) below it. Behaviour: the dataset's own episodes.", "",
             "| Task | Dataset | Behaviour | " + " | ".join(variants) + " |",
             "|---|---|---|" + "---|" * len(variants)]
    for key, row in doc["table"].items():
        env, quality = key.split("/")
        lines.append(f"| {env} | {quality} | {_behaviour_cell(row['dataset'])} | "
                     + " | ".join(_variant_cell(row[v]) for v in variants) + " |")
    lines += ["", "Settings of this scale (departures from the paper):", ""]
    lines += [f"- {n}" for n in scale.get("notes", [])]
    phases = doc["phases_s"]
    lines += ["", f"Wall time: datasets {phases['dataset_s']:.0f} s, training {phases['train_s']:.0f} s, "
              f"evaluation {phases['eval_s']:.0f} s.", "", "| cell | model | val loss | return | normalized | "
              "p50 ms / agent decision | train s | eval s |", "|---|---|---|---|---|---|---|---|"]
    for key, cell in doc["cells"].items():
        e = cell["eval"]
        norm = "-" if e["normalized_mean"] is None else f"{e['normalized_mean']:.1f} ± {e['normalized_std']:.1f}"
        val = "-" if cell.get("val_loss") is None else f"{cell['val_loss']:.3f}"
        lines.append(f"| {key} | `{cell['model']}` | {val} | {e['return_mean']:.1f} ± {e['return_std']:.1f} | "
                     f"{norm} | {e['latency_ms']['p50']:.1f} | {cell.get('train_s') or 0:.0f} | {cell['eval_s']:.0f} |")
    return "\n".join(lines) + "\n"


def _variant_cell(stat: dict[str, Any]) -> str:
    if not stat["seeds"]:
        return "(pending)"
    out = f"**{_fmt(stat['normalized'])}**<br>{_fmt_return(stat['return'])}"
    if stat["win_rate"] is not None:
        out += f"<br>win {_fmt(stat['win_rate'], 2)}"
    if stat.get("smac_return") is not None:
        out += f"<br>SMAC scale {_fmt(stat['smac_return'], 2)}"
    return out + ("" if stat["seeds"] > 1 else " (1 seed)")


def _behaviour_cell(ds: dict[str, Any] | None) -> str:
    """The behaviour policy's score ± std over the dataset's episodes (not over seeds), then its return."""
    if ds is None:
        return "-"
    norm = ""
    if "behaviour_normalized_mean" in ds:
        norm = f"**{ds['behaviour_normalized_mean']:.1f} ± {ds['behaviour_normalized_std']:.1f}**<br>"
    win = f"<br>win {ds['behaviour_win_rate']:.2f}" if "behaviour_win_rate" in ds else ""
    if "behaviour_capped_mean" in ds:
        return norm + f"{ds['behaviour_capped_mean']:.1f} ± {ds['behaviour_capped_std']:.1f}" + win
    return norm + _fmt_return({"mean": ds["behaviour_return_mean"], "std": ds["behaviour_return_std"]}) + win


def scale_with(preset: str, **overrides: Any) -> Scale:
    """A preset with some fields replaced (None values are ignored); records the change in its notes."""
    if preset not in PRESETS:
        raise ComatError(f"unknown scale {preset!r}; known: {', '.join(PRESETS)}")
    scale = PRESETS[preset]
    given = {k: v for k, v in overrides.items() if v is not None}
    if not given:
        return scale
    notes = (*scale.notes, *(f"overridden: {k} = {v}" for k, v in sorted(given.items())))
    return replace(scale, **given, notes=notes)
