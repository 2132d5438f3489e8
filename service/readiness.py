"""Readiness, shared by REST ``GET /readyz`` and the gRPC health service: can this replica plan now?

A replica is *ready* when its default model resolves and loads (loaded once, then served from memory) and the
registry answers: its index (every plan resolves its model there, so a replica that cannot reach it plans
nothing) and its blob store (needed to load a version not loaded yet). The answer names each store:

- ``ready`` (HTTP 200, gRPC SERVING): both stores answer and the default model is loaded;
- ``degraded`` (HTTP 200, gRPC SERVING): the blob store does not answer, but the index does and the default model
  is in memory, so plans of the versions already loaded still succeed (a version not loaded yet is answered 503
  ``registry_unavailable``); every replica shares the store, and taking them all out of rotation for it would turn
  a partial outage into a full one;
- ``unavailable`` (HTTP 503, gRPC NOT_SERVING): the index does not answer, or the default model cannot be
  resolved or loaded.

Nothing is cached: every probe asks both stores again, so readiness comes back by itself once the registry does.
"""

from __future__ import annotations

from dataclasses import dataclass

from comat_core.errors import ComatError
from comat_core.planning.service import PlanningService


@dataclass(frozen=True)
class Readiness:
    """One readiness probe's answer."""

    status: str
    """``ready``, ``degraded`` or ``unavailable``."""
    detail: str
    """The default model's exact version when it is loaded, else why not."""
    registry: dict[str, str]
    """``{"index": ..., "blobs": ...}``: ``reachable``, or ``unreachable: <why>`` (URLs redacted)."""

    @property
    def ready(self) -> bool:
        """Whether the replica takes plans (``ready`` or ``degraded``)."""
        return self.status != "unavailable"

    def to_json(self) -> dict[str, object]:
        return {"status": self.status, "detail": self.detail, "registry": dict(self.registry)}


def readiness(service: PlanningService, default_model: str | None) -> Readiness:
    """Probe the registry's two stores and load ``default_model`` (None: the stores only). Blocking: run it off
    the event loop."""
    problems = service.registry.reachable()
    registry = {name: "reachable" if why is None else f"unreachable: {why}" for name, why in problems.items()}
    if problems.get("index") is not None:
        return Readiness("unavailable", f"the registry index is unreachable: {problems['index']}", registry)
    if default_model is None:
        return Readiness("ready" if all(v is None for v in problems.values()) else "degraded", "", registry)
    try:
        version, _ = service.loaded(default_model)
    except ComatError as exc:
        return Readiness("unavailable", str(exc), registry)
    status = "ready" if all(v is None for v in problems.values()) else "degraded"
    return Readiness(status, version.ref, registry)
