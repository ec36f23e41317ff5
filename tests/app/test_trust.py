"""Who can charge whom, what the SP believes, and what it survives: one regression test
per attack of the adversarial probe (each fails on the service as it stood before)."""

import asyncio
import contextlib
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from starlette.websockets import WebSocketDisconnect

from app.api.stream import recheck_delay
from app.main import create_app
from app.middleware import RequestGuard
from app.settings import Settings
from app.sp import SocialPlanner
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report
from tests.app.roads import Road
from tests.databases import FakeClock
from tests.faults import dying_after
from tests.virtual_time import VirtualTime


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def api(tmp_path: Path, clock: FakeClock) -> Iterator[TestClient]:
    app = create_app(make_settings(tmp_path / "sp.sqlite3"), clock=clock)
    with TestClient(app, raise_server_exceptions=False) as test_client:
        yield test_client


def planner(api: TestClient) -> SocialPlanner:
    sp: SocialPlanner = api.app.state.planner  # type: ignore[attr-defined]
    return sp


def assessments(api: TestClient, vid: str) -> list[dict[str, Any]]:
    page = api.get("/v1/periods/p1/assessments", headers=AUDITOR).json()
    return [a for a in page["items"] if a["vehicle_id"] == vid]


# -- 1. a far-future report ----------------------------------------------------------


def test_a_far_future_report_is_refused_and_real_reports_go_on(api: TestClient) -> None:
    token = register(api, "h1")
    assert api.post("/v1/vehicles/h1/reports", json=report(1.0), headers=token).is_success
    r = api.post("/v1/vehicles/h1/reports", json=report(1e9), headers=token)
    assert r.status_code == 422 and "too far ahead" in r.json()["detail"]
    later = api.post("/v1/vehicles/h1/reports", json=report(1.1), headers=token)
    assert later.json() == {"stored": 1, "ignored": 0}
    # a first report far ahead of the road's clock is refused too
    other = register(api, "h2")
    far = api.post("/v1/vehicles/h2/reports", json=report(1e6), headers=other)
    assert far.status_code == 422


def test_a_driver_with_no_report_near_t_k_is_non_compliant_never_compliant(
    api: TestClient, clock: FakeClock
) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    road.send("B", 0.0, -50.0, 4.0, 28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 25.0)
    assert road.start("p1").status_code == 201
    assert road.tick(0.0).status_code == 200
    # from t_1 on B reports only 2 s ahead of the maneuver's clock: its report at t_0 still
    # measures it (predicted) for 3 sampling periods, then nothing does
    road.send("B", 2.0, 6.0, 4.0, 28.0)
    for k in range(1, 5):
        clock.now += 0.1
        road.send("C", 0.1 * k, 2.5 * k, 0.0, 25.0)
        road.send("U", 0.1 * k, 40.0 + 2.5 * k, 0.0, 25.0)
        tick = road.tick(round(0.1 * k, 10)).json()["record"]
        b = tick["assessment"]["agents"]["B"]
        assert b["measured_from"] == ("report" if k <= 3 else "none"), k
    assert b["measured_from"] == "none" and b["compliance"] == 0.0
    assert any("nothing credible" in note for note in tick["notes"])
    assert assessments(api, "B")[-1]["compliance"] == 0.0


def test_the_operator_resets_a_poisoned_state(api: TestClient) -> None:
    token = register(api, "h1")
    assert api.post("/v1/vehicles/h1/reports", json=report(5.0), headers=token).is_success
    r = api.delete("/v1/vehicles/h1/reports", headers=OPERATOR)
    assert r.status_code == 200 and r.json()["removed"] >= 2
    # the vehicle starts afresh: an earlier clock is no longer stale
    assert api.post("/v1/vehicles/h1/reports", json=report(1.0), headers=token).json() == {
        "stored": 1,
        "ignored": 0,
    }


