"""comat: the Context-aware Multi-Agent Trajectory Transformer (COMAT) as a library.

The public pieces: :class:`~comat_core.config.ModelConfig` and friends, the
:class:`~comat_core.data.MultiAgentDataset`, the per-agent :class:`~comat_core.tokenizer.Tokenizer`,
the :class:`~comat_core.model.COMAT` model and :func:`~comat_core.training.train.train`.
"""

__version__ = "0.1.0"
