"""The Trajectory Transformer (jannerm/trajectory-transformer) loaded from a checkout beside the project, never
part of it, for the benchmarks that measure COMAT against it in the same run (``--tt-dir``)."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from comat_core.config import ModelConfig


def load(tt_dir: Path) -> tuple[Any, Any]:
    """Its ``GPT`` and ``beam_plan``. Its ``trajectory.utils`` package imports gym and mujoco_py for rendering;
    training and search need only its progress bars and array helpers, so that package's ``__init__`` is stood in
    for by its ``progress`` module."""
    sys.path.insert(0, str(tt_dir))
    if "trajectory.utils" not in sys.modules:
        spec = importlib.util.spec_from_file_location("trajectory.utils.progress",
                                                      tt_dir / "trajectory" / "utils" / "progress.py")
        assert spec is not None and spec.loader is not None
        progress = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(progress)
        utils = types.ModuleType("trajectory.utils")
        utils.__path__ = [str(tt_dir / "trajectory" / "utils")]  # its light submodules (arrays) still load
        utils.Progress, utils.Silent = progress.Progress, progress.Silent  # type: ignore[attr-defined]
        sys.modules["trajectory.utils"] = utils
    from trajectory.models.transformers import GPT  # type: ignore[import-not-found]
    from trajectory.search.core import beam_plan  # type: ignore[import-not-found]

    return GPT, beam_plan


def gpt(tt_dir: Path, config: ModelConfig, dropout: float) -> Any:
    """Its GPT at COMAT's size for one agent of ``config`` (its own action weight 5), every dropout ``dropout``."""
    gpt_cls, _ = load(tt_dir)
    return gpt_cls(SimpleNamespace(
        vocab_size=config.n_bins, transition_dim=config.transition_dim, block_size=config.block_size - 1,
        observation_dim=config.obs_dim, action_dim=config.act_dim, n_embd=config.n_embd, n_head=config.n_head,
        n_layer=config.n_layer, embd_pdrop=dropout, resid_pdrop=dropout, attn_pdrop=dropout, action_weight=5,
        reward_weight=1, value_weight=1,
    ))
