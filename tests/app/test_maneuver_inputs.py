"""What a maneuver makes of the vehicles' reports, the period and the registry: the state
at t_k, who takes part, what is frozen at t_0, and a tick a crash cut short decided again."""

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.sp import SocialPlanner
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register
from tests.app.roads import Road
from tests.databases import FakeClock
from tests.faults import dying_after


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def api(tmp_path: Path, clock: FakeClock) -> Iterator[TestClient]:
    settings = make_settings(tmp_path / "sp.sqlite3", max_active_maneuvers_per_cav=5)
    app = create_app(settings, clock=clock)
    with TestClient(app, raise_server_exceptions=False) as test_client:
        yield test_client


def _cruise_b_to_t1(road: Road, b_first_report: float) -> Any:
    """B cruises exactly on its reference; its reports for t = 0.1 and 0.2 both arrive
    before C's tick at t = 0.1. Returns that tick."""
    road.send("B", 0.0, -50.0, 4.0, 28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 25.0)
    assert road.start("p1").status_code == 201
    first = road.tick(0.0)
    assert first.status_code == 200, first.text
    reference = first.json()["record"]["references"]["B"]
    x1 = reference["x0_m"] + 28.0 * 0.1 + 0.5 * reference["accel_mps2"][0] * 0.01
    v1 = 28.0 + reference["accel_mps2"][0] * 0.1
    road.send("B", b_first_report, x1 + 28.0 * (b_first_report - 0.1), 4.0, v1)
    road.send("B", 0.2, x1 + 2.8, 4.0, v1)
    road.send("C", 0.1, 2.5, 0.0, 25.0)
    road.send("U", 0.1, 42.5, 0.0, 25.0)
    return road.tick(0.1)


@pytest.mark.parametrize("b_first_report", [0.1, 0.08])
def test_the_tick_uses_the_report_nearest_t_k_not_a_later_one(
    api: TestClient, b_first_report: float
) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    second = _cruise_b_to_t1(road, b_first_report)
    assert second.status_code == 200, second.text
    agents = second.json()["record"]["assessment"]["agents"]
    # B did what it was asked: measured at t_1 (its t = 0.08 report carried 20 ms on), it
    # deviates by rounding only, never by the 2.8 m it drove until its t = 0.2 report
    assert agents["B"]["error"] < 0.05
    assert agents["B"]["compliance"] > 0.75
    assessments = api.get("/v1/periods/p1/assessments", headers=AUDITOR).json()["items"]
    assert [a["charge_tokens"] for a in assessments if a["vehicle_id"] == "B"] == [0, 0]


def test_a_vehicle_that_skipped_t_k_is_predicted_and_noted(api: TestClient) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.send("B", 0.0, -50.0, 4.0, 28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 25.0)
    assert road.start().status_code == 201
    assert road.tick(0.0).status_code == 200
    road.send("B", 0.3, -50.0 + 8.4, 4.0, 28.0)  # nothing for t = 0.1
    road.send("C", 0.1, 2.5, 0.0, 25.0)
    road.send("U", 0.1, 42.5, 0.0, 25.0)
    second = road.tick(0.1)
    assert second.status_code == 200, second.text
    assert any("predicted" in note and "B" in note for note in second.json()["record"]["notes"])


@pytest.mark.slow
def test_c_at_standstill_is_an_answer_not_a_server_error(api: TestClient) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 16.3, 0.0, 30.0)
    road.send("B", 0.0, -400.0, 8.0, 25.0)  # another lane: not a participant
    assert road.start().status_code == 201
    assert road.tick(0.0).status_code == 200
    road.send("C", 0.1, 2.5, 0.0, 0.0)
    road.send("U", 0.1, 19.3, 0.0, 30.0)
    second = road.tick(0.1)
    assert second.status_code == 200, second.text
    assert not second.json()["lateral_go"]


