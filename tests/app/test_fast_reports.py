"""The report route's fast path answers exactly as the route does: the same requests
against a service with it and one without give the same statuses, bodies and headers."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.api import fast_reports
from app.errors import Overloaded
from app.main import create_app
from tests.app.conftest import OPERATOR, make_settings, register, report

ROUTE = '/v1/vehicles/{station_id}/reports"'


Tokens = dict[str, dict[str, str]]


@pytest.fixture
def pair(tmp_path: Path) -> Iterator[list[tuple[TestClient, Tokens]]]:
    """Two services, the fast path on and off, each with vehicles h1 (HDV) and c1 (CAV)."""
    fast = TestClient(create_app(make_settings(tmp_path / "fast.sqlite3")))
    slow = TestClient(create_app(make_settings(tmp_path / "slow.sqlite3", fast_reports=False)))
    with fast, slow:
        yield [
            (client, {"h1": register(client, "h1", "HDV"), "c1": register(client, "c1", "CAV")})
            for client in (fast, slow)
        ]


def _answer(client: TestClient, path: str, body: Any, headers: dict[str, str]) -> tuple:
    content = body if isinstance(body, bytes) else json.dumps(body).encode()
    sent = {"content-type": "application/json", **headers}
    r = client.post(path, content=content, headers={k: v for k, v in sent.items() if v})
    shown = {k: r.headers.get(k) for k in ("retry-after", "www-authenticate", "content-type")}
    return r.status_code, r.json(), shown


def _cases(own: dict[str, str], other: dict[str, str]) -> list[tuple[str, Any, dict[str, str]]]:
    far = report(1e8)  # far ahead of the clock a first report sets
    return [
        ("/v1/vehicles/h1/reports", report(1.0), own),
        ("/v1/vehicles/h1/reports", report(1.0), own),  # the same again: ignored
        ("/v1/vehicles/h1/reports", {"reports": [report(1.1), report(1.2)]}, own),
        ("/v1/vehicles/c1/reports", report(1.3), own),  # another vehicle's path: 403
        ("/v1/vehicles/h1/reports", report(1.3), other),  # c1's credential on h1's path
        ("/v1/vehicles/h1/reports", report(1.3), {}),  # no credential: 401
        ("/v1/vehicles/h1/reports", report(1.3), {"Authorization": "Bearer nobody-0123"}),
        ("/v1/vehicles/h1/reports", report(1.3), OPERATOR),  # staff: 403
        ("/v1/vehicles/h1/reports", b"{not json", own),
        ("/v1/vehicles/h1/reports", {"generation_time_s": 1.4}, own),  # fields missing
        ("/v1/vehicles/h1/reports", report(1.4) | {"extra": 1}, own),
        ("/v1/vehicles/h1/reports", report(1.4) | {"speed_mps": "fast"}, own),
        ("/v1/vehicles/h1/reports", {"reports": []}, own),
        ("/v1/vehicles/h1/reports", far, own),  # implausible: 422 naming the time
        (
            "/v1/vehicles/h1/reports",
            report(1.5)
            | {
                "observations": [
                    {
                        "station_id": "c1",
                        "speed_mps": 20.0,
                        "position": {"x_m": 1.0, "y_m": 0.0},
                        "position_sigma_m": 0.5,
                        "speed_sigma_mps": 0.2,
                    }
                ]
            },
            own,
        ),  # a human driver reporting what it observes: 422
        ("/v1/vehicles/h1/reports", report(1.6), own | {"content-type": "text/plain"}),
        ("/v1/vehicles/h1/reports", report(1.6), own | {"content-type": ""}),  # none
        ("/v1/vehicles/h1/reports", report(1.6), own | {"content-type": "application/geo+json"}),
        ("/v1/vehicles/h1/reports", report(1.7), own),
    ]


def test_the_fast_path_answers_every_request_as_the_route_does(
    pair: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    (fast, fast_tokens), (slow, slow_tokens) = pair
    taken: list[int] = []
    real = fast_reports.store_reports

    async def counted(*args: Any) -> Any:
        taken.append(args[3][0].generation_time_s)
        return await real(*args)

    monkeypatch.setattr(fast_reports, "store_reports", counted)
    cases_fast = _cases(fast_tokens["h1"], fast_tokens["c1"])
    cases_slow = _cases(slow_tokens["h1"], slow_tokens["c1"])
    for (path, body, h_fast), (_, _, h_slow) in zip(cases_fast, cases_slow, strict=True):
        got = _answer(fast, path, body, h_fast)
        want = _answer(slow, path, body, h_slow)
        assert got == want, (path, body)
    assert taken == [
        1.0,
        1.0,
        1.1,
        1e8,
        1.5,
        1.6,
        1.7,
    ]  # the requests without anything unusual took the fast path
    metrics = fast.get("/metrics").text
    assert f'route="{ROUTE},status="200"' in metrics  # measured under the route's path


def test_an_overloaded_service_answers_503_with_retry_after_on_the_fast_path(
    pair: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    answers = []
    for client, tokens in pair:
        writer = client.app.state.report_writer

        def busy(count: int) -> None:
            raise Overloaded("the service is busy: slow down and try again shortly", 2.0)

        monkeypatch.setattr(writer, "admit", busy)
        answers.append(_answer(client, "/v1/vehicles/h1/reports", report(2.0), tokens["h1"]))
    assert answers[0] == answers[1]
    assert answers[0][0] == 503 and answers[0][2]["retry-after"] == "2"


def test_the_fast_path_answers_with_the_request_id_as_the_application_does(pair: Any) -> None:
    """In front of the application, the fast path still answers ``X-Request-ID``: the
    caller's own when it looks like an id, else a new one, on a refusal too."""
    (fast, tokens), _ = pair
    own = {"content-type": "application/json", **tokens["h1"]}
    r = fast.post(
        "/v1/vehicles/h1/reports", json=report(3.0), headers=own | {"X-Request-ID": "trip-42.a"}
    )
    assert r.status_code == 200 and r.headers["x-request-id"] == "trip-42.a"
    r = fast.post("/v1/vehicles/h1/reports", json=report(1e8), headers=own)  # implausible
    assert r.status_code == 422 and len(r.headers["x-request-id"]) == 16
