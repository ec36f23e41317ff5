"""The paper's scenario driven through the API gives the closed loop's decisions, settles
the ledger, and survives a restart of the service mid-maneuver."""

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from planner.record import TickRecord
from sim.closed_loop import run_closed_loop
from sim.scenario import load_scenario
from tests.app.paper_api import (
    AUDITOR,
    OPERATOR,
    drive,
    report_all,
    settings,
    setup_paper,
    world_of,
)
from tests.databases import BACKENDS, fresh_database

pytestmark = pytest.mark.slow  # servers, subprocesses or long closed loops: `make test`


@pytest.fixture(params=BACKENDS)
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """An empty database: an SQLite file, or a fresh PostgreSQL schema."""
    with fresh_database(request.param, tmp_path) as url:
        yield url


def test_paper_through_the_api_matches_the_closed_loop(database_url: str) -> None:
    paper = load_scenario()
    expected = run_closed_loop(paper).summary()
    world = world_of(paper)
    delta = paper.maneuver.sampling_period_s
    with TestClient(create_app(settings(database_url))) as client:
        tokens = setup_paper(client, paper)
        report_all(client, tokens, world)
        r = client.post(
            "/v1/maneuvers",
            json={"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"},
            headers=tokens["C"],
        )
        assert r.status_code == 201, r.text
        assert sorted(r.json()["participants"]) == sorted(v.id for v in paper.vehicles)
        last = drive(client, tokens, world, delta)
        assert last is not None and last["phase"] == "completed"
        ticks = client.get("/v1/maneuvers/m1/ticks?limit=500", headers=AUDITOR).json()["items"]
        final = [t for t in ticks if t["record"]["assessment"]][-1]["record"]
        assert final["pair"]["numbering"] == expected["merging_pair"]
        assert final["t_lateral_s"] == pytest.approx(expected["t_lateral_s"])
        assert final["assessment"]["global_cost"] == pytest.approx(expected["C_final"], rel=1e-6)
        for vid, value in expected["c_final"].items():
            assert final["assessment"]["agents"][vid]["individual_cost"] == pytest.approx(
                value, abs=1e-9
            )
        advice = client.get("/v1/vehicles/4/advice/m1", headers=tokens["4"]).json()
        assert advice["role"] == "rear" and advice["station_id"] == "4"
        settled = client.post("/v1/periods/p1/close", headers=OPERATOR)
        assert settled.status_code == 200, settled.text
        verify = client.get("/v1/ledger/verify", headers=AUDITOR).json()
        assert verify["clean"] is True
        hdv1 = client.get("/v1/wallets/1", headers=AUDITOR).json()
        assert hdv1["available_tokens"] == 100  # HDV 1 complied: full refund
        hdv4 = client.get("/v1/wallets/4", headers=AUDITOR).json()
        assert 80 <= hdv4["available_tokens"] < 100  # HDV 4 forfeited part of its toll
        # the audit trail adds up: HDV 4's charges are what its wallet lost
        charges, after = 0, 0
        while after is not None:
            page = client.get(
                f"/v1/periods/p1/assessments?after={after}&limit=1000", headers=AUDITOR
            ).json()
            charges += sum(a["charge_tokens"] for a in page["items"] if a["vehicle_id"] == "4")
            after = page["next_after"]
        assert charges == 100 - hdv4["available_tokens"]
        history = client.get("/v1/periods/p1/controller?limit=1000", headers=AUDITOR).json()
        assert len(history["items"]) == len(ticks) - 1  # every tick but the final one
        entries = client.get("/v1/wallets/4/entries", headers=AUDITOR).json()["items"]
        assert {e["kind"] for e in entries} >= {"single", "pending"}


def test_restart_mid_maneuver_continues_the_same_maneuver(database_url: str) -> None:
    paper = load_scenario()
    expected = run_closed_loop(paper).summary()
    world = world_of(paper)
    delta = paper.maneuver.sampling_period_s
    with TestClient(create_app(settings(database_url))) as client:
        tokens = setup_paper(client, paper)
        report_all(client, tokens, world)
        client.post(
            "/v1/maneuvers",
            json={"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"},
            headers=tokens["C"],
        )
        drive(client, tokens, world, delta, until_k=20)
    with TestClient(create_app(settings(database_url))) as client:  # restarted, same database
        last = drive(client, tokens, world, delta)
        assert last is not None and last["phase"] == "completed"
        assert last["t_lateral_s"] == pytest.approx(expected["t_lateral_s"])
        final = [
            t
            for t in client.get("/v1/maneuvers/m1/ticks?limit=500", headers=AUDITOR).json()["items"]
            if t["record"]["assessment"]
        ]
        assert final[-1]["record"]["assessment"]["global_cost"] == pytest.approx(
            expected["C_final"], rel=1e-6
        )
        # a replayed tick returns the recorded one
        again = client.post("/v1/maneuvers/m1/ticks", json={"time_s": 0.0}, headers=tokens["C"])
        assert again.status_code == 200 and again.json()["k"] == 0


