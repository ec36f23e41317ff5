"""Generated requests against the OpenAPI schema: hundreds of cases over every operation,
with and without credentials. No 5xx, and every response matches the schema."""

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings

from app.main import create_app
from ledger.checkpoints import generate_signing_key
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report

pytestmark = pytest.mark.slow  # servers, subprocesses or long closed loops: `make test`

CALLERS = ("operator", "auditor", "vehicle", "none")


@pytest.fixture(scope="module")
def api_app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FastAPI]:
    db: Path = tmp_path_factory.mktemp("fuzz") / "sp.sqlite3"
    # with a signing key: an unconfigured checkpoint route answers 503, which is documented
    # (tests/app/test_ledger_api.py) but would count here as a server error
    app = create_app(make_settings(db, ledger_signing_key=generate_signing_key()))
    with TestClient(app) as client:  # runs the lifespan: the planner stays on app.state
        vehicle = register(client, "c1", "CAV")
        register(client, "u1", "obstacle")
        client.post("/v1/vehicles/c1/reports", json=report(0.0, 0.0, 0.0, 23.0), headers=vehicle)
        app.state.fuzz_headers = {
            "operator": OPERATOR,
            "auditor": AUDITOR,
            "vehicle": vehicle,
            "none": {},
        }
        yield app


EXAMPLES_PER_OPERATION = 25
EXCLUDED = [schemathesis.checks.positive_data_acceptance]
"""JSON Schema calls 5.0 an integer; the service's inputs are strict and refuse it (a token
amount of ``1e3`` is no integer). Every other check runs."""


def test_no_server_error_and_responses_match_the_schema(api_app: FastAPI) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", api_app)
    headers = api_app.state.fuzz_headers
    calls = 0
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 19

    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(
            max_examples=EXAMPLES_PER_OPERATION,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def exercise(case: Any) -> None:
            nonlocal calls
            for caller in CALLERS:
                case.call_and_validate(headers=headers[caller], excluded_checks=EXCLUDED)
                calls += 1

        exercise()
    assert calls >= 1000  # hundreds of generated cases, each with every kind of caller
