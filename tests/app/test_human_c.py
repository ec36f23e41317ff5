"""A human driver as C (the closing lane's drivers advised, issue 28): in the planner's
traffic mode a human driver's own app asks for its lane change, and the SP measures and
tolls C's deviation like any other driver's; in the paper's mode, and for any station
that is not a road user, the request is refused with a reason."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report
from tests.app.test_driver_trips import DELTA, TOLL, Trips

TRAFFIC = {"maneuver": {"planner_mode": "traffic"}}


class HumanTrips(Trips):
    """The road of ``Trips`` with C a human driver (proclivity 0.3) in the slow lane."""

    def __init__(self, client: TestClient) -> None:
        super().__init__(client)
        self.tokens["D"] = register(client, "D", proclivity=0.3, desired_speed_mps=30.0)
        self.road["D"] = self.road.pop("C")  # (the CAV C stays off the road)

    def report_all(self, t: float) -> None:
        """Every road user's report, and the roadside unit's, which sees D where it is."""
        for vid, (x, y, v) in self.road.items():
            r = self.client.post(
                f"/v1/vehicles/{vid}/reports",
                json=report(t, x + v * (t - 1.0), y, v),
                headers=self.tokens[vid],
            )
            assert r.status_code == 200, r.text
        x, y, v = self.road["D"]
        seen = {
            "station_id": "D",
            "position": {"x_m": x + v * (t - 1.0), "y_m": y},
            "speed_mps": v,
            "position_sigma_m": 0.1,
            "speed_sigma_mps": 0.1,
        }
        body = report(t, 50.0, -4.0, 0.0) | {"observations": [seen]}
        r = self.client.post("/v1/vehicles/R/reports", json=body, headers=self.rsu)
        assert r.status_code == 200, r.text

    def request(self, maneuver_id: str = "m1", **fields: Any) -> Any:
        body = {"maneuver_id": maneuver_id, "obstacle_id": "U", "driver_trips": True} | fields
        return self.client.post("/v1/maneuvers", json=body, headers=self.tokens["D"])

    def tick_as(self, k: int, maneuver_id: str = "m1") -> dict[str, Any]:
        t = 1.0 + k * DELTA
        self.report_all(t)
        r = self.client.post(
            f"/v1/maneuvers/{maneuver_id}/ticks", json={"time_s": t}, headers=self.tokens["D"]
        )
        assert r.status_code == 200, r.text
        record: dict[str, Any] = r.json()["record"]
        return record

    def configure(self, values: dict[str, Any]) -> None:
        r = self.client.put("/v1/config", json=values, headers=OPERATOR)
        assert r.status_code == 200, r.text


@pytest.fixture
def humans(tmp_path: Path) -> Any:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        yield HumanTrips(client)


def test_a_human_driver_may_not_ask_in_the_papers_mode(humans: HumanTrips) -> None:
    humans.enter("D")
    humans.report_all(1.0)
    r = humans.request()
    assert r.status_code == 403, r.text
    assert "only in the planner's traffic mode" in r.json()["detail"]


def test_no_station_but_a_road_user_may_ask(humans: HumanTrips) -> None:
    """A roadside unit (which relays the drivers' reports) and a slow vehicle cannot ask,
    in either mode: a human driver's request is its own app's, for itself."""
    humans.configure(TRAFFIC)
    humans.report_all(1.0)
    body = {"maneuver_id": "m1", "obstacle_id": "U", "driver_trips": True}
    for station in ("R", "U"):
        headers = humans.rsu if station == "R" else humans.tokens["U"]
        r = humans.client.post("/v1/maneuvers", json=body, headers=headers)
        assert r.status_code == 403, r.text
        assert "cannot request a cooperative lane change" in r.json()["detail"]


def test_a_human_driver_without_a_toll_is_refused(humans: HumanTrips) -> None:
    humans.configure(TRAFFIC)
    humans.report_all(1.0)
    r = humans.request()
    assert r.status_code == 409, r.text
    assert "no toll where this maneuver assesses it" in r.json()["detail"]


def test_a_human_c_is_measured_and_tolled_in_its_own_trip(humans: HumanTrips) -> None:
    """D asks for itself; the SP plans its merge (a reference for D), measures D against
    it (D drives on at its own speed) and charges D's trip like h1's; the trips' close
    settles every token (charged + refunded = the toll; the ledger verifies)."""
    humans.configure(TRAFFIC)
    humans.enter("D")
    humans.enter("h1")
    humans.road |= {"h1": (20.0, 4.0, 26.0)}
    humans.report_all(1.0)
    r = humans.request()
    assert r.status_code == 201, r.text
    assert r.json()["cav_id"] == "D"
    records = [humans.tick_as(k) for k in range(6)]
    assert all("D" in rec["references"] for rec in records[:1])
    agents = [rec["assessment"]["agents"] for rec in records]
    assert all({"D", "h1"} <= set(a) for a in agents)
    assert max(a["D"]["error"] for a in agents) > 0.0  # its deviation measured
    assert humans.assessed("trip-D") == [("m1", "D", k) for k in range(6)]
    # a second request while its maneuver is under way is refused (one at a time)
    again = humans.request("m2")
    assert again.status_code == 409, again.text
    assert humans.client.post("/v1/maneuvers/m1/abort", headers=OPERATOR).status_code == 200
    wallets_before = {v: _available(humans, v) for v in ("D", "h1")}
    for driver in ("D", "h1"):
        settled = humans.client.post(f"/v1/periods/trip-{driver}/close", headers=OPERATOR)
        assert settled.status_code == 200, settled.text
        charged = settled.json()["charged_tokens"].get(driver, 0)
        refunded = settled.json()["refunded_tokens"][driver]
        assert charged + refunded == TOLL
        assert _available(humans, driver) == wallets_before[driver] + refunded
        assert _available(humans, driver) == 100 - charged
    verify = humans.client.get("/v1/ledger/verify", headers=AUDITOR).json()
    assert verify["clean"], verify


def test_a_driver_in_another_maneuver_cannot_ask(humans: HumanTrips) -> None:
    """h1, a participant of D's maneuver, asks for one of its own: refused while D's is
    under way (a driver is measured in one maneuver at a time)."""
    humans.configure(TRAFFIC)
    for driver in ("D", "h1"):
        humans.enter(driver)
    humans.road |= {"h1": (20.0, 4.0, 26.0)}
    humans.report_all(1.0)
    assert humans.request().status_code == 201
    body = {"maneuver_id": "h1.m1", "obstacle_id": "U", "driver_trips": True}
    r = humans.client.post("/v1/maneuvers", json=body, headers=humans.tokens["h1"])
    assert r.status_code == 409, r.text
    assert "takes part in maneuver 'm1'" in r.json()["detail"]


def _available(humans: HumanTrips, vehicle_id: str) -> int:
    wallet = humans.client.get(f"/v1/wallets/{vehicle_id}", headers=AUDITOR).json()
    tokens: int = wallet["available_tokens"]
    return tokens
