"""The REST transport: a FastAPI app over one PlanningService (``create_app``)."""

from service.rest.app import create_app

__all__ = ["create_app"]
