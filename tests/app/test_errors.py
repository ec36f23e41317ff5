"""What the service answers when something goes wrong: a bug is a logged 500 with a
request id (never "invalid input"), overload and contention are bounded."""

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.errors import Overloaded
from app.main import create_app
from app.reports import ReportWriter
from app.sp import SocialPlanner
from ledger.errors import ConflictingUpdate
from tests.app.conftest import make_settings, register, report
from wire.schemas import WsSlowDown


@pytest.fixture
def api(tmp_path: Path) -> Iterator[TestClient]:
    app = create_app(make_settings(tmp_path / "sp.sqlite3"))
    with TestClient(app, raise_server_exceptions=False) as test_client:
        yield test_client


def planner(api: TestClient) -> SocialPlanner:
    sp: SocialPlanner = api.app.state.planner  # type: ignore[attr-defined]
    return sp


def test_a_bug_is_a_500_with_a_request_id_in_the_answer_and_the_log(
    api: TestClient, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    token = register(api, "h1")

    def broken(*_: object) -> None:
        raise ValueError("an invariant of the planner failed")

    monkeypatch.setattr(planner(api).views, "advice", broken)
    with caplog.at_level(logging.ERROR, logger="app"):
        r = api.get("/v1/vehicles/h1/advice/m1", headers={**token, "X-Request-ID": "req-42"})
    assert r.status_code == 500
    assert r.json() == {"detail": "internal error", "request_id": "req-42"}
    assert any("req-42" in record.getMessage() for record in caplog.records)


def test_every_answer_names_its_request(api: TestClient) -> None:
    r = api.get("/healthz")
    assert len(r.headers["x-request-id"]) == 16
    assert api.get("/healthz", headers={"X-Request-ID": "mine-1"}).headers["x-request-id"] == (
        "mine-1"
    )
    # a header that does not look like an id is not echoed
    assert api.get("/healthz", headers={"X-Request-ID": "a b"}).headers["x-request-id"] != "a b"


def test_a_tick_raced_forever_gives_up_with_a_conflict(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    auth = {
        "C": register(api, "C", "CAV", desired_speed_mps=30.0),
        "U": register(api, "U", "obstacle"),
    }
    for vid, x, y, v in (("C", 0.0, 0.0, 23.0), ("U", 50.0, 0.0, 22.0)):
        body = report(0.0, x, y, v)
        assert api.post(f"/v1/vehicles/{vid}/reports", json=body, headers=auth[vid]).is_success
    body = {"maneuver_id": "m1", "obstacle_id": "U"}
    assert api.post("/v1/maneuvers", json=body, headers=auth["C"]).status_code == 201
    sp = planner(api)
    attempts: list[int] = []

    def always_behind(*_: object, **__: object) -> list[ConflictingUpdate]:
        attempts.append(1)
        return [ConflictingUpdate("maneuver 'm1' moved on meanwhile")]

    monkeypatch.setattr(sp.registry.maneuvers, "save_ticks", always_behind)
    r = api.post("/v1/maneuvers/m1/ticks", json={"time_s": 0.0}, headers=auth["C"])
    assert r.status_code == 409 and "try again" in r.json()["detail"]
    assert len(attempts) == 3


def test_an_overloaded_service_says_when_to_come_back(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    token = register(api, "h1")
    writer: ReportWriter = api.app.state.report_writer  # type: ignore[attr-defined]

    async def full(_: object) -> list[bool]:
        raise Overloaded("too many reports waiting to be stored: try again shortly", 2.0)

    monkeypatch.setattr(writer, "submit", full)
    r = api.post("/v1/vehicles/h1/reports", json=report(), headers=token)
    assert r.status_code == 503 and r.headers["retry-after"] == "2"


def test_an_overloaded_service_says_slow_down_on_the_stream_and_503_over_rest(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The real admission, not a stub: a refused report is not stored; the stream answers
    ``slow_down`` with when to come back and stays open, REST a 503 with Retry-After."""
    token = register(api, "h1")
    writer: ReportWriter = api.app.state.report_writer  # type: ignore[attr-defined]
    monkeypatch.setattr(writer, "admit", _always_overloaded)
    with api.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
        ws.send_json({"type": "report", "report": report(0.1)})
        answer = ws.receive_json()
        assert answer["type"] == "slow_down" and answer["retry_after_s"] == 1.0
        assert WsSlowDown.model_validate(answer).detail
        r = api.post("/v1/vehicles/h1/reports", json=report(0.2), headers=token)
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        monkeypatch.undo()
        ws.send_json({"type": "report", "report": report(0.3)})
        assert ws.receive_json() == {"type": "ack", "stored": 1, "ignored": 0}


def test_past_capacity_a_stream_report_is_refused_before_it_is_decoded(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A refusal must cost next to nothing: an overloaded service answers a report
    message ``slow_down`` from its first bytes, without decoding it (the same malformed
    report gets its 422 once the service has room); other messages take the full path."""
    token = register(api, "h1")
    writer: ReportWriter = api.app.state.report_writer  # type: ignore[attr-defined]
    broken = '{"type": "report", "report": {"generation_time_s": "soon"}}'
    with api.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
        monkeypatch.setattr(writer, "admit", _always_overloaded)
        ws.send_text(broken)
        assert ws.receive_json()["type"] == "slow_down"
        ws.send_json({"type": "advice", "maneuver_id": "nope"})
        assert ws.receive_json()["status"] == 404  # not a report: answered as ever
        monkeypatch.setattr(writer, "admit", lambda count: None)  # room again
        ws.send_text(broken)
        answer = ws.receive_json()
        assert answer["type"] == "error" and answer["status"] == 422, answer


def _always_overloaded(count: int) -> None:
    raise Overloaded("the service is busy: slow down and try again shortly", 1.0)