def seen(vid: str, x: float, y: float, v: float) -> dict[str, Any]:
    return {
        "station_id": vid,
        "position": {"x_m": x, "y_m": y},
        "speed_mps": v,
        "position_sigma_m": 0.05,
        "speed_sigma_mps": 0.05,
    }


def b_at_k1(api: TestClient, b_x: float, observed: bool) -> dict[str, Any]:
    """B's measurement at t_1 = 0.1 s when it reports ``b_x`` (it drives -50 + 2.8 m),
    with C observing it truthfully or nobody observing it."""
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    for t, b_true in ((0.0, -50.0), (0.1, -47.2)):
        c = report(t, 2.5 * t * 10, 0.0, 25.0) | {
            "observations": [seen("B", b_true, 4.0, 28.0)] if observed else []
        }
        assert api.post("/v1/vehicles/C/reports", json=c, headers=road.auth["C"]).is_success
        road.send("U", t, 40.0 + 25.0 * t, 0.0, 25.0)
        road.send("B", t, b_true if t == 0.0 else b_x, 4.0, 28.0)
        if t == 0.0:
            assert road.start("p1").status_code == 201
        tick = road.tick(t)
        assert tick.status_code == 200, tick.text
    record: dict[str, Any] = tick.json()["record"]
    return record


@pytest.mark.parametrize("lie_m", [0.0, 10.0])
def test_a_self_report_the_observations_contradict_is_flagged_and_not_believed(
    api: TestClient, lie_m: float
) -> None:
    record = b_at_k1(api, -47.2 + lie_m, observed=True)  # B says it is lie_m ahead
    assert record["assessment"]["agents"]["B"]["measured_from"] == "observation"
    flagged = any("report of B disagrees with what C observed" in n for n in record["notes"])
    assert flagged == (lie_m > 0)


@pytest.mark.parametrize("jump_m", [0.0, 30.0])
def test_an_unobserved_report_its_own_kinematics_rule_out_is_no_measurement(
    api: TestClient, jump_m: float
) -> None:
    record = b_at_k1(api, -47.2 + jump_m, observed=False)  # 30 m more in 0.1 s at 28 m/s
    b = record["assessment"]["agents"]["B"]
    if not jump_m:
        assert b["measured_from"] == "report"
        return
    assert b["measured_from"] == "none" and b["compliance"] == 0.0
    assert any("nothing credible says where B is" in n for n in record["notes"])


# -- 2. whose period ----------------------------------------------------------------------


def test_a_cav_cannot_claim_a_period_opened_for_another(api: TestClient) -> None:
    road = Road(api, desired_speed_mps=28.0)
    rogue = register(api, "R", "CAV", desired_speed_mps=30.0)
    road.fund_and_open({"B": 20})
    for vid, x, y, v in (("B", -50.0, 4.0, 28.0), ("C", 0.0, 0.0, 25.0), ("U", 40.0, 0.0, 25.0)):
        road.send(vid, 0.0, x, y, v)
    assert api.post("/v1/vehicles/R/reports", json=report(0.0, 1.0, 0.0, 25.0), headers=rogue)
    claim = {"maneuver_id": "evil", "obstacle_id": "U", "period_id": "p1"}
    r = api.post("/v1/maneuvers", json=claim, headers=rogue)
    assert r.status_code == 403 and "not opened for" in r.json()["detail"]
    assert road.start("p1").status_code == 201  # the rightful CAV still can
    assert road.tick(0.0).status_code == 200
    # the driver sees the maneuver it takes part in and the advice it is assessed against
    mine = api.get("/v1/vehicles/B/maneuvers", headers=road.auth["B"]).json()["items"]
    assert [m["maneuver_id"] for m in mine] == ["m1"]
    advice = api.get("/v1/vehicles/B/advice/m1?k=0", headers=road.auth["B"])
    assert advice.status_code == 200 and advice.json()["k"] == 0
    assert api.get("/v1/vehicles/B/advice/m1?k=7", headers=road.auth["B"]).status_code == 404


