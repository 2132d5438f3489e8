"""Test-wide settings: quiet OpenMP on small machines, one torch thread, hypothesis profiles; the registry most
service tests plan from."""

import os

# Must happen before torch starts its OpenMP runtime: spinning threads on 2 busy cores make small ops
# hundreds of times slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# Tests assert that a plan is bit for bit the same whatever shares its batch, which MKL promises only in its
# strict reproducibility mode. comat_core asks for it when imported; it is set here as well so that it holds
# whatever a test module computes before it imports comat_core (MKL reads it at a process's first product).
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

from pathlib import Path

import pytest
import torch
from backends import (  # noqa: F401  (fixtures: the registry's real PostgreSQL and S3 backends)
    _embedded_registry_unless_asked,
    postgres_server,
    registry_backend,
    s3_env,
    s3_server,
)
from hypothesis import settings
from servers import publish_tiny

from comat_core.registry import Registry, open_registry

torch.set_num_threads(1)
settings.register_profile("ci", max_examples=30, deadline=None)
settings.load_profile("ci")


@pytest.fixture(autouse=True)
def _comat_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test gets its own empty registry home, never the user's ~/.comat."""
    monkeypatch.setenv("COMAT_HOME", str(tmp_path_factory.mktemp("comat_home")))


@pytest.fixture
def registry(tmp_path: Path) -> Registry:
    """The default registry (this test's own COMAT_HOME) holding the tiny model as ``tiny``; test files that need
    other models define their own."""
    reg = open_registry()
    publish_tiny(reg, tmp_path)
    return reg
