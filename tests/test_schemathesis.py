"""Schemathesis against the REST API on a real server: generated requests (valid and invalid) must never get a
server error, and every answer must match the OpenAPI schema (status, body, content type, Allow header).

Generated from the schema alone, a plan request names a model that does not exist (or one with other shapes), so
the plan routes only ever answered 404s and 422s: their cases are also drawn from ``test_fuzz_planning``'s
strategies, seeded with the served model's name and shapes, so that their 200 answers are held to the schema too.
"""

from __future__ import annotations

import itertools
import json
from collections import Counter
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
from test_fuzz_planning import Case, Target, agent_cases, plan_cases

from comat_core.planning.service import PlanningService
from comat_core.registry import open_registry
from service.rest.deps import AppOptions
from service.settings import Settings

TOKEN = "schemathesis-admin"
CHECKS = [not_a_server_error, response_schema_conformance, status_code_conformance, content_type_conformance,
          allow_header_conformance]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Target]]:
    """The server's own /openapi.json, served by comat-serve's defaults (limits, naive off) over a tiny model, and
    that model's shapes."""
    root: Path = tmp_path_factory.mktemp("schemathesis")
    registry = open_registry(root / "home")
    publish_tiny(registry, root)
    service = PlanningService(registry, Settings(max_beam_width=64).service_config())
    # its tokenizer was fitted to N(0, 1) actions: its actions are not held to the env's bounds
    model = Target.of(registry, "tiny", service.config, check_bounds=False)
    with rest_server(service, AppOptions(default_model="tiny", admin_token=TOKEN)) as server:
        yield schemathesis.openapi.from_url(f"{server.url}/openapi.json"), model
    service.close()


@pytest.fixture(scope="module")
def api_schema(served: tuple[Any, Target]) -> Any:
    return served[0]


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


def _plain_json(case: Case) -> bool:
    """Whether schemathesis can send the case (its client writes strict JSON: no NaN or Infinity), and its answer
    is one the checks take (a deadline of 0 may be a 504, which the server-error check counts)."""
    try:
        json.dumps(case.body, allow_nan=False)
    except ValueError:
        return False
    return case.kind != "deadline_zero"


@pytest.mark.parametrize(("path", "cases"), [("/v1/plan", plan_cases), ("/v1/plan/agent", agent_cases)])
def test_the_plan_routes_keep_their_schema_when_they_plan(served: tuple[Any, Target], path: str, cases: Any
                                                          ) -> None:
    """40 cases per plan route naming the served model with its shapes, about half valid: each answer gets the
    status the case calls for and matches the schema, the 200s' plans included."""
    schema, model = served
    operation = schema.find_operation_by_path("POST", path)
    statuses: Counter[int] = Counter()

    @given(case=cases(model).filter(_plain_json))
    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), database=None,
              derandomize=True)
    def check(case: Case) -> None:
        call = operation.Case(body=case.body, media_type="application/json")
        response = call.call_and_validate(checks=CHECKS)
        statuses[response.status_code] += 1
        assert response.status_code == case.status, (case.kind, response.status_code, response.text[:300])

    check()
    print(f"\n{path}: {dict(sorted(statuses.items()))}")
    assert statuses[200] >= 12, statuses  # the planner itself was reached, and its answers checked