def test_page_parameters_are_bounded(api: TestClient) -> None:
    road = Road(api)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 20.0)
    assert road.start().status_code == 201
    for params in ({"after_k": 10**30}, {"limit": 10**30}, {"limit": 0}, {"after_k": -2}):
        r = api.get("/v1/maneuvers/m1/ticks", params=params, headers=AUDITOR)
        assert r.status_code == 422, (params, r.text)


def test_a_human_in_range_but_not_in_the_period_is_planned_around_and_not_charged(
    api: TestClient,
) -> None:
    """A driver without a toll in the period cannot block the request (it used to be
    refused, 409): it is planned around and never measured."""
    road = Road(api)
    a = register(api, "A", "HDV")
    road.auth["A"] = a
    road.fund_and_open({"A": 10})
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 20.0)
    road.send("A", 0.0, 30.0, 4.0, 28.0)
    road.send("B", 0.0, -10.0, 4.0, 28.0)
    r = road.start("p1")
    assert r.status_code == 201 and "B" in r.json()["participants"], r.text
    record = road.tick(0.0).json()["record"]
    assert (
        "B is in S(t) without a toll in period 'p1': planned around, not measured"
        in (record["notes"])
    )
    assert "B" not in record["assessment"]["agents"]
    assert "A" in record["assessment"]["agents"]


def test_a_period_without_human_participants_ticks(api: TestClient) -> None:
    road = Road(api, b_type="CAV", desired_speed_mps=30.0)
    road.fund_and_open({"B": 0})
    road.send("B", 0.0, 10.0, 4.0, 28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 20.0)
    started = road.start("p1")
    assert started.status_code == 201 and "B" in started.json()["participants"]
    assert road.tick(0.0).status_code == 200


def test_a_vehicle_silent_since_long_before_t_0_takes_no_part(
    api: TestClient, clock: FakeClock
) -> None:
    road = Road(api)
    road.send("B", 0.0, 2990.0, 4.0, 28.0)  # its only report, 100 s before t_0
    clock.now += 100.0
    road.send("C", 100.0, 3000.0, 0.0, 25.0)
    road.send("U", 100.0, 3040.0, 0.0, 20.0)
    started = road.start()
    assert started.status_code == 201 and started.json()["participants"] == ["C", "U"]
    assert road.tick(100.0).status_code == 200
    # the slow vehicle itself must have been heard from at t_0
    clock.now += 100.0
    road.send("C", 200.0, 6000.0, 0.0, 25.0)
    r = api.post(
        "/v1/maneuvers", json={"maneuver_id": "m2", "obstacle_id": "U"}, headers=road.auth["C"]
    )
    assert r.status_code == 409 and "t_0" in r.json()["detail"], r.text


def test_desired_speed_and_proclivity_stay_as_they_were_at_t_0(api: TestClient) -> None:
    road = Road(api, proclivity=0.3)  # no desired speed: its speed at t_0
    road.send("B", 0.0, -20.0, 4.0, 26.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 20.0)
    assert road.start().status_code == 201
    sp: SocialPlanner = api.app.state.planner  # type: ignore[attr-defined]
    assert road.tick(0.0).status_code == 200
    r = api.put(
        "/v1/vehicles/B", json={"desired_speed_mps": 35.0, "proclivity": 0.9}, headers=OPERATOR
    )
    assert r.status_code == 200, r.text
    road.send("B", 0.1, -20.0 + 2.4, 4.0, 22.0)
    road.send("C", 0.1, 2.5, 0.0, 25.0)
    road.send("U", 0.1, 42.0, 0.0, 20.0)
    assert road.tick(0.1).status_code == 200
    stored = sp.registry.maneuvers.get("m1").snapshot["vehicles"]
    b = next(v for v in stored if v["vehicle_id"] == "B")
    assert (b["desired_speed_mps"], b["proclivity"]) == (26.0, 0.3)


