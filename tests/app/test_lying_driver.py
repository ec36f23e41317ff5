"""A human driver that reports its advised trajectory instead of what it drives, inside a
platoon of honest CAVs that report what their sensors see: it pays what an honest
non-complier pays. Without the CAVs' view the lie would pay (what a liar can still gain
where no CAV or roadside unit sees it, docs/security.md)."""

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from planner.record import TickRecord
from planner.vehicles import FAST_LANE, VehicleState, lane_index
from sim.closed_loop import build_world
from sim.scenario import load_scenario
from sim.world import KinematicWorld
from tests.app.paper_api import AUDITOR, OPERATOR, Reporter, honest, settings, setup_paper

pytestmark = pytest.mark.slow  # three closed loops through the API

LIAR = "4"
SENSOR_RANGE_M = 60.0


class Platoon:
    """The paper's vehicles through the API: the CAVs report what they see of the fast
    lane around them, HDV 4 tells the truth or its advised trajectory."""

    def __init__(self, world: KinematicWorld, lying: bool, observing: bool) -> None:
        self.world, self.lying, self.observing = world, lying, observing
        self.advice: TickRecord | None = None

    def report(self, vehicle_id: str, state: VehicleState, time_s: float) -> dict[str, Any]:
        body = honest(vehicle_id, state, time_s)
        kinds = {v.id: v.kind for v in load_scenario().vehicles}
        if vehicle_id == LIAR and self.lying and self.advice is not None:
            x, v, _ = self.advice.references[LIAR].trajectory().at(time_s)
            body |= {"position": {"x_m": x, "y_m": state.y_m}, "speed_mps": v}
        if self.observing and kinds[vehicle_id] == "CAV":
            body["observations"] = self.seen_by(vehicle_id, state)
        return body

    def seen_by(self, observer: str, mine: VehicleState) -> list[dict[str, Any]]:
        lane = 4.0
        return [
            {
                "station_id": vid,
                "position": {"x_m": s.x_m, "y_m": s.y_m},
                "speed_mps": s.speed_mps,
                "position_sigma_m": 0.02,
                "speed_sigma_mps": 0.02,
            }
            for vid, s in self.world.states().items()
            if vid not in (observer, "U")
            and lane_index(s.y_m, lane) == FAST_LANE
            and abs(s.x_m - mine.x_m) <= SENSOR_RANGE_M
        ]


def play(tmp_path: Path, lying: bool, observing: bool) -> tuple[int, list[dict[str, Any]]]:
    """Tokens HDV 4 forfeits, and its assessments."""
    paper = load_scenario()
    tmp_path.mkdir(parents=True, exist_ok=True)
    with TestClient(create_app(settings(f"sqlite:///{tmp_path / 'sp.sqlite3'}"))) as client:
        tokens = setup_paper(client, paper)
        world = build_world(paper)
        platoon = Platoon(world, lying, observing)
        reporter: Reporter = platoon.report
        _report_all(client, tokens, world, reporter)
        body = {"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"}
        assert client.post("/v1/maneuvers", json=body, headers=tokens["C"]).status_code == 201
        delta = paper.maneuver.sampling_period_s
        while True:
            r = client.post(
                "/v1/maneuvers/m1/ticks", json={"time_s": world.time_s}, headers=tokens["C"]
            )
            assert r.status_code == 200, r.text
            record = TickRecord.from_dict(r.json()["record"])
            if record.phase.ended:
                break
            platoon.advice = record
            world.advance(record, delta)
            _report_all(client, tokens, world, reporter)
        settled = client.post("/v1/periods/p1/close", headers=OPERATOR).json()
        page = client.get("/v1/periods/p1/assessments?limit=500", headers=AUDITOR).json()
        assert client.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]
        return settled["charged_tokens"][LIAR], [
            a for a in page["items"] if a["vehicle_id"] == LIAR
        ]


def _report_all(client: TestClient, tokens: Any, world: KinematicWorld, reporter: Reporter) -> None:
    for vid, state in world.states().items():
        r = client.post(
            f"/v1/vehicles/{vid}/reports",
            json=reporter(vid, state, world.time_s),
            headers=tokens[vid],
        )
        assert r.status_code == 200, r.text


def test_a_lying_driver_among_observing_cavs_pays_what_an_honest_one_pays(
    tmp_path: Path,
) -> None:
    honest_tokens, honest_rows = play(tmp_path / "honest", lying=False, observing=True)
    liar_tokens, liar_rows = play(tmp_path / "liar", lying=True, observing=True)
    unseen_tokens, _ = play(tmp_path / "unseen", lying=True, observing=False)
    assert honest_tokens > 0  # HDV 4 does not comply at first: it pays
    assert liar_tokens == honest_tokens
    assert [r["compliance"] for r in liar_rows] == pytest.approx(
        [r["compliance"] for r in honest_rows], abs=0.05
    )
    assert unseen_tokens < honest_tokens  # with nobody looking, the lie would pay
