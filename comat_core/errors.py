"""The few exceptions comat raises on purpose: defined with their transport table in :mod:`comat_wire.errors`."""

from comat_wire.errors import (
    ArtifactError,
    ComatError,
    DatasetError,
    DeadlineExceeded,
    Forbidden,
    InvalidRequest,
    ModelNotFound,
    NonFinitePlan,
    QueueFull,
    RegistryBusy,
    RegistryError,
    RegistryUnavailable,
    ServiceClosed,
    SessionAborted,
    Unauthorized,
)

__all__ = [
    "ArtifactError",
    "ComatError",
    "DatasetError",
    "DeadlineExceeded",
    "Forbidden",
    "InvalidRequest",
    "ModelNotFound",
    "NonFinitePlan",
    "QueueFull",
    "RegistryBusy",
    "RegistryError",
    "RegistryUnavailable",
    "ServiceClosed",
    "SessionAborted",
    "Unauthorized",
]
