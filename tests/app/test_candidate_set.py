"""Step 4: S(t) re-formed at every tick from every vehicle in range, not frozen at t_0."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report

DELTA = 0.1


def _reporter(
    client: TestClient,
    tokens: dict[str, dict[str, str]],
    road: dict[str, tuple[float, float, float]],
    cavs: tuple[str, ...] = (),
) -> Callable[[float], None]:
    """``report_all(t)``: every vehicle of ``road`` (x, y, v at t = 1 s, changed in place
    by the test) reports its state at t, moving at constant speed; each of ``cavs``
    reports what it sees of the others (a maneuver in a period any CAV may use starts
    only where another source corroborates C's position)."""

    def at(vid: str, t: float) -> tuple[float, float, float]:
        x, y, v = road[vid]
        return x + v * (t - 1.0), y, v

    def report_all(t: float) -> None:
        for vid in road:
            x, y, v = at(vid, t)
            body = report(t, x, y, v)
            if vid in cavs:
                body["observations"] = [
                    {
                        "station_id": o,
                        "position": {"x_m": at(o, t)[0], "y_m": at(o, t)[1]},
                        "speed_mps": at(o, t)[2],
                        "position_sigma_m": 0.1,
                        "speed_sigma_mps": 0.1,
                    }
                    for o in cavs
                    if o != vid
                ]
            r = client.post(f"/v1/vehicles/{vid}/reports", json=body, headers=tokens[vid])
            assert r.status_code == 200, r.text

    return report_all


def test_vehicles_that_come_into_range_join_and_those_that_leave_are_released(
    tmp_path: Path,
) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
            "h1": register(client, "h1", proclivity=0.5),
            "h2": register(client, "h2", proclivity=0.5),
            "c2": register(client, "c2", "CAV"),
        }
        client.post(
            "/v1/wallets/h1/top-ups",
            json={"transfer_id": "t-h1", "amount_tokens": 50},
            headers=OPERATOR,
        )
        period = {"period_id": "p1", "cav_id": "C", "tolls_tokens": {"h1": 10}}
        assert client.post("/v1/periods", json=period, headers=OPERATOR).status_code == 201
        # at t_0 only h1 is in the fast lane within [x_C - L_r, x_U + L_f] = [-30, 140]
        road = {"C": (30.0, 0.0, 23.0), "U": (80.0, 0.0, 22.0), "h1": (20.0, 4.0, 26.0)}

        report_all = _reporter(client, tokens, road)

        def tick(k: int) -> dict[str, object]:
            report_all(1.0 + k * DELTA)
            r = client.post(
                "/v1/maneuvers/m1/ticks", json={"time_s": 1.0 + k * DELTA}, headers=tokens["C"]
            )
            assert r.status_code == 200, r.text
            record: dict[str, object] = r.json()["record"]
            return record

        report_all(1.0)
        r = client.post(
            "/v1/maneuvers",
            json={"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"},
            headers=tokens["C"],
        )
        assert r.status_code == 201 and r.json()["participants"] == ["C", "U", "h1"]
        tick(0)
        # h2 (a human driver with no toll in p1) and the CAV c2 come into range
        road |= {"h2": (100.0 - 26.0 * 0.1, 4.0, 26.0), "c2": (-20.0 - 27.0 * 0.1, 4.0, 27.0)}
        first = tick(1)
        notes = " ".join(first["notes"])  # type: ignore[arg-type]
        assert "h2 came into S(t) without a toll in period 'p1': planned around" in notes
        assert "c2 came into S(t): planned for from this tick" in notes
        maneuver = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
        assert maneuver["participants"] == ["C", "U", "h1", "c2", "h2"]
        agents = first["assessment"]["agents"]  # type: ignore[index]
        assert "c2" in agents and "h2" not in agents and "h1" in agents
        pushed = client.get("/v1/vehicles/h2/advice/m1", headers=tokens["h2"])
        assert pushed.status_code == 200  # h2 is told the plan it is planned around
        # h1 leaves the window ahead
        road["h1"] = (400.0, 4.0, 26.0)
        second = tick(2)
        assert "h1 left S(t): no longer planned for" in " ".join(second["notes"])  # type: ignore[arg-type]
        assert "h1" not in second["assessment"]["agents"]  # type: ignore[index]
        maneuver = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()
        assert maneuver["participants"] == ["C", "U", "c2", "h2"]
        with client.websocket_connect("/v1/vehicles/h1/stream", headers=tokens["h1"]) as h1:
            # no advice of a maneuver it has left: its own report is answered first
            h1.send_json({"type": "report", "report": report(1.25, 400.0, 4.0, 26.0)})
            assert h1.receive_json()["type"] == "ack"
        tick(3)
        assessed = client.get("/v1/periods/p1/assessments?limit=100", headers=AUDITOR).json()
        ks = sorted(a["k"] for a in assessed["items"] if a["vehicle_id"] == "h1")
        assert ks == [0, 1]  # measured while it was in S(t)
        assert {a["vehicle_id"] for a in assessed["items"]} == {"h1"}  # h2 is charged nothing
        own = client.get("/v1/vehicles/h2/maneuvers", headers=tokens["h2"]).json()["items"]
        assert [m["maneuver_id"] for m in own] == ["m1"]


