"""The COMAT model: transformer module, context encoder/aggregator, and the planner-facing pieces."""

from comat_core.model.comat import COMAT
from comat_core.model.context import ContextKV
from comat_core.model.transformer import KVCache

__all__ = ["COMAT", "ContextKV", "KVCache"]