def _dies_in_assessment(sp: SocialPlanner, monkeypatch: pytest.MonkeyPatch, k: int) -> list[int]:
    """The process dies in the assessment of tick ``k`` the first time (its ledger rows
    written, not committed); the ks it died at."""
    real = sp.ledger.assessing
    died: list[int] = []

    def dying(tick: int, *args: Any, **kwargs: Any) -> Any:
        part = real(tick, *args, **kwargs)
        if tick == k and not died:
            died.append(tick)
            return dying_after(part)
        return part

    monkeypatch.setattr(sp.ledger, "assessing", dying)
    return died


def test_a_crash_in_a_tick_s_assessment_leaves_no_tick_and_the_retry_decides_it_whole(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    sp: SocialPlanner = api.app.state.planner  # type: ignore[attr-defined]
    died = _dies_in_assessment(sp, monkeypatch, 0)
    road.send("B", 0.0, -50.0, 4.0, 28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 25.0)
    assert road.start("p1").status_code == 201
    assert road.tick(0.0).status_code == 500 and died == [0]  # neither stored nor assessed
    assert sp.registry.maneuvers.get("m1").next_k == 0
    assert sp.registry.maneuvers.ticks("m1") == []
    assert api.get("/v1/periods/p1/assessments", headers=AUDITOR).json()["items"] == []
    again = road.tick(0.0)  # the CAV retries t_0: decided again, stored and assessed
    assert again.status_code == 200, again.text
    items = api.get("/v1/periods/p1/assessments", headers=AUDITOR).json()["items"]
    assert [(a["k"], a["vehicle_id"]) for a in items] == [(0, "B")]
    assert road.tick(0.0).status_code == 200  # a replay of the stored tick charges nothing
    died = _dies_in_assessment(sp, monkeypatch, 1)
    road.send("B", 0.1, -47.2, 4.0, 28.0)
    road.send("C", 0.1, 2.5, 0.0, 25.0)
    road.send("U", 0.1, 42.5, 0.0, 25.0)
    assert road.tick(0.1).status_code == 500 and died == [1]
    road.send("B", 0.2, -44.4, 4.0, 28.0)
    road.send("C", 0.2, 5.0, 0.0, 25.0)
    road.send("U", 0.2, 45.0, 0.0, 25.0)
    skipped = road.tick(0.2)  # t_1 is not stored: the CAV must tick it first
    assert skipped.status_code == 409 and "k = 1" in skipped.json()["detail"], skipped.text
    assert road.tick(0.1).status_code == 200
    assert road.tick(0.2).status_code == 200
    items = api.get("/v1/periods/p1/assessments", headers=AUDITOR).json()["items"]
    assert [a["k"] for a in items] == [0, 1, 2]
    assert [t.k for t in sp.registry.maneuvers.ticks("m1")] == [0, 1, 2]
    assert api.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]


def _drive(road: Road, ticks: int, start_k: int = 0) -> list[int]:
    """Report (at t_0 the reports the request used) and tick t_k for k = start_k ..
    start_k + ticks - 1; the statuses."""
    statuses = []
    for k in range(start_k, start_k + ticks):
        t = round(0.1 * k, 10)
        if k > 0:
            road.send("B", t, -50.0 + 28.0 * t, 4.0, 28.0)
            road.send("C", t, 25.0 * t, 0.0, 25.0)
            road.send("U", t, 40.0 + 25.0 * t, 0.0, 25.0)
        statuses.append(road.tick(t).status_code)
    return statuses


