"""The errors comat raises on purpose, and the one table that reports each over REST and gRPC.

============================  ======  ====================  ===================
exception                     HTTP    REST code             gRPC status
============================  ======  ====================  ===================
ModelNotFound                 404     model_not_found       NOT_FOUND
InvalidRequest                422     invalid_request       INVALID_ARGUMENT
ServiceClosed                 503     unavailable           UNAVAILABLE
QueueFull                     429     queue_full            RESOURCE_EXHAUSTED
DeadlineExceeded              504     deadline_exceeded     DEADLINE_EXCEEDED
SessionAborted                409     session_aborted       ABORTED
RegistryUnavailable           503     registry_unavailable  UNAVAILABLE
RegistryError                 409     conflict              FAILED_PRECONDITION
Unauthorized                  401     unauthorized          UNAUTHENTICATED
Forbidden                     403     forbidden             PERMISSION_DENIED
ArtifactError                 500     artifact_error        INTERNAL
NonFinitePlan                 500     non_finite_plan       INTERNAL
any other error               500     internal              INTERNAL
============================  ======  ====================  ===================

Servers report an error with the first row its class matches (most specific first); clients raise the class
a response names (its REST code, or gRPC's ``comat-error`` metadata), so a caller catches the same exception
whichever transport it uses.
"""

from __future__ import annotations

from typing import NamedTuple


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


class RegistryUnavailable(RegistryError):
    """The registry's index or blob store cannot be reached (a database or object store down, a closed port,
    refused credentials); the message names the store by its URL with any password masked."""


class RegistryBusy(RegistryUnavailable):
    """Every connection to the registry's index stayed in use for the whole wait: the index answers, this
    process asks more of it at once than its pool holds. Reported as :class:`RegistryUnavailable` (503,
    UNAVAILABLE: retry); unlike an unreachable index, the connections in use are kept."""


class QueueFull(ComatError):
    """The planning queue is full; the request was refused instead of waiting without bound."""


class ServiceClosed(QueueFull):
    """The service is shutting down and takes no more requests."""


class DeadlineExceeded(ComatError):
    """The request's deadline passed before a plan could be returned."""


class NonFinitePlan(ComatError):
    """The model answered a non-finite action, predicted return or message (NaN or infinity): the plan was withheld.
    The message names the model version (``name:version``); its weights are the first suspect."""


class SessionAborted(ComatError):
    """The session this stream belongs to was closed under it (a peer left or failed, or it sat idle)."""


class Unauthorized(ComatError):
    """The server has a token and the request did not send it (or sent another)."""


class Forbidden(ComatError):
    """The server does not allow this operation at all (writes on a server without an admin token)."""


class Row(NamedTuple):
    error: type[ComatError]
    http: int
    code: str
    """The REST body's ``error.code``."""
    grpc: str
    """The name of the ``grpc.StatusCode``."""


TABLE: tuple[Row, ...] = (
    Row(ModelNotFound, 404, "model_not_found", "NOT_FOUND"),
    Row(InvalidRequest, 422, "invalid_request", "INVALID_ARGUMENT"),
    Row(ServiceClosed, 503, "unavailable", "UNAVAILABLE"),
    Row(QueueFull, 429, "queue_full", "RESOURCE_EXHAUSTED"),
    Row(DeadlineExceeded, 504, "deadline_exceeded", "DEADLINE_EXCEEDED"),
    Row(SessionAborted, 409, "session_aborted", "ABORTED"),
    Row(RegistryUnavailable, 503, "registry_unavailable", "UNAVAILABLE"),
    Row(RegistryError, 409, "conflict", "FAILED_PRECONDITION"),
    Row(ArtifactError, 500, "artifact_error", "INTERNAL"),
    Row(NonFinitePlan, 500, "non_finite_plan", "INTERNAL"),
    Row(Unauthorized, 401, "unauthorized", "UNAUTHENTICATED"),
    Row(Forbidden, 403, "forbidden", "PERMISSION_DENIED"),
)
"""Most specific first: ServiceClosed is a QueueFull, RegistryUnavailable a RegistryError."""
OTHER = Row(ComatError, 500, "internal", "INTERNAL")
"""Any other error."""


def row_of(exc: BaseException) -> Row:
    """The table's row that reports ``exc`` (the first its class matches; :data:`OTHER` for the rest)."""
    return next((row for row in TABLE if isinstance(exc, row.error)), OTHER)


def error_named(name: str | None) -> type[ComatError] | None:
    """The table's error class called ``name`` (None when there is none)."""
    return next((row.error for row in TABLE if row.error.__name__ == name), None)


def error_with_code(code: str | None) -> type[ComatError] | None:
    """The table's error class of REST code ``code`` (None when there is none)."""
    return next((row.error for row in TABLE if row.code == code), None)


def make_error(cls: type[ComatError], message: str, field: str | None = None) -> ComatError:
    """An instance of ``cls`` (an InvalidRequest keeps its field)."""
    return cls(message, field) if issubclass(cls, InvalidRequest) else cls(message)