def test_a_stream_that_reconnects_mid_maneuver_gets_the_latest_advice_at_once(
    tmp_path: Path,
) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
            "h1": register(client, "h1", proclivity=0.5),
        }
        road = {"C": (30.0, 0.0, 23.0), "U": (80.0, 0.0, 22.0), "h1": (20.0, 4.0, 26.0)}

        def report_all(t: float) -> None:
            for vid, (x, y, v) in road.items():
                r = client.post(
                    f"/v1/vehicles/{vid}/reports",
                    json=report(t, x + v * t, y, v),
                    headers=tokens[vid],
                )
                assert r.status_code == 200, r.text

        report_all(0.0)
        r = client.post(
            "/v1/maneuvers", json={"maneuver_id": "m1", "obstacle_id": "U"}, headers=tokens["C"]
        )
        assert r.status_code == 201
        for k in range(2):
            report_all(k * DELTA)
            t = client.post(
                "/v1/maneuvers/m1/ticks", json={"time_s": k * DELTA}, headers=tokens["C"]
            )
            assert t.status_code == 200
        with client.websocket_connect("/v1/vehicles/h1/stream", headers=tokens["h1"]) as h1:
            first = h1.receive_json()  # before any message of its own
        assert first["type"] == "advice" and first["pushed"] is True
        assert first["maneuver_id"] == "m1" and first["k"] == 1 and first["station_id"] == "h1"


def test_a_driver_is_measured_in_one_maneuver_at_a_time(tmp_path: Path) -> None:
    """Two CAVs' maneuvers at once with one human driver in both windows: the first one
    measures it, the second plans around it and says so (its toll is charged once)."""
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "D": register(client, "D", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
            "h1": register(client, "h1", proclivity=0.5),
        }
        client.post(
            "/v1/wallets/h1/top-ups",
            json={"transfer_id": "t-h1", "amount_tokens": 50},
            headers=OPERATOR,
        )
        period = {"period_id": "trip", "tolls_tokens": {"h1": 10}}  # any CAV's maneuvers
        assert client.post("/v1/periods", json=period, headers=OPERATOR).status_code == 201
        road = {
            "C": (30.0, 0.0, 23.0),
            "D": (0.0, 0.0, 23.0),
            "U": (80.0, 0.0, 22.0),
            "h1": (20.0, 4.0, 26.0),
        }

        report_all = _reporter(client, tokens, road, cavs=("C", "D"))  # C and D see each other

        def tick(maneuver: str, cav: str, k: int) -> dict[str, object]:
            r = client.post(
                f"/v1/maneuvers/{maneuver}/ticks",
                json={"time_s": 1.0 + k * DELTA},
                headers=tokens[cav],
            )
            assert r.status_code == 200, r.text
            record: dict[str, object] = r.json()["record"]
            return record

        report_all(1.0)
        for maneuver, cav in (("m1", "C"), ("m2", "D")):
            body = {"maneuver_id": maneuver, "obstacle_id": "U", "period_id": "trip"}
            r = client.post("/v1/maneuvers", json=body, headers=tokens[cav])
            assert r.status_code == 201, r.text
            assert "h1" in r.json()["participants"]
        first, second = tick("m1", "C", 0), tick("m2", "D", 0)
        assert "h1" in first["assessment"]["agents"]  # type: ignore[index]
        assert "h1" not in second["assessment"]["agents"]  # type: ignore[index]
        notes = " ".join(second["notes"])  # type: ignore[arg-type]
        assert "h1 takes part in another maneuver under way: planned around" in notes
        rows = client.get("/v1/periods/trip/assessments", headers=AUDITOR).json()["items"]
        assert [(a["maneuver_id"], a["vehicle_id"]) for a in rows] == [("m1", "h1")]


