"""Schemathesis against the REST API on a real server: generated requests (valid and invalid) must never get a
server error, and every answer must match the OpenAPI schema (status, body, content type, Allow header)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    allow_header_conformance,
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from servers import publish_tiny, rest_server

from comat_core.planning.service import PlanningService
from comat_core.registry import open_registry
from service.rest.deps import AppOptions
from service.settings import Settings

TOKEN = "schemathesis-admin"
CHECKS = [not_a_server_error, response_schema_conformance, status_code_conformance, content_type_conformance,
          allow_header_conformance]


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """The server's own /openapi.json, served by comat-serve's defaults (limits, naive off) over a tiny model."""
    root: Path = tmp_path_factory.mktemp("schemathesis")
    registry = open_registry(root / "home")
    publish_tiny(registry, root)
    service = PlanningService(registry, Settings(max_beam_width=64).service_config())
    with rest_server(service, AppOptions(default_model="tiny", admin_token=TOKEN)) as server:
        yield schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    service.close()


def test_the_api_keeps_its_schema_and_never_fails(api_schema: Any) -> None:
    """Every operation, 30 valid and 30 invalid generated cases each (bodies, paths and queries), the same on
    every run; 100 random ones per operation, three times over, found nothing more when it was written."""
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert len(operations) >= 8
    for operation, mode in itertools.product(operations, GenerationMode):

        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck), database=None,
                  derandomize=True)  # the same cases on every run: CI never flakes on a lucky draw
        def check(case: Any) -> None:
            case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"}, checks=CHECKS)

        try:
            check()
        except Unsatisfiable:  # an operation without inputs has no invalid variant (GET /healthz)
            assert mode is GenerationMode.NEGATIVE
