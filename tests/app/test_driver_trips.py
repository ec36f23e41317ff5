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
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report

DELTA = 0.1
TOLL = 20


class Trips:
    """C behind U; human drivers h1, h2 (each on its own trip) and h3 (on none), all
    moving at constant speed from their place at t = 1 s."""

    def __init__(self, client: TestClient) -> None:
        self.client = client
        self.tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
            **{h: register(client, h, proclivity=0.3) for h in ("h1", "h2", "h3")},
        }
        self.road = {"C": (30.0, 0.0, 23.0), "U": (80.0, 0.0, 22.0)}

    def enter(self, driver: str) -> None:
        """The driver enters the road: funded, and its trip opened (for no CAV)."""
        r = self.client.post(
            f"/v1/wallets/{driver}/top-ups",
            json={"transfer_id": f"t-{driver}", "amount_tokens": 100}, headers=OPERATOR,
        )  # fmt: skip
        assert r.status_code in (200, 201), r.text
        trip = {"period_id": f"trip-{driver}", "tolls_tokens": {driver: TOLL}}
        r = self.client.post("/v1/periods", json=trip, headers=OPERATOR)
        assert r.status_code == 201, r.text

    def report_all(self, t: float) -> None:
        for vid, (x, y, v) in self.road.items():
            r = self.client.post(
                f"/v1/vehicles/{vid}/reports", json=report(t, x + v * (t - 1.0), y, v),
                headers=self.tokens[vid],
            )  # fmt: skip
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
    assert r.json()["trips"] == {"h1": "trip-h1", "h2": "trip-h2"}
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


def test_a_driver_on_no_trip_is_named_and_both_places_at_once_are_refused(
    trips: Trips,
) -> None:
    trips.enter("h1")
    trips.road |= {"h1": (20.0, 4.0, 26.0), "h3": (60.0, 4.0, 26.0)}
    trips.report_all(1.0)
    r = trips.request()
    assert r.status_code == 409 and "['h3']" in r.json()["detail"], r.text
    assert "no open trip" in r.json()["detail"]
    r = trips.request(period_id="trip-h1")
    assert r.status_code == 422 and "not both" in r.text, r.text
    # a trip opened for another CAV is not the driver's to use here
    register(trips.client, "C2", "CAV")
    trips.client.post(
        "/v1/wallets/h3/top-ups", json={"transfer_id": "t-h3", "amount_tokens": 50},
        headers=OPERATOR,
    )  # fmt: skip
    bound = {"period_id": "p-C2", "cav_id": "C2", "tolls_tokens": {"h3": 5}}
    assert trips.client.post("/v1/periods", json=bound, headers=OPERATOR).status_code == 201
    r = trips.request()
    assert r.status_code == 409 and "['h3']" in r.json()["detail"], r.text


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
    trips.enter("h1")
    trips.enter("h2")
    trips.road |= {"h1": (20.0, 4.0, 26.0)}
    trips.report_all(1.0)
    assert trips.request().status_code == 201
    trips.tick(0)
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


def test_closing_a_trip_first_assesses_a_tick_a_crash_left_unassessed(
    trips: Trips, monkeypatch: pytest.MonkeyPatch
) -> None:
    trips.enter("h1")
    trips.enter("h2")
    trips.road |= {"h1": (20.0, 4.0, 26.0), "h2": (60.0, 4.0, 26.0)}
    trips.report_all(1.0)
    assert trips.request().status_code == 201
    trips.tick(0)
    sp: SocialPlanner = trips.client.app.state.planner  # type: ignore[attr-defined]
    real = sp.ledger.record_assessments

    def dies_after_the_first_trip(period_id: str, k: int, *args: Any, **kwargs: Any) -> Any:
        if k == 1 and period_id == "trip-h2":
            raise ConnectionError("the process died here")
        return real(period_id, k, *args, **kwargs)

    monkeypatch.setattr(sp.ledger, "record_assessments", dies_after_the_first_trip)
    trips.report_all(1.1)
    with pytest.raises(ConnectionError):  # stored, and assessed in trip-h1 only
        trips.client.post("/v1/maneuvers/m1/ticks", json={"time_s": 1.1}, headers=trips.tokens["C"])
    monkeypatch.setattr(sp.ledger, "record_assessments", real)
    sp.maneuvers._assessed.clear()  # a new process: it remembers nothing
    assert trips.assessed("trip-h2") == [("m1", "h2", 0)]
    settled = trips.client.post("/v1/periods/trip-h2/close", headers=OPERATOR)
    assert settled.status_code == 200, settled.text
    assert trips.assessed("trip-h2") == [("m1", "h2", 0), ("m1", "h2", 1)]
    assert trips.assessed("trip-h1") == [("m1", "h1", 0), ("m1", "h1", 1)]  # once each
    assert trips.client.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]