def test_an_intruder_without_a_toll_in_the_period_is_planned_around_not_refused(
    tmp_path: Path,
) -> None:
    """A registered driver reporting itself in range of a maneuver whose period does not
    hold it used to get the request refused (409 "in range but not in period"): any HDV
    could block a lane change. It is planned around instead, never measured or charged."""
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
            "h1": register(client, "h1", proclivity=0.5),
            "x": register(client, "x", proclivity=0.5),  # the intruder
        }
        client.post(
            "/v1/wallets/h1/top-ups",
            json={"transfer_id": "t-h1", "amount_tokens": 50},
            headers=OPERATOR,
        )
        period = {"period_id": "p1", "cav_id": "C", "tolls_tokens": {"h1": 10}}
        assert client.post("/v1/periods", json=period, headers=OPERATOR).status_code == 201
        road = {
            "C": (30.0, 0.0, 23.0),
            "U": (80.0, 0.0, 22.0),
            "h1": (20.0, 4.0, 26.0),
            "x": (60.0, 4.0, 26.0),
        }
        report_all = _reporter(client, tokens, road)
        report_all(1.0)
        body = {"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"}
        r = client.post("/v1/maneuvers", json=body, headers=tokens["C"])
        assert r.status_code == 201, r.text
        assert "x" in r.json()["participants"]
        for k in range(3):
            report_all(1.0 + k * DELTA)
            tick = {"time_s": 1.0 + k * DELTA}
            r = client.post("/v1/maneuvers/m1/ticks", json=tick, headers=tokens["C"])
            assert r.status_code == 200, r.text
            record = r.json()["record"]
            assert set(record["assessment"]["agents"]) == {"C", "h1"}, record["assessment"]
            assert "x" in record["references"]  # planned around: it is given a reference
        assert (
            "x is in S(t) without a toll in period 'p1': planned around, not measured"
            in (
                client.get("/v1/maneuvers/m1/ticks?limit=1", headers=AUDITOR).json()["items"][0][
                    "record"
                ]["notes"]
            )
        )


@pytest.mark.parametrize("mode", ["paper", "traffic"])
def test_a_truck_that_merged_joins_s_t_in_the_traffic_mode_only(tmp_path: Path, mode: str) -> None:
    """A truck (station type obstacle) that comes into the fast lane of the window after
    t_0: in the traffic mode it joins S(t), planned around (predicted: no reference, not
    measured); the paper's S(t) takes road users only, as before."""
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {
            "C": register(client, "C", "CAV", desired_speed_mps=30.0),
            "U": register(client, "U", "obstacle"),
            "h1": register(client, "h1", proclivity=0.5),
            "T": register(client, "T", "obstacle"),
        }
        config = {"maneuver": {"planner_mode": mode}}
        assert client.put("/v1/config", json=config, headers=OPERATOR).status_code == 200
        road = {"C": (30.0, 0.0, 23.0), "U": (80.0, 0.0, 22.0), "h1": (20.0, 4.0, 26.0)}
        report_all = _reporter(client, tokens, road)
        report_all(1.0)
        body = {"maneuver_id": "m1", "obstacle_id": "U"}
        r = client.post("/v1/maneuvers", json=body, headers=tokens["C"])
        assert r.status_code == 201 and r.json()["participants"] == ["C", "U", "h1"], r.text
        records = []
        for k in range(3):
            if k == 1:  # the truck has merged into the fast lane, 20 m ahead of C
                road["T"] = (50.0 - 20.0 * 0.1, 4.0, 20.0)
            report_all(1.0 + k * DELTA)
            tick = {"time_s": 1.0 + k * DELTA}
            r = client.post("/v1/maneuvers/m1/ticks", json=tick, headers=tokens["C"])
            assert r.status_code == 200, r.text
            records.append(r.json()["record"])
        participants = client.get("/v1/maneuvers/m1", headers=OPERATOR).json()["participants"]
        notes = " ".join(records[1]["notes"])
        assert all("T" not in rec["references"] for rec in records)
        assert all("T" not in rec["assessment"]["agents"] for rec in records)
        if mode == "traffic":
            assert "T came into S(t): planned around, predicted" in notes
            assert participants == ["C", "U", "h1", "T"]
        else:
            assert "T came into S(t)" not in notes and participants == ["C", "U", "h1"]