def test_paper_over_the_websocket_streams(tmp_path: Path) -> None:
    """The 10 Hz loop over each vehicle's stream: reports in, C's ticks and advice out."""
    from contextlib import ExitStack

    paper = load_scenario()
    expected = run_closed_loop(paper).summary()
    world = world_of(paper)
    delta = paper.maneuver.sampling_period_s
    with TestClient(create_app(settings(f"sqlite:///{tmp_path / 'ws.sqlite3'}"))) as client:
        tokens = setup_paper(client, paper)
        with ExitStack() as stack:
            streams = {
                vid: stack.enter_context(
                    client.websocket_connect(f"/v1/vehicles/{vid}/stream", headers=tokens[vid])
                )
                for vid in tokens
            }

            pushed: dict[str, list[dict[str, Any]]] = {vid: [] for vid in tokens}

            def answer(vid: str) -> dict[str, Any]:
                """The next answer on the stream; what was pushed meanwhile is kept."""
                while True:
                    frame: dict[str, Any] = streams[vid].receive_json()
                    if not frame.get("pushed"):
                        return frame
                    pushed[vid].append(frame)

            def report_over_streams() -> None:
                for vid, state in world.states().items():
                    streams[vid].send_json(
                        {
                            "type": "report",
                            "report": {
                                "generation_time_s": world.time_s,
                                "position": {"x_m": state.x_m, "y_m": state.y_m},
                                "heading_rad": state.heading_rad,
                                "speed_mps": state.speed_mps,
                            },
                        }
                    )
                    assert answer(vid) == {"type": "ack", "stored": 1, "ignored": 0}

            report_over_streams()
            r = client.post(
                "/v1/maneuvers",
                json={"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"},
                headers=tokens["C"],
            )
            assert r.status_code == 201, r.text
            while True:
                streams["C"].send_json(
                    {"type": "tick", "maneuver_id": "m1", "time_s": world.time_s}
                )
                tick = answer("C")
                assert tick["type"] == "tick", tick
                record = tick["record"]
                if record["phase"] in ("completed", "failed"):
                    break
                world.advance(TickRecord.from_dict(record), delta)
                report_over_streams()
            streams["4"].send_json({"type": "advice", "maneuver_id": "m1"})
            advice = answer("4")
            ticks = record["k"] + 1
            for vid in tokens:  # every participant was pushed every tick's advice unasked
                while len([f for f in pushed[vid] if f["type"] == "advice"]) < ticks:
                    pushed[vid].append(streams[vid].receive_json())
        assert record["phase"] == "completed"
        assert record["pair"]["numbering"] == expected["merging_pair"]
        assert record["t_lateral_s"] == pytest.approx(expected["t_lateral_s"])
        assert advice["type"] == "advice" and advice["role"] == "rear"
        for vid, frames in pushed.items():
            advices = [f for f in frames if f["type"] == "advice"]
            assert [f["k"] for f in advices] == list(range(ticks)), vid
            assert all(f["station_id"] == vid for f in advices)
            assert advices[-1]["phase"] == "completed"
        assert [f["k"] for f in pushed["C"] if f["type"] == "tick"] == list(range(ticks))
        for vid, frames in pushed.items():  # C is told lateral_go the same way
            gos = [f["lateral_go"] for f in frames if f["type"] == "advice"]
            assert (True in gos) if vid == "C" else set(gos) == {None}, vid
        final = [
            t
            for t in client.get("/v1/maneuvers/m1/ticks?limit=500", headers=AUDITOR).json()["items"]
            if t["record"]["assessment"]
        ]
        assert final[-1]["record"]["assessment"]["global_cost"] == pytest.approx(
            expected["C_final"], rel=1e-6
        )
