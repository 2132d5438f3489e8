"""comat: the Context-aware Multi-Agent Trajectory Transformer (COMAT) as a library.

The public pieces: :class:`~comat_core.config.ModelConfig` and friends, the
:class:`~comat_core.data.MultiAgentDataset`, the per-agent :class:`~comat_core.tokenizer.Tokenizer`,
the :class:`~comat_core.model.COMAT` model and :func:`~comat_core.training.train.train`.

Importing the package asks MKL for its strict reproducibility mode (``MKL_CBWR=AUTO,STRICT``, unless the
environment already says otherwise): a plan must not depend on what shares its batch (lockstep evaluation, the
service's micro-batches), and only in that mode does MKL round a row of a product the same wherever it sits in
the matrix. On an AMD EPYC (Zen 4) its default mode did not, for narrow products; the strict mode cost nothing
measurable there (plans and training steps, alternating processes). MKL reads the variable at a process's first
product, so it takes effect only where no product ran before this import (``docs/evaluation.md``).
"""

import os

os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

__version__ = "0.1.0"
