"""The small 2-halfcheetah model shipped inside the package, so a fresh machine can plan without training.

It was trained on the medium dataset by ``scripts/train_bundled_model.py``; ``comat-serve`` publishes it into
an empty registry on first start, and the demo publishes it when its name is missing.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from importlib.resources import as_file, files
from pathlib import Path

from comat_core.registry import ModelVersion, Registry

BUNDLED_NAME = "halfcheetah-medium"
"""The registry name the bundled model is published under (with alias ``default``)."""
BUNDLED_DIR = ("assets", "models", "halfcheetah-medium")


@contextlib.contextmanager
def bundled_model_dir() -> Iterator[Path | None]:
    """The bundled artifact directory inside the installed package (None when it is not shipped)."""
    resource = files("comat_core").joinpath(*BUNDLED_DIR)
    with as_file(resource) as path:
        yield path if (path / "manifest.json").is_file() else None


def publish_bundled(registry: Registry, *, only_if_empty: bool = True) -> ModelVersion | None:
    """Publish the bundled model as ``halfcheetah-medium@default``; returns the version, or None if skipped.

    ``only_if_empty``: only into a registry that holds no model at all (``comat-serve``'s first start);
    otherwise whenever no version of ``halfcheetah-medium`` exists yet.
    """
    if only_if_empty and registry.list_models():
        return None
    if not only_if_empty and any(m.name == BUNDLED_NAME for m in registry.list_models()):
        return None
    with bundled_model_dir() as path:
        if path is None:
            return None
        return registry.publish(path, BUNDLED_NAME, aliases=("default",), tags={"source": "bundled"})


def bundled_version(registry: Registry) -> ModelVersion | None:
    """The registry's version holding exactly the bundled model, published now if none does (content-addressed:
    the same weights are never stored twice). ``@default`` is set only when the model name is new, so a
    registry whose ``halfcheetah-medium@default`` is another model keeps it. None without a bundled model."""
    new = not any(m.name == BUNDLED_NAME for m in registry.list_models())
    with bundled_model_dir() as path:
        if path is None:
            return None
        return registry.publish(path, BUNDLED_NAME, aliases=("default",) if new else (), tags={"source": "bundled"})
