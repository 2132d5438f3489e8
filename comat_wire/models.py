"""What a client knows of a model: how a reference names a version, and the shapes the model plans with.

References are ``name``, ``name:3`` and ``name@production``. A bare ``name`` means the version the alias
``default`` points to when that alias exists, and the newest version otherwise. The rule lets an operator pin what
bare names serve (``comat registry alias m default 3``) while a registry without that alias simply serves the
latest publish. The registry resolves references by :func:`target_version` over its index, a client by the same
function over a server's model document (:func:`resolve_remote`).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

from comat_wire.agents import message_shape
from comat_wire.errors import InvalidRequest, ModelNotFound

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


def target_version(ref: ModelRef, alias_target: Callable[[str], int | None],
                   newest: Callable[[], int | None]) -> int | None:
    """The version number ``ref`` names, by the one rule: ``name:N`` is N, ``name@alias`` the alias' version, a
    bare name the ``default`` alias' version when that alias is set, else the newest version.

    ``alias_target(alias)`` and ``newest()`` read the model's aliases and versions (None: no such alias, no
    version); each is asked only when the rule needs it. None: the alias or the model is missing. Whether
    version N exists is the caller's to check.
    """
    if ref.version is not None:
        return ref.version
    if ref.alias is not None:
        return alias_target(ref.alias)
    found = alias_target(DEFAULT_ALIAS)
    return found if found is not None else newest()


def resolve_remote(model_doc: Mapping[str, Any], ref: str) -> int:
    """The version ``ref`` names, from a server's model document ``{"name", "aliases", "versions"}`` (REST
    ``GET /v1/models/{name}``, gRPC ``GetModel``); ModelNotFound when it names none."""
    parsed = parse_ref(ref)
    versions = sorted(int(v["version"]) for v in model_doc.get("versions", []))
    aliases = {str(k): int(v) for k, v in (model_doc.get("aliases") or {}).items()}
    found = target_version(parsed, aliases.get, lambda: versions[-1] if versions else None)
    if found is None or (parsed.version is not None and found not in versions):
        raise ModelNotFound(f"the server has no {ref}")
    return found


@dataclass(frozen=True)
class ModelShape:
    """The shapes a model plans with: what a client builds its requests with. Every count is per agent unless it
    says otherwise.

    The one description of them: the gRPC ``ModelShape`` message carries these fields
    (:func:`comat_wire.grpc.messages.shape_to_pb`), a manifest's ``model_config`` and ``env_spec`` (also the REST
    version document's ``config`` and ``env_spec``) give them (:meth:`from_config`), and :meth:`to_dict` is their
    JSON form in a gRPC client's model document.
    """

    n_agents: int
    """Agents of a joint request (the model plans for exactly this many)."""
    obs_dim: int
    """Length of an observation vector."""
    act_dim: int
    """Length of a continuous action vector (1 for a discrete action)."""
    n_actions: int
    """Discrete actions: how many there are (0 for continuous actions)."""
    discrete: bool
    """True when actions are discrete indices (with legal-action masks)."""
    context_len: int
    """T_p: the most history steps a request may carry per agent."""
    horizon: int
    """T_h: the largest planner horizon the model allows."""
    message_shape: tuple[int, int] | None = None
    """(Tc, D) of one context message of a decentralized plan; None for a model without context (MAT)."""

    @classmethod
    def from_config(cls, model_config: Mapping[str, Any], env_spec: Mapping[str, Any]) -> ModelShape:
        """The shape of a model from its manifest's ``model_config`` and ``env_spec``."""
        return cls(
            n_agents=int(model_config["n_agents"]),
            # an observation's length: the network's obs_dim counts tokens, fewer where constant columns are dropped
            obs_dim=int(env_spec.get("obs_dim", model_config["obs_dim"])),
            act_dim=int(model_config["act_dim"]), n_actions=int(model_config.get("n_actions") or 0),
            discrete=env_spec.get("action_kind") == "discrete", context_len=int(model_config["context_len"]),
            horizon=int(model_config["horizon"]), message_shape=message_shape(dict(model_config)),
        )

    def to_dict(self) -> dict[str, Any]:
        """As JSON: every field, ``message_shape`` a list (or None)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["message_shape"] = list(self.message_shape) if self.message_shape else None
        return out

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> ModelShape:
        """Back from :meth:`to_dict`."""
        shape = doc.get("message_shape")
        return cls(**{f.name: doc[f.name] for f in fields(cls) if f.name != "message_shape"},
                   message_shape=(int(shape[0]), int(shape[1])) if shape else None)