def test_a_period_is_opened_for_a_cav(api: TestClient) -> None:
    register(api, "h1")
    r = api.post(
        "/v1/periods",
        json={"period_id": "p1", "cav_id": "h1", "tolls_tokens": {"h1": 0}},
        headers=OPERATOR,
    )
    assert r.status_code == 409 and "not a CAV" in r.json()["detail"]


# -- 4. bodies before authentication -----------------------------------------------------


def test_a_chunked_body_is_counted_and_a_stranger_is_refused_before_it_is_read() -> None:
    seen: list[dict[str, Any]] = []

    async def app(scope: Any, receive: Any, send: Any) -> None:
        while True:
            message = await receive()
            if not message.get("more_body"):
                break
        seen.append(scope)

    async def run(headers: list[tuple[bytes, bytes]], chunks: int) -> tuple[int, int]:
        guard = RequestGuard(app, max_body_bytes=1000)
        pulled = 0
        answers: list[dict[str, Any]] = []

        async def receive() -> dict[str, Any]:
            nonlocal pulled
            pulled += 1
            return {"type": "http.request", "body": b"x" * 400, "more_body": pulled < chunks}

        async def send(message: dict[str, Any]) -> None:
            answers.append(message)

        scope = {"type": "http", "method": "POST", "path": "/v1/vehicles", "headers": headers}
        await guard(scope, receive, send)
        return answers[0]["status"] if answers else 200, pulled

    bearer = [(b"authorization", b"Bearer something")]
    assert asyncio.run(run([], chunks=10)) == (401, 0)  # not a byte read
    assert asyncio.run(run([(b"authorization", b"Bearer  ")], chunks=10)) == (401, 0)
    assert asyncio.run(run(bearer, chunks=10)) == (413, 3)  # stopped at the third chunk
    assert asyncio.run(run(bearer, chunks=2)) == (200, 2)
    assert asyncio.run(run([*bearer, (b"content-length", b"5000")], chunks=2)) == (413, 0)


def test_unauthenticated_writes_get_401_through_the_app(api: TestClient) -> None:
    r = api.post("/v1/vehicles", content=b"x" * 10_000)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"


# -- 6. floods ----------------------------------------------------------------------------


def test_a_flood_of_reports_keeps_the_history_sparse(api: TestClient) -> None:
    token = register(api, "h1")
    flood = {"reports": [report(1.0 + i * 0.001) for i in range(200)]}  # 1 kHz for 0.2 s
    assert api.post("/v1/vehicles/h1/reports", json=flood, headers=token).json()["stored"] == 200
    kept = planner(api).registry.reports.between(["h1"], 0.0, 10.0)["h1"]
    assert 8 <= len(kept) <= 9  # one per 25 ms of the vehicle's clock


def test_a_cav_runs_one_maneuver_at_a_time_and_idle_ones_end(
    api: TestClient, clock: FakeClock
) -> None:
    road = Road(api, desired_speed_mps=28.0)
    for vid, x, y, v in (("B", -50.0, 4.0, 28.0), ("C", 0.0, 0.0, 25.0), ("U", 40.0, 0.0, 25.0)):
        road.send(vid, 0.0, x, y, v)
    assert road.start().status_code == 201
    again = {"maneuver_id": "m2", "obstacle_id": "U"}
    r = api.post("/v1/maneuvers", json=again, headers=road.auth["C"])
    assert r.status_code == 409 and "under way" in r.json()["detail"]
    clock.now += 31.0  # nobody ticks m1 for longer than the idle timeout
    housekeeping = api.app.state.housekeeping  # type: ignore[attr-defined]
    assert housekeeping.run_once() == ([], ["m1"])
    ended = api.get("/v1/maneuvers/m1", headers=AUDITOR).json()
    assert ended["phase"] == "failed" and ended["ended_reason"].startswith("abandoned")
    assert api.post("/v1/maneuvers", json=again, headers=road.auth["C"]).status_code == 201


