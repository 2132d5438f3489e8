"""Named training recipes: model and training settings that ``comat train --preset NAME`` starts from.

``paper`` is the paper's (n_embd 128, 4 layers, T_p 5, T_h 3, dropout 0.1, 50 epochs of 256 windows): a GPU's
worth of compute. ``cpu`` is the recipe measured to drive 2-halfcheetah over full episodes after about half an
hour on 2 CPU cores (docs/training.md has its figures and the levers behind each setting). Flags given on the
command line override the preset's values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Recipe:
    name: str
    model: dict[str, Any] = field(default_factory=dict)
    """ModelConfig overrides."""
    train: dict[str, Any] = field(default_factory=dict)
    """TrainConfig overrides."""
    summary: str = ""


RECIPES: dict[str, Recipe] = {
    "paper": Recipe("paper", summary="the paper's settings (the ModelConfig and TrainConfig defaults)"),
    "cpu": Recipe(
        "cpu",
        model=dict(n_embd=64, n_layer=2, n_head=4, context_len=3, horizon=2, dropout=0.0),
        train=dict(batch_size=64, learning_rate=1e-3, max_steps=4500, action_weight=10.0, short_history=0.25,
                   start_fraction=0.15, start_steps=50, val_fraction=0.05, precision="fp32", eval_every=250,
                   checkpoint_every=250, snapshot_every=500),
        summary="2 CPU cores, about half an hour on one thread: 2 layers of 64, T_p 3, T_h 2, no dropout, action "
        "tokens weighted 10, a quarter of the windows cut as at an episode start, 15%% of every batch from the "
        "first 50 steps of episodes, 4,500 steps of 64 windows",
    ),
}