def test_a_period_is_a_trip_that_many_maneuvers_assess_in(api: TestClient) -> None:
    """Two maneuvers one after another in one period: each numbers its ticks from 0, the
    second starts from the feedback state the first left (C and B's c_i, M-bar_i), and a
    closed period takes no maneuver."""
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    road.send("B", 0.0, -50.0, 4.0, 28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 25.0)
    assert road.start("p1").status_code == 201
    assert _drive(road, 2, start_k=0) == [200, 200]
    sp: SocialPlanner = api.app.state.planner  # type: ignore[attr-defined]
    left = sp.ledger.controller_state("p1")
    assert left.maneuver_id == "m1" and left.k == 1
    assert api.post("/v1/maneuvers/m1/abort", headers=OPERATOR).status_code == 200
    second = {"maneuver_id": "m2", "obstacle_id": "U", "period_id": "p1"}
    r = api.post("/v1/maneuvers", json=second, headers=road.auth["C"])
    assert r.status_code == 201, r.text
    seeded = sp.registry.maneuvers.get("m2").snapshot["compliance"]
    assert seeded["global_cost"] == left.global_cost
    assert seeded["individual_cost"]["B"] == left.individual_cost["B"]
    assert seeded["compliance_avg"]["B"] == left.compliance_avg["B"]
    for k, t in ((0, 0.1), (1, 0.2)):
        if k:
            road.send("B", t, -50.0 + 28.0 * t, 4.0, 28.0)
            road.send("C", t, 25.0 * t, 0.0, 25.0)
            road.send("U", t, 40.0 + 25.0 * t, 0.0, 25.0)
        tick = api.post("/v1/maneuvers/m2/ticks", json={"time_s": t}, headers=road.auth["C"])
        assert tick.status_code == 200, tick.text
    rows = api.get("/v1/periods/p1/assessments", headers=OPERATOR).json()["items"]
    assert [(a["maneuver_id"], a["k"]) for a in rows] == [
        ("m1", 0),
        ("m1", 1),
        ("m2", 0),
        ("m2", 1),
    ]
    history = api.get("/v1/periods/p1/controller?maneuver_id=m2", headers=OPERATOR).json()
    assert [(t["maneuver_id"], t["k"]) for t in history["items"]] == [("m2", 0), ("m2", 1)]
    charged = sum(a["charge_tokens"] for a in rows)
    settled = api.post("/v1/periods/p1/close", headers=OPERATOR).json()
    assert settled["refunded_tokens"]["B"] == 20 - charged
    r = api.post(
        "/v1/periods",
        json={"period_id": "p2", "tolls_tokens": {"B": 5}},  # no CAV: any CAV's maneuvers
        headers=OPERATOR,
    )
    assert r.status_code == 201, r.text
    assert api.post("/v1/periods/p2/close", headers=OPERATOR).status_code == 200
    closed = second | {"maneuver_id": "m3", "period_id": "p2"}
    r = api.post("/v1/maneuvers", json=closed, headers=road.auth["C"])
    assert r.status_code == 409 and "closed" in r.json()["detail"], r.text


def test_the_last_tick_of_a_maneuver_a_crash_cut_short_is_decided_again_whole(
    api: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    # T = 0.2 s and no gap: the maneuver fails at its third tick (k = 2)
    r = api.put("/v1/config", json={"maneuver": {"maneuver_time_max_s": 0.2}}, headers=OPERATOR)
    assert r.status_code == 200, r.text
    road = Road(api, desired_speed_mps=28.0)
    road.fund_and_open({"B": 20})
    sp: SocialPlanner = api.app.state.planner  # type: ignore[attr-defined]
    died = _dies_in_assessment(sp, monkeypatch, 2)
    road.send("B", 0.0, -50.0, 4.0, 28.0)
    road.send("C", 0.0, 0.0, 0.0, 25.0)
    road.send("U", 0.0, 40.0, 0.0, 25.0)
    assert road.start("p1").status_code == 201
    assert _drive(road, 3) == [200, 200, 500] and died == [2]
    assert api.get("/v1/maneuvers/m1", headers=AUDITOR).json()["phase"] != "failed"
    assert road.tick(0.2).status_code == 200  # the retry: the last tick, whole
    assert road.tick(0.3).status_code == 409  # k = 3: the maneuver has ended
    assert api.get("/v1/maneuvers/m1", headers=AUDITOR).json()["phase"] == "failed"
    items = api.get("/v1/periods/p1/assessments", headers=AUDITOR).json()["items"]
    assert [a["k"] for a in items] == [0, 1, 2]