def test_an_aborted_maneuver_frees_its_period(api: TestClient) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    for vid, x, y, v in (("B", -50.0, 4.0, 28.0), ("C", 0.0, 0.0, 25.0), ("U", 40.0, 0.0, 25.0)):
        road.send(vid, 0.0, x, y, v)
    assert road.start("p1").status_code == 201
    assert api.post("/v1/maneuvers/m1/abort", headers=OPERATOR).json()["phase"] == "failed"
    assert api.post("/v1/maneuvers/m1/abort", headers=OPERATOR).status_code == 409
    again = {"maneuver_id": "m2", "obstacle_id": "U", "period_id": "p1"}
    assert api.post("/v1/maneuvers", json=again, headers=road.auth["C"]).status_code == 201


def test_ticks_are_rate_limited_per_vehicle(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "sp.sqlite3", vehicle_requests_per_s=1.0)
    with TestClient(create_app(settings)) as api:
        road = Road(api)
        for vid, x, y, v in (("C", 0.0, 0.0, 25.0), ("U", 40.0, 0.0, 25.0)):
            road.send(vid, 0.0, x, y, v)
        assert road.start().status_code == 201  # the burst: two requests
        assert road.tick(0.0).status_code == 200
        limited = road.tick(0.0)
        assert limited.status_code == 429 and int(limited.headers["retry-after"]) >= 1


def test_a_vehicle_holds_few_streams_and_shares_one_budget(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "sp.sqlite3", ws_messages_per_s=1.0, ws_burst=2.0)
    with TestClient(create_app(settings)) as api:
        token = register(api, "h1")
        path = "/v1/vehicles/h1/stream"
        with (
            api.websocket_connect(path, headers=token) as one,
            api.websocket_connect(path, headers=token) as two,
        ):
            with api.websocket_connect(path, headers=token) as three:
                with pytest.raises(WebSocketDisconnect) as closed:
                    three.receive_json()
                assert closed.value.code == 4429
            one.send_json({"type": "report", "report": report(0.1)})
            assert one.receive_json()["type"] == "ack"
            two.send_json({"type": "report", "report": report(0.2)})
            assert two.receive_json()["type"] == "ack"
            one.send_json({"type": "report", "report": report(0.3)})
            assert one.receive_json()["status"] == 429  # the budget is the vehicle's


# -- 8. credentials -------------------------------------------------------------------


def test_a_stream_closes_when_its_credential_is_rotated(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "sp.sqlite3", credential_recheck_s=0.05)
    with TestClient(create_app(settings)) as api:
        token = register(api, "h1")
        with api.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
            ws.send_json({"type": "report", "report": report(0.1)})
            assert ws.receive_json()["type"] == "ack"
            assert api.post("/v1/vehicles/h1/credentials", headers=OPERATOR).status_code == 201
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_json()
            assert closed.value.code == 4401


def test_a_stream_closes_when_its_credential_expires(tmp_path: Path) -> None:
    clock = FakeClock()
    settings = make_settings(
        tmp_path / "sp.sqlite3", credential_recheck_s=0.05, credential_lifetime_s=60.0
    )
    with TestClient(create_app(settings, clock=clock)) as api:
        token = register(api, "h1")
        with api.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
            ws.send_json({"type": "report", "report": report(0.1)})
            assert ws.receive_json()["type"] == "ack"
            clock.now += 61.0  # past the credential's lifetime (and the lookup cache's)
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_json()
            assert closed.value.code == 4401


