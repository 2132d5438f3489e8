"""The ``comat`` command: one entry point, one subcommand module per area.

Each module in ``SUBCOMMAND_MODULES`` exposes ``add_parser(subparsers)``, which registers its subcommand and
sets ``func`` (taking the parsed ``argparse.Namespace`` and returning an exit code) as the parser default.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from comat_core.errors import ComatError

SUBCOMMAND_MODULES = (
    "comat_core.train_cli",
    "comat_core.registry_cli",
    "comat_core.data.cli",
    "comat_core.demo",
    "comat_core.experiment_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="comat",
        description="COMAT, the Context-aware Multi-Agent Trajectory Transformer: datasets, training, registry.",
        epilog="Run 'comat COMMAND --help' for the options of one command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMAND_MODULES:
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
