"""The ``comat`` command: one entry point, one subcommand module per area.

Each module in ``SUBCOMMAND_MODULES`` exposes ``add_parser(subparsers)``, which registers its subcommand and
sets ``func`` (taking the parsed ``argparse.Namespace`` and returning an exit code) as the parser default.
Packages above the core add theirs through the ``comat.commands`` entry point group (``comat experiment``
comes from :mod:`comat_lab` that way), so the core never imports the layers built on it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from comat_core.errors import ComatError

SUBCOMMAND_MODULES = (
    "comat_core.cli.train",
    "comat_core.cli.registry",
    "comat_core.cli.data",
    "comat_core.cli.demo",
)
ENTRY_POINT_GROUP = "comat.commands"


def subcommand_modules() -> list[str]:
    """The core's subcommand modules, then those installed packages register under ``comat.commands``."""
    from importlib.metadata import entry_points

    return [*SUBCOMMAND_MODULES, *sorted(ep.value for ep in entry_points(group=ENTRY_POINT_GROUP))]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="comat",
        description="COMAT, the Context-aware Multi-Agent Trajectory Transformer: datasets, training, registry.",
        epilog="Run 'comat COMMAND --help' for the options of one command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in subcommand_modules():
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ComatError as exc:
        print(f"comat: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("comat: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