def test_the_streams_of_a_process_recheck_their_credentials_in_one_read(tmp_path: Path) -> None:
    """Streams opened at different moments re-check on one grid: when their cached
    lookups have expired, the next re-check reads all their credentials at once."""
    clock = VirtualTime()
    settings = make_settings(
        tmp_path / "sp.sqlite3", credential_recheck_s=0.2, report_batch_wait_s=0.0
    )
    with TestClient(create_app(settings, clock=clock.timing())) as api:
        sp: SocialPlanner = api.app.state.planner  # type: ignore[attr-defined]
        tokens = {v: register(api, v) for v in ("h1", "h2", "h3", "h4")}
        reads: list[int] = []
        authenticate_many = sp.credentials.authenticate_many

        def counted(credentials: list[str]) -> Any:
            reads.append(len(credentials))
            return authenticate_many(credentials)

        sp.credentials.authenticate_many = counted  # type: ignore[method-assign]
        with contextlib.ExitStack() as streams:
            for vehicle, token in tokens.items():  # opened 50 ms apart
                ws = streams.enter_context(
                    api.websocket_connect(f"/v1/vehicles/{vehicle}/stream", headers=token)
                )
                ws.send_json({"type": "report", "report": report(0.1)})
                assert ws.receive_json()["type"] == "ack"
                api.portal.call(clock.advance, 0.05)
            reads.clear()
            api.portal.call(clock.jump, 10.0)  # every cached lookup expires
            api.portal.call(clock.advance, 0.4)  # at least two instants of the grid
            assert reads and reads[0] == 4, reads


def test_a_stream_takes_its_credential_out_of_the_url(api: TestClient) -> None:
    token = register(api, "h1")["Authorization"].removeprefix("Bearer ")
    with api.websocket_connect("/v1/vehicles/h1/stream", subprotocols=["bearer", token]) as ws:
        ws.send_json({"type": "report", "report": report(0.1)})
        assert ws.receive_json()["type"] == "ack"


def test_staff_tokens_must_be_real_secrets_outside_development() -> None:
    good = {"operator_token": secrets.token_urlsafe(32), "auditor_token": secrets.token_hex(16)}
    Settings(environment="production", **good)  # type: ignore[arg-type]
    for bad in (
        {"operator_token": "short"},
        {"operator_token": "CHANGE-ME-please-" + secrets.token_hex(16)},
        {"auditor_token": good["operator_token"]},
        {"operator_token": ""},
        {"operator_token": "a" * 40},  # long enough, no entropy
        {"operator_token": "ab" * 20},
        {"auditor_token": "0123456789abcdef" * 2},  # every hex digit, a pattern
    ):
        with pytest.raises(ValidationError):
            Settings(environment="production", **(good | bad))  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        Settings(environment="development", operator_token="")  # type: ignore[arg-type]


@pytest.mark.parametrize("value", ["\u00a0", "", "  ", "a\u00a0b"])
def test_an_empty_or_odd_bearer_is_no_credential(api: TestClient, value: str) -> None:
    r = api.get("/v1/config", headers={"Authorization": f"Bearer {value}".encode()})
    assert r.status_code == 401


# -- 9, 10. consistency -------------------------------------------------------------------


