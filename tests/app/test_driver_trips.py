"""A period is a trip of its driver: a maneuver with ``driver_trips`` assesses each human
driver in the period that driver opened as it entered the road, carries its c_i on from
there, and the trip's close settles it wherever it was charged."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.sp import SocialPlanner
from ledger.schemas import AssessmentRow
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report
from tests.faults import dying_after

DELTA = 0.1
TOLL = 20


class Trips:
    """C behind U; human drivers h1, h2 (each on its own trip) and h3 (on none), all
    moving at constant speed from their place at t = 1 s; a roadside unit sees C (a
    maneuver that charges drivers on their trips starts only where C is corroborated)."""

    def __init__(self, client: TestClient) -> None:
        self.client = client
        self.tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
            **{h: register(client, h, proclivity=0.3) for h in ("h1", "h2", "h3")},
        }
        self.rsu = register(
            client, "R", "RSU", position={"x_m": 50.0, "y_m": -4.0}, sensor_range_m=300.0
        )
        self.road = {"C": (30.0, 0.0, 23.0), "U": (80.0, 0.0, 22.0)}
        self.c_seen_off_m: float | None = 0.0
        """Where the roadside unit sees C, from where C is (None: it does not see C)."""

    def enter(self, driver: str) -> None:
        """The driver enters the road: funded, and its trip opened (for no CAV)."""
        r = self.client.post(
            f"/v1/wallets/{driver}/top-ups",
            json={"transfer_id": f"t-{driver}", "amount_tokens": 100},
            headers=OPERATOR,
        )
        assert r.status_code in (200, 201), r.text
        trip = {"period_id": f"trip-{driver}", "tolls_tokens": {driver: TOLL}}
        r = self.client.post("/v1/periods", json=trip, headers=OPERATOR)
        assert r.status_code == 201, r.text

    def begin(self, drivers: list[str], road: dict[str, tuple[float, float, float]]) -> None:
        """The drivers enter, the road is as given at t = 1 s, C asks, and t_0 is ticked."""
        for driver in drivers:
            self.enter(driver)
        self.road |= road
        self.report_all(1.0)
        assert self.request().status_code == 201
        self.tick(0)

    def report_all(self, t: float) -> None:
        for vid, (x, y, v) in self.road.items():
            r = self.client.post(
                f"/v1/vehicles/{vid}/reports",
                json=report(t, x + v * (t - 1.0), y, v),
                headers=self.tokens[vid],
            )
            assert r.status_code == 200, r.text
        x, y, v = self.road["C"]
        c = {
            "station_id": "C",
            "position": {"x_m": x + v * (t - 1.0) + (self.c_seen_off_m or 0.0), "y_m": y},
            "speed_mps": v,
            "position_sigma_m": 0.1,
            "speed_sigma_mps": 0.1,
        }
        observed = [] if self.c_seen_off_m is None else [c]
        seen = report(t, 50.0, -4.0, 0.0) | {"observations": observed}
        r = self.client.post("/v1/vehicles/R/reports", json=seen, headers=self.rsu)
        assert r.status_code == 200, r.text

    def request(self, maneuver_id: str = "m1", **fields: Any) -> Any:
        body = {"maneuver_id": maneuver_id, "obstacle_id": "U", "driver_trips": True} | fields
        return self.client.post("/v1/maneuvers", json=body, headers=self.tokens["C"])

    def tick(self, k: int, maneuver_id: str = "m1", start_s: float = 1.0) -> dict[str, Any]:
        t = start_s + k * DELTA
        self.report_all(t)
        r = self.client.post(
            f"/v1/maneuvers/{maneuver_id}/ticks", json={"time_s": t}, headers=self.tokens["C"]
        )
        assert r.status_code == 200, r.text
        record: dict[str, Any] = r.json()["record"]
        return record

    def assessed(self, period_id: str) -> list[tuple[str, str, int]]:
        page = self.client.get(
            f"/v1/periods/{period_id}/assessments?limit=1000", headers=AUDITOR
        ).json()
        return [(a["maneuver_id"], a["vehicle_id"], a["k"]) for a in page["items"]]


@pytest.fixture
def trips(tmp_path: Path) -> Any:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        yield Trips(client)


def test_each_driver_is_assessed_in_its_own_trip_and_settled_when_it_leaves(
    trips: Trips,
) -> None:
    trips.enter("h1")
    trips.enter("h2")
    trips.road |= {"h1": (20.0, 4.0, 26.0), "h2": (60.0, 4.0, 26.0)}
    trips.report_all(1.0)
    r = trips.request()
    assert r.status_code == 201, r.text
    assert r.json()["period_id"] is None
    assert r.json()["trips"] == {}  # a vehicle is shown its own trip only (C has none)
    read = trips.client.get("/v1/maneuvers/m1", headers=AUDITOR).json()
    assert read["trips"] == {"h1": "trip-h1", "h2": "trip-h2"}
    own = trips.client.get("/v1/vehicles/h1/maneuvers", headers=trips.tokens["h1"]).json()
    assert own["items"][0]["trips"] == {"h1": "trip-h1"}
    for k in range(3):
        trips.tick(k)
    assert trips.assessed("trip-h1") == [("m1", "h1", k) for k in range(3)]
    assert trips.assessed("trip-h2") == [("m1", "h2", k) for k in range(3)]
    # h1 leaves the road: its trip is settled while the maneuver goes on
    settled = trips.client.post("/v1/periods/trip-h1/close", headers=OPERATOR)
    assert settled.status_code == 200, settled.text
    charged = settled.json()["charged_tokens"]["h1"]
    assert settled.json()["refunded_tokens"]["h1"] == TOLL - charged
    trips.tick(3)
    assert trips.assessed("trip-h1") == [("m1", "h1", k) for k in range(3)]  # no charge after
    assert trips.assessed("trip-h2")[-1] == ("m1", "h2", 3)
    wallet = trips.client.get("/v1/wallets/h1", headers=AUDITOR).json()
    assert wallet["available_tokens"] == 100 - charged
    assert trips.client.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]


def test_a_driver_on_no_trip_is_planned_around_and_cannot_block_the_lane_change(
    trips: Trips,
) -> None:
    """A registered driver that reports itself in range but holds no trip (an intruder,
    or a driver whose trip is another CAV's) is planned around, never measured or
    charged: it used to have the request refused (409), so any HDV could block a merge."""
    trips.enter("h1")
    trips.road |= {"h1": (20.0, 4.0, 26.0), "h3": (60.0, 4.0, 26.0)}
    trips.report_all(1.0)
    r = trips.request(period_id="trip-h1")
    assert r.status_code == 422 and "not both" in r.text, r.text
    # a trip opened for another CAV is not the driver's to use here
    register(trips.client, "C2", "CAV")
    trips.client.post(
        "/v1/wallets/h3/top-ups",
        json={"transfer_id": "t-h3", "amount_tokens": 50},
        headers=OPERATOR,
    )
    bound = {"period_id": "p-C2", "cav_id": "C2", "tolls_tokens": {"h3": 5}}
    assert trips.client.post("/v1/periods", json=bound, headers=OPERATOR).status_code == 201
    r = trips.request()
    assert r.status_code == 201, r.text
    assert "h3" in r.json()["participants"]
    record = trips.tick(0)
    assert "h3 is in S(t) on no open trip: planned around, not measured" in record["notes"]
    assert set(record["assessment"]["agents"]) >= {"h1"}
    assert "h3" not in record["assessment"]["agents"]
    for k in range(1, 4):
        assert "h3" not in trips.tick(k)["assessment"]["agents"]
    assert [a for a in trips.assessed("p-C2")] == []
    assert trips.assessed("trip-h1") == [("m1", "h1", k) for k in range(4)]


def test_c_i_is_carried_by_the_driver_from_its_trip_into_the_next_maneuver(
    trips: Trips,
) -> None:
    trips.enter("h1")
    trips.road |= {"h1": (20.0, 4.0, 26.0)}
    trips.report_all(1.0)
    assert trips.request().status_code == 201
    for k in range(3):
        trips.tick(k)
    sp: SocialPlanner = trips.client.app.state.planner  # type: ignore[attr-defined]
    left = sp.ledger.controller_state("trip-h1")
    assert trips.client.post("/v1/maneuvers/m1/abort", headers=OPERATOR).status_code == 200
    trips.report_all(1.0 + 3 * DELTA)
    assert trips.request("m2").status_code == 201
    seeded = sp.registry.maneuvers.get("m2").snapshot["compliance"]
    assert seeded["individual_cost"]["h1"] == left.individual_cost["h1"]
    assert seeded["compliance_avg"]["h1"] == left.compliance_avg["h1"]
    assert seeded["global_cost"] == left.global_cost
    trips.tick(0, "m2", start_s=1.0 + 3 * DELTA)
    assert trips.assessed("trip-h1")[-1] == ("m2", "h1", 0)


def test_a_driver_who_joins_is_measured_in_its_trip_one_on_none_is_planned_around(
    trips: Trips,
) -> None:
    trips.begin(["h1", "h2"], {"h1": (20.0, 4.0, 26.0)})
    trips.road |= {"h2": (100.0 - 2.6, 4.0, 26.0), "h3": (-20.0 - 2.6, 4.0, 26.0)}
    first = trips.tick(1)
    notes = " ".join(first["notes"])
    assert "h2 came into S(t): planned for from this tick" in notes
    assert "h3 came into S(t) on no open trip: planned around, not measured" in notes
    agents = first["assessment"]["agents"]
    assert "h2" in agents and "h3" not in agents
    maneuver = trips.client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
    assert maneuver["trips"] == {"h1": "trip-h1", "h2": "trip-h2"}
    trips.tick(2)
    assert trips.assessed("trip-h2") == [("m1", "h2", 1), ("m1", "h2", 2)]


def test_a_crash_in_one_trip_s_assessment_leaves_the_tick_absent_from_every_trip(
    trips: Trips, monkeypatch: pytest.MonkeyPatch
) -> None:
    trips.enter("h1")
    trips.enter("h2")
    trips.road |= {"h1": (20.0, 4.0, 26.0), "h2": (60.0, 4.0, 26.0)}
    trips.report_all(1.0)
    assert trips.request().status_code == 201
    trips.tick(0)
    sp: SocialPlanner = trips.client.app.state.planner  # type: ignore[attr-defined]
    real = sp.ledger.assessing

    def dies_after_the_first_trip(k: int, cost: float, groups: Any, **kwargs: Any) -> Any:
        if k == 1:  # trip-h1 written, then the process dies before the commit
            return dying_after(real(k, cost, {"trip-h1": groups["trip-h1"]}, **kwargs))
        return real(k, cost, groups, **kwargs)

    monkeypatch.setattr(sp.ledger, "assessing", dies_after_the_first_trip)
    trips.report_all(1.1)
    with pytest.raises(ConnectionError):  # neither stored nor assessed anywhere
        trips.client.post("/v1/maneuvers/m1/ticks", json={"time_s": 1.1}, headers=trips.tokens["C"])
    monkeypatch.setattr(sp.ledger, "assessing", real)
    assert sp.registry.maneuvers.get("m1").next_k == 1
    assert trips.assessed("trip-h1") == [("m1", "h1", 0)]
    assert trips.assessed("trip-h2") == [("m1", "h2", 0)]
    settled = trips.client.post("/v1/periods/trip-h2/close", headers=OPERATOR)
    assert settled.status_code == 200, settled.text
    trips.tick(1)  # decided again: h2's trip is closed and takes none of it
    assert trips.assessed("trip-h2") == [("m1", "h2", 0)]
    assert trips.assessed("trip-h1") == [("m1", "h1", 0), ("m1", "h1", 1)]  # once each
    assert trips.client.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]


def _planner(trips: Trips) -> SocialPlanner:
    sp: SocialPlanner = trips.client.app.state.planner  # type: ignore[attr-defined]
    return sp


def test_c_comes_from_the_region_and_c_i_from_each_driver_s_trip_joiners_too(
    trips: Trips,
) -> None:
    """Each driver's c_i and M-bar_i start where its trip left them, a driver who joins
    too; C is the region's (nothing closed there yet: C(0)), not any trip's."""
    for h in ("h1", "h2", "h3"):
        trips.enter(h)
    sp = _planner(trips)
    earlier = {"maneuver_id": "earlier"}
    sp.ledger.record_assessments(
        "trip-h2", 0, 0.2, [AssessmentRow("h2", 0.11, 0.5, 0.61, 0.4, 0.3)], **earlier
    )
    sp.ledger.record_assessments(
        "trip-h1", 0, 0.7, [AssessmentRow("h1", 0.22, 0.5, 0.72, 0.4, 0.3)], **earlier
    )
    sp.ledger.record_assessments(
        "trip-h3", 0, 0.9, [AssessmentRow("h3", 0.33, 0.5, 0.83, 0.4, 0.3)], **earlier
    )  # (h3's trip is not among the maneuver's at t_0: its C does not count)
    trips.road |= {"h1": (20.0, 4.0, 26.0), "h2": (60.0, 4.0, 26.0)}
    trips.report_all(1.0)
    assert trips.request().status_code == 201
    seeded = sp.registry.maneuvers.get("m1").snapshot["compliance"]
    start = sp.parameters.setup(sp.parameters.current()[1]).params.compliance
    assert seeded["global_cost"] == start.global_cost_initial  # not 0.7, trip-h1's
    assert start.global_cost_initial not in (0.2, 0.7, 0.9)
    assert {h: seeded["individual_cost"][h] for h in ("h1", "h2")} == {"h1": 0.22, "h2": 0.11}
    assert {h: seeded["compliance_avg"][h] for h in ("h1", "h2")} == {"h1": 0.72, "h2": 0.61}
    trips.tick(0)
    trips.road["h3"] = (100.0 - 2.6, 4.0, 26.0)
    joined = trips.tick(1)["assessment"]["agents"]["h3"]
    # its first update (eq. 2) starts from the 0.33 its trip left, not from c_i(0)
    fresh = sp.registry.maneuvers.get("m1").snapshot["compliance"]
    assert fresh["individual_cost"]["h3"] == joined["individual_cost"]
    assert trips.assessed("trip-h3")[-1] == ("m1", "h3", 1)
    start = sp.parameters.setup(sp.parameters.current()[1]).params.compliance
    assert joined["individual_cost"] != start.individual_cost_initial


def test_a_joiner_s_trip_survives_a_crash_and_a_driver_back_on_a_new_trip_pays_there(
    trips: Trips, monkeypatch: pytest.MonkeyPatch
) -> None:
    trips.begin(["h1", "h2"], {"h1": (20.0, 4.0, 26.0)})
    sp = _planner(trips)
    real = sp.ledger.assessing

    def dies_on_the_joiners_trip(k: int, cost: float, groups: Any, **kwargs: Any) -> Any:
        part = real(k, cost, groups, **kwargs)
        return dying_after(part) if "trip-h2" in groups else part

    monkeypatch.setattr(sp.ledger, "assessing", dies_on_the_joiners_trip)
    trips.road["h2"] = (100.0 - 2.6, 4.0, 26.0)  # h2 joins at k = 1
    trips.report_all(1.1)
    with pytest.raises(ConnectionError):  # h2 neither joined nor assessed
        trips.client.post("/v1/maneuvers/m1/ticks", json={"time_s": 1.1}, headers=trips.tokens["C"])
    monkeypatch.setattr(sp.ledger, "assessing", real)
    assert sp.registry.maneuvers.get("m1").participants == ["C", "U", "h1"]
    assert sp.registry.maneuvers.of_period("trip-h2") == []
    trips.tick(1)  # decided again: h2 joins, assessed in its trip
    settled = trips.client.post("/v1/periods/trip-h2/close", headers=OPERATOR)
    assert settled.status_code == 200, settled.text
    assert trips.assessed("trip-h2") == [("m1", "h2", 1)]  # found through its joiner's row
    # h2 leaves S(t) (far ahead), comes back on a new trip, and pays in that one
    trips.road["h2"] = (400.0, 4.0, 26.0)
    trips.tick(2)
    trip = {"period_id": "trip-h2b", "tolls_tokens": {"h2": TOLL}}
    assert trips.client.post("/v1/periods", json=trip, headers=OPERATOR).status_code == 201
    trips.road["h2"] = (100.0 - 2.6 - 0.3 * 26.0 + 0.3 * 22.0, 4.0, 26.0)  # back in range
    back = trips.tick(3)
    assert "h2" in back["assessment"]["agents"], back["notes"]
    read = trips.client.get("/v1/maneuvers/m1", headers=AUDITOR).json()
    assert read["trips"]["h2"] == "trip-h2b"
    assert trips.assessed("trip-h2b") == [("m1", "h2", 3)]
    assert trips.assessed("trip-h2") == [("m1", "h2", 1)]
    assert [m.maneuver_id for m in sp.registry.maneuvers.of_period("trip-h2b")] == ["m1"]
    assert trips.client.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]


def test_a_joiner_carries_c_i_from_the_maneuver_s_period_too(trips: Trips) -> None:
    """The one-period mode: a driver that joins starts where the period left it."""
    for h in ("h1", "h2"):
        r = trips.client.post(
            f"/v1/wallets/{h}/top-ups",
            json={"transfer_id": f"t-{h}", "amount_tokens": 100},
            headers=OPERATOR,
        )
        assert r.status_code in (200, 201), r.text
    period = {"period_id": "p1", "cav_id": "C", "tolls_tokens": {"h1": TOLL, "h2": TOLL}}
    assert trips.client.post("/v1/periods", json=period, headers=OPERATOR).status_code == 201
    sp = _planner(trips)
    sp.ledger.record_assessments(
        "p1", 0, 0.2, [AssessmentRow("h2", 0.11, 0.5, 0.61, 0.4, 0.3)], maneuver_id="earlier"
    )
    trips.road |= {"h1": (20.0, 4.0, 26.0)}
    trips.report_all(1.0)
    body = {"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"}
    assert (
        trips.client.post("/v1/maneuvers", json=body, headers=trips.tokens["C"]).status_code == 201
    )
    trips.tick(0)
    snapshot = sp.registry.maneuvers.get("m1").snapshot["compliance"]
    assert "h2" not in snapshot["individual_cost"]
    trips.road["h2"] = (100.0 - 2.6, 4.0, 26.0)
    joined = trips.tick(1)["assessment"]["agents"]["h2"]
    start = sp.parameters.setup(sp.parameters.current()[1]).params.compliance
    assert joined["individual_cost"] != start.individual_cost_initial
    assert trips.assessed("p1")[-1] == ("m1", "h2", 1)


def test_a_cav_nothing_corroborates_charges_nobody(trips: Trips) -> None:
    """A rogue CAV reporting itself where C is, with nobody seeing it there, cannot start
    a maneuver that charges drivers on their trips, nor one in a period any CAV may use."""
    trips.c_seen_off_m = 25.0  # the roadside unit sees C elsewhere
    trips.enter("h1")
    trips.road |= {"h1": (20.0, 4.0, 24.0)}
    trips.report_all(1.0)
    refused = trips.request()
    assert refused.status_code == 403
    assert "its report disagrees with what R observed" in refused.json()["detail"]
    trips.c_seen_off_m = None  # nobody sees C (the last observation is out of the window)
    trips.report_all(3.0)
    alone = trips.request()
    assert alone.status_code == 403 and "no other observer" in alone.json()["detail"]
    opened = trips.client.post(
        "/v1/periods", json={"period_id": "any", "tolls_tokens": {"h1": 1}}, headers=OPERATOR
    )
    assert opened.status_code == 201, opened.text
    in_period = trips.request(driver_trips=False, period_id="any")
    assert in_period.status_code == 403, in_period.text
    trips.c_seen_off_m = 0.0
    trips.report_all(5.0)
    assert trips.request().status_code == 201  # seen where it says: it may ask
