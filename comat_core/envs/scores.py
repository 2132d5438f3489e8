"""Normalized scores: 100 * (return - random) / (expert - random), as D4RL reports them.

``d4rl`` uses D4RL's single-agent references (the multi-agent MuJoCo tasks share the single-agent reward, so
their returns are on the same scale). ``ours`` uses references measured here: a uniform random policy and the
best shipped behaviour policy, sampled (see docs/datasets.md).
"""

from __future__ import annotations

from comat_core.errors import ComatError

REFERENCES: dict[str, dict[str, tuple[float, float]]] = {
    "2-halfcheetah": {"d4rl": (-280.178953, 12135.0), "ours": (-291.34, 7134.87)},
    "4-ant": {"d4rl": (-325.6, 3879.7), "ours": (-53.40, 2670.01)},
}


def normalized_score(env: str, episode_return: float, reference: str = "d4rl") -> float:
    """The normalized score (0 = random, 100 = expert) of ``episode_return`` on ``env``."""
    if env not in REFERENCES:
        raise ComatError(f"no normalization references for {env!r}; known: {sorted(REFERENCES)}")
    refs = REFERENCES[env]
    if reference not in refs:
        raise ComatError(f"unknown reference {reference!r} for {env}; known: {sorted(refs)}")
    low, high = refs[reference]
    return 100.0 * (float(episode_return) - low) / (high - low)


def has_references(env: str) -> bool:
    """Whether :func:`normalized_score` knows ``env``."""
    return env in REFERENCES
