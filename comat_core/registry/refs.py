"""Model references: ``name``, ``name:3`` and ``name@production``.

A bare ``name`` means the version the alias ``default`` points to when that alias exists, and the newest
version otherwise. The rule lets an operator pin what bare names serve (``comat registry alias m default 3``)
while a registry without that alias simply serves the latest publish.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from comat_core.errors import InvalidRequest

DEFAULT_ALIAS = "default"
"""The alias a bare model name resolves through, when it exists."""

NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}"
"""Model and alias names (matched whole: no trailing newline slips through)."""
REF_PATTERN = rf"{NAME_PATTERN}(?::[0-9]{{1,10}}|@{NAME_PATTERN})?"
"""``name``, ``name:VERSION`` or ``name@ALIAS``."""
MAX_VERSION = 2**31 - 1
"""Versions are positive 32-bit integers (the gRPC contract's ``int32``)."""
_NAME_RE = re.compile(NAME_PATTERN)
_REF_RE = re.compile(rf"(?P<name>{NAME_PATTERN})(?::(?P<version>[0-9]+)|@(?P<alias>{NAME_PATTERN}))?")


def shown(value: object, limit: int = 64) -> str:
    """``repr(value)``, cut to about ``limit`` characters: error messages never echo a huge input."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


@dataclass(frozen=True)
class ModelRef:
    """A parsed reference: a name plus at most one of a version number or an alias."""

    name: str
    version: int | None = None
    alias: str | None = None

    def __str__(self) -> str:
        if self.version is not None:
            return f"{self.name}:{self.version}"
        if self.alias is not None:
            return f"{self.name}@{self.alias}"
        return self.name

    @property
    def is_bare(self) -> bool:
        """True when the reference names neither a version nor an alias."""
        return self.version is None and self.alias is None


def validate_name(value: str, what: str = "model name") -> str:
    """Return ``value`` if it is a valid model or alias name, else raise ``InvalidRequest`` naming it.

    Names start with a letter or digit and hold letters, digits, ``.``, ``_`` and ``-`` (at most 128).
    """
    if not isinstance(value, str) or not _NAME_RE.fullmatch(value):
        raise InvalidRequest(
            f"invalid {what} {shown(value)}: use letters, digits, '.', '_' and '-' (at most 128), "
            "starting with a letter or digit",
            field=what.replace(" ", "_"),
        )
    return value


def parse_ref(ref: str | ModelRef) -> ModelRef:
    """Parse ``name``, ``name:VERSION`` or ``name@ALIAS``; raise ``InvalidRequest`` on anything else."""
    if isinstance(ref, ModelRef):
        return ref
    match = _REF_RE.fullmatch(ref.strip()) if isinstance(ref, str) else None
    if match is None:
        raise InvalidRequest(
            f"invalid model reference {shown(ref)}: expected NAME, NAME:VERSION or NAME@ALIAS", field="model"
        )
    version = match.group("version")
    if version is not None and not 1 <= int(version) <= MAX_VERSION:
        raise InvalidRequest(f"invalid model reference {shown(ref)}: versions are 1 to {MAX_VERSION}",
                             field="model")
    return ModelRef(
        name=match.group("name"),
        version=int(version) if version is not None else None,
        alias=match.group("alias"),
    )
