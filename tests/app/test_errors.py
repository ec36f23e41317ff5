"""What the service answers when something goes wrong: a bug is a logged 500 with a
request id (never "invalid input"), overload and contention are bounded."""

import asyncio
import logging
import math
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.errors import Overloaded
from app.main import create_app
from app.reports import ReportWriter
from app.sp import SocialPlanner
from ledger.errors import ConflictingUpdate
from registry import StateReport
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


def _blocked_write() -> tuple[threading.Event, threading.Event, Any]:
    """(entered, gate, write): the write says it has begun and waits for the gate."""
    entered, gate = threading.Event(), threading.Event()

    def blocked_write(reports: Sequence[StateReport]) -> list[bool]:
        entered.set()
        gate.wait(10.0)
        return [True] * len(reports)

    return entered, gate, blocked_write


def test_the_report_queue_is_bounded() -> None:
    """While a write is under way, at most ``max_queued`` requests wait for the next; one
    more is refused at once (and the waiting ones are all stored once the write is done)."""
    entered, gate, blocked_write = _blocked_write()

    async def scenario() -> None:
        writer = ReportWriter(blocked_write, max_wait_s=0.0, max_queued=2, retry_after_s=3.0)
        writer.start()
        one = [StateReport("h1", 0.0, 0.0, 4.0, 0.0, 25.0)]
        first = asyncio.ensure_future(writer.submit(one))
        await asyncio.to_thread(entered.wait, 10.0)  # the writer is inside its write
        queued = [asyncio.ensure_future(writer.submit(one)) for _ in range(2)]
        await asyncio.sleep(0)
        with pytest.raises(Overloaded) as refused:
            await writer.submit(one)
        assert refused.value.retry_after_s == 3.0
        gate.set()
        assert [await first, *[await f for f in queued]] == [[True]] * 3
        await writer.stop()

    asyncio.run(scenario())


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


def test_a_standing_queue_refuses_reports_and_a_burst_does_not() -> None:
    """While the oldest report not stored has waited past ``queue_delay_max_s`` for less
    than ``shed_interval_s``, reports are still taken (a burst); once it has stood that
    long, they are refused at once; when the queue has drained, taken again."""
    entered, gate, blocked_write = _blocked_write()

    async def scenario() -> None:
        writer = ReportWriter(blocked_write, max_wait_s=0.0, queue_delay_max_s=0.02,
                              shed_interval_s=0.1)  # fmt: skip
        writer.start()
        one = [StateReport("h1", 0.0, 0.0, 4.0, 0.0, 25.0)]
        first = asyncio.ensure_future(writer.submit(one))
        await asyncio.to_thread(entered.wait, 10.0)
        await asyncio.sleep(0.04)  # the batch in flight is 40 ms old: above the target
        queued = [asyncio.ensure_future(writer.submit(one))]
        await asyncio.sleep(0.03)  # above it for 30 ms: still a burst
        queued.append(asyncio.ensure_future(writer.submit(one)))
        await asyncio.sleep(0.1)  # above it for a whole interval: a standing queue
        with pytest.raises(Overloaded, match="too many reports waiting"):
            await writer.submit(one)
        assert writer.shedding
        gate.set()
        assert [await first, *[await f for f in queued]] == [[True]] * 3
        assert await writer.submit(one) == [True]  # drained: taken again
        assert not writer.shedding
        await writer.stop()

    asyncio.run(scenario())


def test_a_queue_that_keeps_standing_meets_refusals_more_and_more_often() -> None:
    """CoDel's control law: the n-th refusal comes interval / sqrt(n) after the one
    before, so each 100 ms of a standing queue refuses more arrivals than the last;
    back under the target, none."""
    writer = ReportWriter(lambda reports: [True] * len(reports), queue_delay_max_s=0.02,
                          shed_interval_s=0.03)  # fmt: skip
    writer._writing_since = 0.0  # a batch under way since t = 0 that never ends
    arrivals = [i * 0.001 for i in range(1, 601)]  # one a millisecond for 0.6 s
    refused = [t for t in arrivals if writer._shed(t)]
    assert refused and refused[0] == pytest.approx(0.05, abs=0.0015)  # 20 + 30 ms
    windows = [sum(a <= t < a + 0.1 for t in refused) for a in (0.1, 0.3, 0.5)]
    assert windows[0] < windows[1] < windows[2]
    writer._writing_since = None  # stored: nothing waits
    assert not writer._shed(0.7) and not writer.shedding


