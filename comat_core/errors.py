"""The few exceptions comat raises on purpose.

Each transport maps them to one status: ``ModelNotFound`` -> 404 / NOT_FOUND, ``InvalidRequest`` -> 422 /
INVALID_ARGUMENT, ``QueueFull`` -> 429 / RESOURCE_EXHAUSTED, ``DeadlineExceeded`` -> 504 / DEADLINE_EXCEEDED.
"""

from __future__ import annotations


class ComatError(Exception):
    """Base class of every error comat raises deliberately."""


class DatasetError(ComatError, ValueError):
    """A dataset file is missing an array, has a wrong shape or dtype, or its metadata is unreadable."""


class ArtifactError(ComatError, ValueError):
    """A model artifact (weights + manifest) is incomplete, corrupt or of an unknown format."""


class InvalidRequest(ComatError, ValueError):
    """Caller input is malformed. ``field`` names the offending field (for example ``agents[1].observation``)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class ModelNotFound(ComatError, LookupError):
    """A model reference names no model, version or alias in the registry."""


class RegistryError(ComatError):
    """The registry refused an operation (for example deleting a version an alias points to)."""


class QueueFull(ComatError):
    """The planning queue is full; the request was refused instead of waiting without bound."""


class DeadlineExceeded(ComatError):
    """The request's deadline passed before a plan could be returned."""
