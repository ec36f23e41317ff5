"""A maneuver on the SP's own clock: ticked at t_0 + k Delta with no client call, its
advice pushed (stream, long poll, Server-Sent Events), its vehicles lost when silent."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
from fastapi.testclient import TestClient

from app.clock import WallClock
from app.main import create_app
from tests.app.conftest import OPERATOR, make_settings, register, report
from tests.virtual_time import VirtualTime, settle
from wire.clock import road_time_s

DELTA = 0.1


def _vehicles(client: TestClient) -> dict[str, dict[str, str]]:
    return {
        "C": register(client, "C", "CAV", desired_speed_mps=30.0),
        "U": register(client, "U", "obstacle"),
        "h1": register(client, "h1", "HDV", proclivity=0.5),
    }


def _road(
    client: TestClient,
    tokens: dict[str, dict[str, str]] | None = None,
    clock: VirtualTime | None = None,
) -> tuple[dict[str, dict[str, str]], float]:
    """C behind U in the slow lane, h1 in the fast lane, all reporting now on the road's
    clock (on the Delta grid; ``clock``'s now when the service runs on it)."""
    tokens = tokens or _vehicles(client)
    t0 = math.floor(road_time_s(None if clock is None else clock.now) / DELTA) * DELTA
    for vid, state in (
        ("C", report(t0, 30.0, 0.0, 23.0)),
        ("U", report(t0, 80.0, 0.0, 22.0)),
        ("h1", report(t0, 20.0, 4.0, 26.0)),
    ):
        r = client.post(f"/v1/vehicles/{vid}/reports", json=state, headers=tokens[vid])
        assert r.status_code == 200, r.text
    return tokens, t0


def _wall_maneuver(client: TestClient, tokens: dict[str, dict[str, str]]) -> httpx.Response:
    """C asks for maneuver m1 with U on the wall clock (the answer, not checked)."""
    return client.post(
        "/v1/maneuvers",
        json={"maneuver_id": "m1", "obstacle_id": "U", "clock": "wall"},
        headers=tokens["C"],
    )


def _on_virtual_time(client: TestClient, clock: VirtualTime) -> Callable[[float], None]:
    """The service's time moved by the test: ``advance(s)`` moves it ``s`` on, each
    wake-up's reads and instants done before it moves further."""
    wall: WallClock = client.app.state.wall_clock  # type: ignore[attr-defined]

    async def quiet() -> None:  # the woken ticks' thread work done, hop after hop
        while True:
            await settle()
            if not wall.threads.busy():
                return
            await wall.threads.drain()

    clock.after_wake.append(quiet)

    def advance(seconds: float) -> None:
        client.portal.call(clock.advance, seconds)  # type: ignore[union-attr]

    return advance


def _virtual_service(tmp_path: Path) -> tuple[TestClient, VirtualTime]:
    clock = VirtualTime(math.floor(time.time()))
    settings = make_settings(tmp_path / "sp.sqlite3", report_batch_wait_s=0.0)
    return TestClient(create_app(settings, clock=clock.timing())), clock


def _waiting(client: TestClient, maneuver_id: str) -> threading.Event:
    """Set once a long poll on ``maneuver_id`` has taken the hub's event to wait on."""
    hub = client.app.state.hub  # type: ignore[attr-defined]
    taken, next_tick = threading.Event(), hub.next_tick

    def noted(waited_for: str) -> object:
        if waited_for == maneuver_id:
            taken.set()
        return next_tick(waited_for)

    hub.next_tick = noted
    return taken


def test_a_wall_maneuver_ticks_by_itself_pushes_and_ends_when_its_vehicles_go_silent(
    tmp_path: Path,
) -> None:
    service, clock = _virtual_service(tmp_path)
    with service as client:
        advance = _on_virtual_time(client, clock)
        tokens = _vehicles(client)
        with client.websocket_connect("/v1/vehicles/h1/stream", headers=tokens["h1"]) as h1:
            _, t0 = _road(client, tokens, clock=clock)  # C is on the road's clock
            r = _wall_maneuver(client, tokens)
            assert r.status_code == 201, r.text
            assert r.json()["clock"] == "wall" and r.json()["next_k"] == 1  # t_0 with it
            first = h1.receive_json()  # pushed unasked
            assert first["pushed"] is True and first["type"] == "advice" and first["k"] == 0
            assert first["time_s"] == t0 and first["station_id"] == "h1"
            # nobody asks for ticks on the SP's clock
            stepped = client.post(
                "/v1/maneuvers/m1/ticks", json={"time_s": t0 + DELTA}, headers=tokens["C"]
            )
            assert stepped.status_code == 409 and "wall" in stepped.json()["detail"]
            # a long poll waits, and is answered by the next tick
            waiting = _waiting(client, "m1")
            with ThreadPoolExecutor(1) as pool:
                poll = pool.submit(
                    client.get,
                    "/v1/vehicles/h1/advice/m1?after_k=0&wait_s=5",
                    headers=tokens["h1"],
                )
                assert waiting.wait(10.0)  # the poll is parked on the hub
                assert not poll.done()
                advance(t0 + DELTA - road_time_s(clock.now) + DELTA / 2)  # t_1 ticks
                polled = poll.result(10.0)
            assert polled.status_code == 200 and polled.json()["k"] == 1
            advance(6 * DELTA)  # no report after t_0: past the 3 Delta bound
            # silent for longer than 3 Delta: lost, the maneuver ends, everyone is told
            frames = [h1.receive_json()]
            while frames[-1]["type"] != "ended" and len(frames) < 20:
                frames.append(h1.receive_json())
            ended = frames[-1]
        assert ended["pushed"] is True and ended["maneuver_id"] == "m1"
        assert ended["reason"].startswith("lost: no report from C, U, h1")
        advices = [f for f in frames if f["type"] == "advice"]
        assert [f["k"] for f in advices] == list(range(1, 1 + len(advices)))
        maneuver = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
        assert maneuver["phase"] == "failed" and maneuver["ended_reason"] == ended["reason"]
        ticks = client.get("/v1/maneuvers/m1/ticks?limit=50", headers=OPERATOR).json()["items"]
        assert [t["k"] for t in ticks] == list(range(len(ticks)))
        assert 1 <= len(ticks) <= 4  # ticks until 3 Delta of silence, none skipped
        late = [t for t in ticks[1:] if any("predicted" in n for n in t["record"]["notes"])]
        assert late == ticks[1:]  # every tick after t_0 says its states were predicted
        # a long poll on an ended maneuver answers at once; the event stream closes
        polled = client.get("/v1/vehicles/h1/advice/m1?after_k=99&wait_s=5", headers=tokens["h1"])
        assert polled.status_code == 200 and polled.json()["k"] == ticks[-1]["k"]  # at once
        with client.stream("GET", "/v1/vehicles/h1/advice/m1/events", headers=tokens["h1"]) as sse:
            assert sse.headers["content-type"].startswith("text/event-stream")
            body = "".join(sse.iter_text())
        events = [block for block in body.split("\n\n") if block]
        assert len(events) == 1 and events[0].startswith("event: advice\ndata: ")
        assert json.loads(events[0].split("data: ", 1)[1])["k"] == ticks[-1]["k"]
        metrics = client.get("/metrics").text
        assert "sp_lost_vehicles_total 3.0" in metrics
        assert "sp_tick_lateness_seconds_count" in metrics


def test_a_long_poll_without_a_tick_answers_204(tmp_path: Path) -> None:
    service, clock = _virtual_service(tmp_path)
    with service as client:
        advance = _on_virtual_time(client, clock)
        tokens, _ = _road(client, clock=clock)
        r = client.post(
            "/v1/maneuvers", json={"maneuver_id": "m1", "obstacle_id": "U"}, headers=tokens["C"]
        )
        assert r.status_code == 201 and r.json()["clock"] == "stepped"
        waiting = _waiting(client, "m1")
        with ThreadPoolExecutor(1) as pool:
            poll = pool.submit(
                client.get, "/v1/vehicles/h1/advice/m1?after_k=-1&wait_s=0.3", headers=tokens["h1"]
            )
            assert waiting.wait(10.0)
            advance(0.29)
            assert not poll.done()  # still waiting
            advance(0.02)
            polled = poll.result(10.0)
        assert polled.status_code == 204  # no tick came: answered when the wait ran out
        bad = client.get("/v1/vehicles/h1/advice/m1?after_k=0&wait_s=31", headers=tokens["h1"])
        assert bad.status_code == 422


def test_a_wall_maneuver_needs_the_road_clock(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
        }
        for vid, state in (
            ("C", report(1.0, 30.0, 0.0, 23.0)),
            ("U", report(1.0, 80.0, 0.0, 22.0)),
        ):
            assert (
                client.post(
                    f"/v1/vehicles/{vid}/reports", json=state, headers=tokens[vid]
                ).status_code
                == 200
            )
        r = _wall_maneuver(client, tokens)
        assert r.status_code == 409 and "road's clock" in r.json()["detail"]
        r = client.post(
            "/v1/maneuvers",
            json={"maneuver_id": "m1", "obstacle_id": "U", "clock": "sundial"},
            headers=tokens["C"],
        )
        assert r.status_code == 422


def test_a_vehicle_whose_reports_are_refused_for_overload_is_predicted_not_lost(
    tmp_path: Path,
) -> None:
    """The service's own lag is not a vehicle's silence: reports refused with 503 (the
    writer overloaded) still say the vehicles are there, so the ticks go on predicted;
    once the reports stop, the vehicles are lost."""
    from app.errors import Overloaded

    service, clock = _virtual_service(tmp_path)
    with service as client:
        advance = _on_virtual_time(client, clock)
        tokens, t0 = _road(client, clock=clock)
        r = _wall_maneuver(client, tokens)
        assert r.status_code == 201, r.text
        writer = client.app.state.report_writer  # type: ignore[attr-defined]

        def overloaded(count: int) -> None:
            raise Overloaded("the service is busy: slow down", 1.0)

        writer.admit = overloaded
        start = {"C": (30.0, 0.0, 23.0), "U": (80.0, 0.0, 22.0), "h1": (20.0, 4.0, 26.0)}
        for k in range(1, 9):  # 8 Delta of refused reports: more than the 3 Delta bound
            t = t0 + k * DELTA
            advance(t - road_time_s(clock.now))
            for vid, (x, y, v) in start.items():
                sent = client.post(
                    f"/v1/vehicles/{vid}/reports",
                    json=report(t, x + v * (t - t0), y, v),
                    headers=tokens[vid],
                )
                assert sent.status_code == 503, sent.text
        advance(DELTA / 2)  # the tick of the last refused reports
        maneuver = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
        assert maneuver["phase"] != "failed", maneuver["ended_reason"]
        ticks = client.get("/v1/maneuvers/m1/ticks?limit=50", headers=OPERATOR).json()["items"]
        assert [t["k"] for t in ticks] == list(range(9))  # one tick a Delta, none skipped
        assert all(any("predicted" in n for n in t["record"]["notes"]) for t in ticks[1:])
        advance(3 * DELTA)  # silence now: at the 3 Delta bound, still there
        assert client.get("/v1/maneuvers/m1", headers=OPERATOR).json()["phase"] != "failed"
        advance(DELTA)  # past it: lost
        maneuver = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
        assert maneuver["ended_reason"].startswith("lost: no report from C, U, h1")


def test_a_silence_while_the_service_was_not_listening_is_not_a_lost_vehicle(
    tmp_path: Path,
) -> None:
    """A stall of the service's own event loop (its streams unread) is not the vehicles'
    silence: the 3 Delta bound counts from where it stopped listening; once it listens
    again, the silent vehicles are lost."""
    service, clock = _virtual_service(tmp_path)
    with service as client:
        advance = _on_virtual_time(client, clock)
        tokens, t0 = _road(client, clock=clock)
        r = _wall_maneuver(client, tokens)
        assert r.status_code == 201, r.text
        maneuvers = client.app.state.planner.maneuvers  # type: ignore[attr-defined]
        listening = maneuvers.listened
        maneuvers.listened = lambda: t0 + DELTA / 2  # it stopped reading just after t_0
        advance(8 * DELTA + DELTA / 2)  # 8 Delta of silence: past the bound
        maneuver = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
        assert maneuver["phase"] != "failed", maneuver["ended_reason"]
        ticks = client.get("/v1/maneuvers/m1/ticks?limit=50", headers=OPERATOR).json()["items"]
        assert [t["k"] for t in ticks] == list(range(9))  # ticked on, predicted
        maneuvers.listened = listening  # listening again: the vehicles are silent
        advance(1.2 * DELTA)  # the next tick (t_9, a grace after it)
        maneuver = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
        assert maneuver["ended_reason"].startswith("lost: no report from C, U, h1")


def test_a_record_remembered_from_before_a_lease_was_lost_is_not_trusted(
    tmp_path: Path,
) -> None:
    """A replica keeps the record it stored last to start its next tick from; when others
    ticked the maneuver in between (its lease was lost and came back), that record is
    stale: the tick reads the maneuver again instead of failing for ever."""
    from app.sp.wall import Lost

    service, clock = _virtual_service(tmp_path)
    with service as client:
        advance = _on_virtual_time(client, clock)
        tokens, t0 = _road(client, clock=clock)
        maneuvers = client.app.state.planner.maneuvers  # type: ignore[attr-defined]
        registry = client.app.state.planner.registry  # type: ignore[attr-defined]
        r = _wall_maneuver(client, tokens)
        assert r.status_code == 201, r.text
        stale = registry.maneuvers.get("m1")  # read after t_0, before the clock's t_1
        assert stale.next_k == 1
        advance(t0 + 2 * DELTA - road_time_s(clock.now) + DELTA / 2)  # the clock ticks on
        assert registry.maneuvers.get("m1").next_k == 3
        maneuvers.held["m1"] = stale  # as if this process had ticked it last at t_0
        record = maneuvers.tick_on_clock("m1", t0 + 2 * DELTA, time.perf_counter())
        assert not isinstance(record, Lost) and record.k == 2  # the stored tick, replayed


def test_a_wall_maneuver_whose_request_failed_ends_and_one_cut_short_is_started(
    tmp_path: Path,
) -> None:
    """A request whose t_0 tick fails ends its maneuver (its CAV was told it failed: nobody
    is advised or charged by it later). One whose process died between storing the
    maneuver and ticking t_0 (the CAV's retry is told it exists) leaves no maneuver idle:
    past the lost bound plus the allowed clock skew, the clock ticks t_0 itself."""

    import pytest

    service, clock = _virtual_service(tmp_path)
    with service as client:
        advance = _on_virtual_time(client, clock)
        tokens, _ = _road(client, clock=clock)
        maneuvers = client.app.state.planner.maneuvers  # type: ignore[attr-defined]
        registry = client.app.state.planner.registry  # type: ignore[attr-defined]
        original = maneuvers.tick_on_clock
        calls: list[str] = []

        def fails_once(maneuver_id: str, time_s: float, started: float) -> object:
            if not calls:
                calls.append(maneuver_id)
                raise RuntimeError("the solver broke here")
            return original(maneuver_id, time_s, started)

        maneuvers.tick_on_clock = fails_once
        with pytest.raises(RuntimeError, match="broke here"):
            _wall_maneuver(client, tokens)
        failed = registry.maneuvers.get("m1")
        assert failed.phase == "failed" and failed.next_k == 0
        assert failed.ended_reason == "the request failed at t_0: RuntimeError"
        # the process dies after storing m2 and before its t_0 (nothing ends it)
        calls.clear()
        maneuvers._fail_request = lambda created, exc: None
        _road(client, tokens, clock)
        with pytest.raises(RuntimeError, match="broke here"):
            client.post(
                "/v1/maneuvers",
                json={"maneuver_id": "m2", "obstacle_id": "U", "clock": "wall"},
                headers=tokens["C"],
            )
        assert registry.maneuvers.get("m2").next_k == 0
        for _ in range(300):  # Delta by Delta, past the lost bound and the allowed skew
            if registry.maneuvers.get("m2").next_k >= 1:
                break
            advance(DELTA)
        assert registry.maneuvers.tick("m2", 0) is not None  # t_0, ticked by the clock
        assert registry.maneuvers.tick("m1", 0) is None  # the failed request's never