def test_a_late_event_loop_refuses_reports_until_it_catches_up() -> None:
    """Several late probes in a row mean the process has no CPU to spare: reports are
    refused at once; one late probe is not overload."""

    async def scenario() -> None:
        writer = ReportWriter(lambda reports: [True] * len(reports), loop_lag_max_s=0.005)
        writer.start()
        one = [StateReport("h1", 0.0, 0.0, 4.0, 0.0, 25.0)]
        assert await writer.submit(one) == [True]
        for _ in range(4):  # the loop blocked 30 ms at a time: every probe late
            time.sleep(0.03)
            await asyncio.sleep(0.001)
        with pytest.raises(Overloaded) as refused:
            await writer.submit(one)
        assert refused.value.retry_after_s == 1.0
        await asyncio.sleep(0.1)  # on time again
        assert await writer.submit(one) == [True]
        await writer.stop()

    asyncio.run(scenario())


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


def test_a_vehicle_is_heard_by_its_reports_but_not_by_an_implausible_one() -> None:
    """The writer's ``heard`` keeps a vehicle from being declared lost while the service
    lags: a report refused for overload counts, one refused as implausible (a far-future
    time) does not, or one such report would keep its vehicle from ever being lost."""
    from registry import Outcome

    def write(reports: list[StateReport]) -> list[Outcome]:
        return [
            Outcome.IMPLAUSIBLE if r.generation_time_s > 1e6 else Outcome.STORED for r in reports
        ]

    async def scenario() -> None:
        writer = ReportWriter(write, max_wait_s=0.0)
        writer.start()
        await writer.submit([StateReport("h1", 1.0, 0.0, 4.0, 0.0, 25.0),
                             StateReport("h2", 1e8, 0.0, 4.0, 0.0, 25.0)])  # fmt: skip
        assert writer.heard == {"h1": 1.0}

        def overloaded(count: int) -> None:
            raise Overloaded("the service is busy", 1.0)

        writer.admit = overloaded  # type: ignore[method-assign]
        with pytest.raises(Overloaded):
            await writer.submit([StateReport("h3", 2.0, 0.0, 4.0, 0.0, 25.0)])
        assert writer.heard == {"h1": 1.0, "h3": 2.0}
        await writer.stop()

    asyncio.run(scenario())


def test_a_stalled_event_loop_holds_back_how_far_the_service_has_listened() -> None:
    """While the loop is blocked the service hears no one: the road time up to which it
    has been reading its streams stays where the stall began, and moves on after it."""
    from wire.clock import road_time_s

    async def scenario() -> None:
        writer = ReportWriter(lambda reports: [], loop_lag_max_s=0.02)
        assert writer.listened_s() == math.inf  # no bound before the first probes
        writer.start()
        await asyncio.sleep(0.1)
        before = road_time_s()
        assert before - 0.05 <= writer.listened_s() <= before
        time.sleep(0.4)  # the loop stalls: a tick's solve holding it, say
        await asyncio.sleep(0)
        assert writer.listened_s() <= before + 0.01
        await asyncio.sleep(0.1)  # on time again: it has read what came meanwhile
        assert writer.listened_s() >= before + 0.4
        await writer.stop()

    asyncio.run(scenario())


def test_a_report_waiting_to_be_stored_holds_back_how_far_the_service_has_listened() -> None:
    from wire.clock import road_time_s

    entered, gate, blocked_write = _blocked_write()

    async def scenario() -> None:
        writer = ReportWriter(blocked_write, max_wait_s=0.0)
        writer.start()
        await asyncio.sleep(0.05)
        sent = road_time_s()
        first = asyncio.ensure_future(writer.submit([StateReport("h1", 0.0, 0.0, 4.0, 0, 25)]))
        await asyncio.to_thread(entered.wait, 10.0)  # in the batch being written
        second = asyncio.ensure_future(writer.submit([StateReport("h2", 0.0, 0.0, 4.0, 0, 25)]))
        await asyncio.sleep(0.2)  # the loop runs on time all along
        assert writer.listened_s() <= sent + 0.01
        gate.set()
        assert await first == [True] and await second == [True]
        await asyncio.sleep(0.1)
        assert writer.listened_s() >= sent + 0.2
        await writer.stop()

    asyncio.run(scenario())
