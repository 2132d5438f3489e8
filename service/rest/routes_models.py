"""The model endpoints: list models, one model's versions and aliases, one version, move an alias."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path

from comat_core.planning.service import PlanningService
from comat_wire.models import MAX_VERSION, ModelShape
from service.rest.deps import get_service, require_admin, require_api
from service.rest.schemas import (
    AliasIn,
    ErrorOut,
    ModelDetailOut,
    ModelListOut,
    ModelVersionDetailOut,
    ModelVersionOut,
)

router = APIRouter(prefix="/v1/models", tags=["models"], dependencies=[Depends(require_api)])
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "the server has an API token and the request did not send it"},
    404: {"model": ErrorOut, "description": "unknown model or version"},
    422: {"model": ErrorOut, "description": "malformed name or version (the field is named)"},
}
WRITE: dict[int | str, dict[str, Any]] = {
    **NOT_FOUND,
    400: {"model": ErrorOut, "description": "the body is not JSON"},
    401: {"model": ErrorOut, "description": "no or wrong admin token (Authorization: Bearer <token>)"},
    403: {"model": ErrorOut, "description": "writes are disabled: the server has no --admin-token"},
}
Service = Annotated[PlanningService, Depends(get_service)]

# Registry calls are blocking SQLite reads: plain `def` handlers run in FastAPI's thread pool.


@router.get("", response_model=ModelListOut, summary="Every model in the registry")
def list_models(service: Service) -> dict[str, Any]:
    return {
        "models": [
            {
                "name": m.name,
                "n_versions": m.n_versions,
                "latest_version": m.latest_version,
                "aliases": dict(m.aliases),
                "updated_at": m.updated_at,
            }
            for m in service.registry.list_models()
        ]
    }


@router.get("/{name}", response_model=ModelDetailOut, responses=NOT_FOUND, summary="One model's versions and aliases")
def get_model(name: str, service: Service) -> dict[str, Any]:
    versions = service.registry.versions(name)
    aliases = {alias: v.version for v in versions for alias in v.aliases}
    return {"name": name, "aliases": aliases, "versions": [v.to_dict() for v in versions]}


@router.get(
    "/{name}/versions/{version}", response_model=ModelVersionDetailOut, responses=NOT_FOUND, summary="One version"
)
def get_version(name: Annotated[str, Path(max_length=128)], version: Annotated[int, Path(ge=1, le=MAX_VERSION)],
                service: Service) -> dict[str, Any]:
    ref = f"{name}:{version}"
    found = service.registry.resolve(ref)
    manifest = service.registry.manifest(ref)
    shape = ModelShape.from_config(manifest["model_config"], manifest["env_spec"]).to_dict()
    return {**found.to_dict(), "env_spec": manifest["env_spec"], "config": manifest["model_config"],
            "message_shape": shape["message_shape"]}


@router.put(
    "/{name}/aliases/{alias}",
    response_model=ModelVersionOut,
    responses=WRITE,
    summary="Point an alias at a version (needs the admin token)",
    dependencies=[Depends(require_admin)],
)
def set_alias(name: str, alias: str, body: AliasIn, service: Service) -> dict[str, Any]:
    """Moves ``name@alias`` atomically: the next plan request for it uses the new version."""
    return service.registry.set_alias(name, alias, body.version).to_dict()