def test_a_registration_cut_short_is_completed_by_the_next_attempt(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    sp = planner(api)
    real = sp.registry.vehicles.register

    def crash(*_: Any, **__: Any) -> Any:
        raise RuntimeError("the process died between the wallet and the registry")

    monkeypatch.setattr(sp.registry.vehicles, "register", crash)
    body = {"station_id": "h1", "station_type": "HDV"}
    assert api.post("/v1/vehicles", json=body, headers=OPERATOR).status_code == 500
    monkeypatch.setattr(sp.registry.vehicles, "register", real)
    assert api.post("/v1/vehicles", json=body, headers=OPERATOR).status_code == 201
    top_up = {"transfer_id": "t1", "amount_tokens": 5}
    assert api.post("/v1/wallets/h1/top-ups", json=top_up, headers=OPERATOR).status_code == 201


def test_a_crash_in_a_tick_s_assessment_leaves_nothing_for_the_period_s_close_to_mend(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    for vid, x, y, v in (("B", -50.0, 4.0, 28.0), ("C", 0.0, 0.0, 25.0), ("U", 40.0, 0.0, 25.0)):
        road.send(vid, 0.0, x, y, v)
    assert road.start("p1").status_code == 201
    sp = planner(api)
    real = sp.ledger.assessing
    monkeypatch.setattr(sp.ledger, "assessing", lambda *a, **k: dying_after(real(*a, **k)))
    assert road.tick(0.0).status_code == 500  # neither stored nor assessed
    monkeypatch.setattr(sp.ledger, "assessing", real)
    assert sp.registry.maneuvers.ticks("m1") == [] and assessments(api, "B") == []
    settled = api.post("/v1/periods/p1/close", headers=OPERATOR)
    assert settled.status_code == 200 and settled.json()["refunded_tokens"] == {"B": 20}
    assert road.tick(0.0).status_code == 200  # decided again: the closed period takes none
    assert assessments(api, "B") == []
    assert api.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]


def test_periods_past_their_deadline_expire_by_themselves(
    api: TestClient, clock: FakeClock
) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    clock.now += 3601.0  # the ledger's default deadline is an hour
    housekeeping = api.app.state.housekeeping  # type: ignore[attr-defined]
    assert housekeeping.run_once() == (["p1"], [])
    assert api.get("/v1/periods/p1", headers=AUDITOR).json()["status"] == "expired"
    assert api.get("/v1/wallets/B", headers=AUDITOR).json()["available_tokens"] == 100


# -- 11. input ------------------------------------------------------------------------------


@pytest.mark.parametrize("amount", [True, "5", 2.5, 1e16, float(2**53 + 2)])
def test_money_is_an_integer_never_coerced(api: TestClient, amount: object) -> None:
    register(api, "h1")
    r = api.post(
        "/v1/wallets/h1/top-ups",
        json={"transfer_id": "t1", "amount_tokens": amount},
        headers=OPERATOR,
    )
    assert r.status_code == 422


@pytest.mark.parametrize("amount", [1e3, 1000.0])
def test_a_number_with_no_fraction_is_the_integer_the_schema_admits(
    api: TestClient, amount: float
) -> None:
    register(api, "h1")
    r = api.post(
        "/v1/wallets/h1/top-ups",
        json={"transfer_id": "t1", "amount_tokens": amount},
        headers=OPERATOR,
    )
    assert r.status_code in (200, 201), r.text
    assert api.get("/v1/wallets/h1", headers=AUDITOR).json()["credits_posted_tokens"] == 1000


@pytest.mark.parametrize("proclivity", [True, "0.5"])
def test_a_probability_is_a_number_never_coerced(api: TestClient, proclivity: object) -> None:
    body = {"station_id": "h1", "station_type": "HDV", "proclivity": proclivity}
    assert api.post("/v1/vehicles", json=body, headers=OPERATOR).status_code == 422


@pytest.mark.parametrize("body", [b"{", b'{"station_id": "\xff"}', b"[" * 100_000 + b"]" * 100_000])
def test_a_body_the_json_parser_rejects_is_422_and_a_stranger_learns_nothing(
    api: TestClient, body: bytes
) -> None:
    json_type = {"content-type": "application/json"}
    known = api.post("/v1/vehicles", content=body, headers=OPERATOR | json_type)
    assert known.status_code == 422 and "JSON" in known.json()["detail"]
    stranger = {"Authorization": "Bearer not-a-credential"} | json_type
    unknown = api.post("/v1/vehicles", content=body, headers=stranger)
    assert unknown.status_code == 401 and unknown.headers["www-authenticate"] == "Bearer"


def test_405_lists_every_method_of_the_path(api: TestClient) -> None:
    r = api.delete("/v1/vehicles/h1", headers=OPERATOR)
    assert r.status_code == 405 and r.headers["allow"] == "GET, PUT"


def test_a_deeply_nested_frame_is_an_error_frame_and_the_stream_goes_on(
    api: TestClient,
) -> None:
    token = register(api, "h1")
    with api.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
        ws.send_text("[" * 100_000 + "]" * 100_000)
        assert ws.receive_json()["status"] in (413, 422)
        ws.send_text("[" * 5000 + "]" * 5000)
        assert ws.receive_json()["status"] == 422
        ws.send_json({"type": "report", "report": report(0.1)})
        assert ws.receive_json()["type"] == "ack"


def test_the_solvers_are_warm_before_the_service_says_ready(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "sp.sqlite3", warm_up_on_start=True)
    with TestClient(create_app(settings)) as api:
        housekeeping = api.app.state.housekeeping  # type: ignore[attr-defined]
        warm_before = housekeeping.warm
        status = api.get("/readyz").json()["status"]
        if warm_before:
            assert status == "ready"
        elif not housekeeping.warm:  # still warming after the answer: it said so
            assert status == "warming up"
        warm_up = housekeeping.loops.first()  # its first loop is the warm-up
        assert warm_up is not None and warm_up.get_name() == "housekeeping: _warm_up"
        api.portal.call(asyncio.wait_for, asyncio.shield(warm_up), 120)  # type: ignore[union-attr]
        assert housekeeping.warm and api.get("/readyz").json()["status"] == "ready"


# -- 5. a stalled writer ------------------------------------------------------------------


def test_a_held_lock_is_a_503_in_bounded_time_and_readiness_says_no_more(
    tmp_path: Path,
) -> None:
    from sqlalchemy import create_engine, text

    from tests.databases import postgres_schema

    with postgres_schema() as url:
        settings = make_settings(
            tmp_path / "unused.sqlite3", db_lock_timeout_ms=100, database_url=url
        )
        with TestClient(create_app(settings), raise_server_exceptions=False) as api:
            token = register(api, "h1")
            blocker = create_engine(url)
            with blocker.connect() as conn:
                conn.execute(text("LOCK TABLE sp_reports IN ACCESS EXCLUSIVE MODE"))
                r = api.post("/v1/vehicles/h1/reports", json=report(0.1), headers=token)
                assert r.status_code == 503 and int(r.headers["retry-after"]) >= 1
                assert "lock" in r.json()["detail"] and "SELECT" not in r.json()["detail"]
                conn.execute(text("LOCK TABLE alembic_version IN ACCESS EXCLUSIVE MODE"))
                ready = api.get("/readyz")
                assert ready.status_code == 503
                assert ready.json() == {"status": "database unreachable"}
                conn.rollback()
            blocker.dispose()
            assert api.post("/v1/vehicles/h1/reports", json=report(0.2), headers=token).is_success


def test_no_free_connection_is_a_503(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "sp.sqlite3", db_pool_size=1, db_pool_timeout_s=0.1)
    with TestClient(create_app(settings), raise_server_exceptions=False) as api:
        token = register(api, "h1")
        with planner(api).registry.engine.connect():  # the only connection, held
            r = api.post("/v1/vehicles/h1/reports", json=report(0.1), headers=token)
        assert r.status_code == 503 and "connection" in r.json()["detail"]
        assert api.post("/v1/vehicles/h1/reports", json=report(0.2), headers=token).is_success


def test_the_recheck_grid_is_the_multiples_of_the_period() -> None:
    assert recheck_delay(10.0, 2.0) == pytest.approx(2.0)  # on an instant: the next one
    assert recheck_delay(10.5, 2.0) == pytest.approx(1.5)
    assert recheck_delay(11.9, 2.0) == pytest.approx(0.1)
    assert recheck_delay(11.9999999, 2.0) == pytest.approx(2.0)  # woke early: the next
    assert all(0.0 < recheck_delay(t / 10, 2.0) <= 2.002 for t in range(100))
    assert all(
        (t / 10 + recheck_delay(t / 10, 2.0)) % 2.0 == pytest.approx(0.0, abs=1e-9)
        or (t / 10 + recheck_delay(t / 10, 2.0)) % 2.0 == pytest.approx(2.0)
        for t in range(100)
    )
