"""Command-line flags from a settings dataclass: one ``--field-name`` per field, typed and defaulted by it."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import fields
from typing import Any


def add_fields(parser: argparse.ArgumentParser, settings: type[Any], helps: Mapping[str, str] | None = None) -> None:
    """Add a flag per field of the dataclass ``settings``; with ``helps``, each flag's help ends with its default."""
    defaults = settings()
    for f in fields(settings):
        default = getattr(defaults, f.name)
        text = None if helps is None else f"{helps.get(f.name, '')} (default: {default})".strip()
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(default), default=default, help=text)


def settings_of(settings: type[Any], namespace: argparse.Namespace) -> Any:
    """The dataclass ``settings`` filled from the parsed flags that :func:`add_fields` added."""
    return settings(**{f.name: getattr(namespace, f.name) for f in fields(settings)})
