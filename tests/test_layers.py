"""Every layer imports only the layers below it: comat_wire < comat_core < service, client < comat_lab.

Read from the source with ``ast`` (imports inside functions included), so a lazy import cannot hide an upward
dependency."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("comat_wire", "comat_core", "service", "client", "comat_lab")
ALLOWED = {
    "comat_wire": {"comat_wire"},
    "comat_core": {"comat_wire", "comat_core"},
    "service": {"comat_wire", "comat_core", "service"},
    "client": {"comat_wire", "comat_core", "client"},
    "comat_lab": set(OURS),
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return {name.split(".")[0] for name in names} & set(OURS)


@pytest.mark.parametrize("layer", list(ALLOWED))
def test_a_layer_imports_only_the_layers_below_it(layer: str) -> None:
    wrong = {}
    for path in sorted((REPO / layer).rglob("*.py")):
        if "_gen" in path.parts:
            continue
        upward = imported_packages(path) - ALLOWED[layer]
        if upward:
            wrong[str(path.relative_to(REPO))] = sorted(upward)
    assert not wrong, f"{layer} imports layers above it: {wrong}"
