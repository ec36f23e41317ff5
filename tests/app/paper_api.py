"""The paper's scenario played through the API in-process (TestClient)."""

from collections.abc import Callable
from typing import Any

from fastapi.testclient import TestClient

from app.settings import Settings
from planner.record import TickRecord
from planner.vehicles import VehicleState
from sim.closed_loop import build_world
from sim.scenario import Scenario
from sim.world import KinematicWorld

OPERATOR = {"Authorization": "Bearer operator-secret-for-the-tests-0123456789"}
AUDITOR = {"Authorization": "Bearer auditor-secret-for-the-tests-01234567890"}


def settings(url: str) -> Settings:
    return Settings(
        environment="test",
        database_url=url,
        operator_token="operator-secret-for-the-tests-0123456789",
        auditor_token="auditor-secret-for-the-tests-01234567890",
        warm_up_on_start=False,
    )


def world_of(paper: Scenario) -> KinematicWorld:
    return build_world(paper)


Reporter = Callable[[str, VehicleState, float], dict[str, Any]]
"""What a vehicle reports of itself: (vehicle id, its true state, t) -> the report body."""


def honest(vehicle_id: str, state: VehicleState, time_s: float) -> dict[str, Any]:
    return {
        "generation_time_s": time_s,
        "position": {"x_m": state.x_m, "y_m": state.y_m},
        "heading_rad": state.heading_rad,
        "speed_mps": state.speed_mps,
    }


def report_all(
    client: TestClient,
    tokens: dict[str, dict[str, str]],
    world: KinematicWorld,
    reporter: Reporter = honest,
) -> None:
    for vid, state in world.states().items():
        body = reporter(vid, state, world.time_s)
        r = client.post(f"/v1/vehicles/{vid}/reports", json=body, headers=tokens[vid])
        assert r.status_code == 200, r.text


def setup_paper(client: TestClient, paper: Scenario) -> dict[str, dict[str, str]]:
    tokens = {}
    for v in paper.vehicles:
        body = {
            "station_id": v.id,
            "station_type": v.kind,
            "proclivity": v.proclivity,
            "desired_speed_mps": v.desired,
        }
        r = client.post("/v1/vehicles", json=body, headers=OPERATOR)
        assert r.status_code == 201, r.text
        tokens[v.id] = {"Authorization": f"Bearer {r.json()['credential']}"}
    humans = [v.id for v in paper.fast_lane if v.kind == "HDV"]
    for vid in humans:
        r = client.post(
            f"/v1/wallets/{vid}/top-ups",
            json={"transfer_id": f"top-{vid}", "amount_tokens": 100},
            headers=OPERATOR,
        )
        assert r.status_code == 201, r.text
    r = client.post(
        "/v1/periods",
        json={"period_id": "p1", "cav_id": "C", "tolls_tokens": {h: 20 for h in humans}},
        headers=OPERATOR,
    )
    assert r.status_code == 201, r.text
    return tokens


def drive(
    client: TestClient,
    tokens: dict[str, dict[str, str]],
    world: KinematicWorld,
    delta: float,
    until_k: int | None = None,
    reporter: Reporter = honest,
) -> dict[str, Any] | None:
    record = None
    while True:
        k = round(world.time_s / delta)
        if until_k is not None and k >= until_k:
            return record
        r = client.post(
            "/v1/maneuvers/m1/ticks", json={"time_s": world.time_s}, headers=tokens["C"]
        )
        assert r.status_code == 200, r.text
        record = r.json()["record"]
        if record["phase"] in ("completed", "failed"):
            return record
        world.advance(TickRecord.from_dict(record), delta)
        report_all(client, tokens, world, reporter)
