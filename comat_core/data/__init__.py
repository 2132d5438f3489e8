"""Datasets: the MultiAgentDataset schema and file format, and a synthetic coupled generator for tests."""

from comat_core.data.dataset import MultiAgentDataset, library_versions
from comat_core.data.synthetic import make_coupled_dataset

__all__ = ["MultiAgentDataset", "library_versions", "make_coupled_dataset"]
