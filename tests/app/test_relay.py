"""A relay's batch: many vehicles' reports in one request, each checked as the vehicle's
own call would be (its credential, its kind, its clock), the others of the batch stored."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from app.errors import Overloaded
from app.main import create_app
from tests.app.conftest import OPERATOR, make_settings, register, report


def _item(vid: str, tokens: dict[str, dict[str, str]], **state: Any) -> dict[str, Any]:
    credential = tokens[vid]["Authorization"].removeprefix("Bearer ")
    return {"station_id": vid, "credential": credential, "report": report(**state)}


def test_a_relay_stores_many_vehicles_reports_each_checked_as_its_own(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {
            "C": register(client, "C", "CAV"),
            "h1": register(client, "h1", proclivity=0.5),
            "h2": register(client, "h2", proclivity=0.5),
        }
        batch = [
            _item("C", tokens, t=1.0, x=30.0, y=0.0, v=23.0),
            _item("h1", tokens, t=1.0, x=20.0, y=4.0, v=26.0),
            _item("h2", tokens, t=1.0, x=60.0, y=4.0, v=26.0),
        ]
        r = client.post("/v1/relay/reports", json={"reports": batch}, headers=OPERATOR)
        assert r.status_code == 200, r.text
        assert r.json() == {"stored": 3, "ignored": 0, "refused": []}
        latest = client.app.state.planner.registry.reports.latest()  # type: ignore[attr-defined]
        assert {v: (s.x_m, s.speed_mps) for v, s in latest.items()} == {
            "C": (30.0, 23.0), "h1": (20.0, 26.0), "h2": (60.0, 26.0),
        }  # fmt: skip
        # one bad report refuses itself only: a wrong credential, another vehicle's, an
        # HDV's observations, a report not newer than the stored one (ignored)
        stranger = {**_item("h1", tokens, t=1.1, x=22.6), "credential": "no-such-credential"}
        borrowed = {**_item("h2", tokens, t=1.1, x=62.6), "credential": batch[0]["credential"]}
        observing = _item("h1", tokens, t=1.1, x=22.6)
        observing["report"]["observations"] = [{
            "station_id": "h2", "position": {"x_m": 62.6, "y_m": 4.0}, "speed_mps": 26.0,
            "position_sigma_m": 0.5, "speed_sigma_mps": 0.2,
        }]  # fmt: skip
        again = _item("C", tokens, t=1.0, x=30.0, y=0.0, v=23.0)
        fresh = _item("h2", tokens, t=1.1, x=62.6)
        body = {"reports": [stranger, borrowed, observing, again, fresh]}
        r = client.post("/v1/relay/reports", json=body, headers=OPERATOR)
        assert r.status_code == 200, r.text
        ack = r.json()
        assert (ack["stored"], ack["ignored"]) == (1, 1)
        assert [(x["index"], x["station_id"], x["status"]) for x in ack["refused"]] == [
            (0, "h1", 401), (1, "h2", 403), (2, "h1", 422),
        ]  # fmt: skip
        assert "only a CAV reports what it observes" in ack["refused"][2]["detail"]
        latest = client.app.state.planner.registry.reports.latest()  # type: ignore[attr-defined]
        assert latest["h1"].x_m == 20.0 and latest["h2"].x_m == 62.6
        # a report far ahead of its vehicle's clock is refused in its place, after the stored
        far = _item("h2", tokens, t=1e8, x=70.0)
        body = {"reports": [_item("h1", tokens, t=1.2, x=25.2), far]}
        ack = client.post("/v1/relay/reports", json=body, headers=OPERATOR).json()
        assert ack["stored"] == 1
        assert [(x["index"], x["station_id"], x["status"]) for x in ack["refused"]] == [
            (1, "h2", 422),
        ]  # fmt: skip


def test_a_relay_is_the_operators_and_answers_503_when_overloaded(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = {"h1": register(client, "h1", proclivity=0.5)}
        body = {"reports": [_item("h1", tokens, t=1.0)]}
        assert client.post("/v1/relay/reports", json=body).status_code == 401
        r = client.post("/v1/relay/reports", json=body, headers=tokens["h1"])
        assert r.status_code == 403  # a vehicle speaks for itself only, on its own routes
        too_many = {"reports": [_item("h1", tokens, t=1.0)] * 2001}
        r = client.post("/v1/relay/reports", json=too_many, headers=OPERATOR)
        assert r.status_code == 422
        writer = client.app.state.report_writer  # type: ignore[attr-defined]

        def overloaded(count: int) -> None:
            raise Overloaded("the service is busy: slow down", 1.0)

        writer.admit = overloaded
        r = client.post("/v1/relay/reports", json=body, headers=OPERATOR)
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        latest = client.app.state.planner.registry.reports.latest()  # type: ignore[attr-defined]
        assert "h1" not in latest
