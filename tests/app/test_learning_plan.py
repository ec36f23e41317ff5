"""Planning with what was learned, through the service: with ``learning.mode = plan`` a
driver flagged stubborn is no pair's member and the tick says so; the operator's toll
policy decides whether it is still measured and charged (``charge``) or planned around
unmeasured (``exempt``); off, the paper's pair."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from sim.scenario import Scenario
from tests.app.conftest import make_settings
from tests.app.paper_api import AUDITOR, OPERATOR, drive, report_all, setup_paper, world_of
from tests.learning_models import learn


def _first_ticks(client: TestClient, paper: Scenario, learning: dict[str, Any] | None) -> list:
    if learning is not None:
        r = client.put("/v1/config", json={"learning": learning}, headers=OPERATOR)
        assert r.status_code == 200, r.text
    tokens = setup_paper(client, paper)
    learn(client.app.state.planner.registry, "4", complied=0.0)  # type: ignore[attr-defined]
    world = world_of(paper)
    report_all(client, tokens, world)
    r = client.post(
        "/v1/maneuvers",
        json={"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"},
        headers=tokens["C"],
    )
    assert r.status_code == 201, r.text
    drive(client, tokens, world, paper.maneuver.sampling_period_s, until_k=3)
    ticks = client.get("/v1/maneuvers/m1/ticks", headers=AUDITOR).json()["items"]
    return [t["record"] for t in ticks]


def _members(record: dict[str, Any]) -> set[str]:
    pair = record["pair"]
    return {pair["front_id"], pair["rear_id"]} - {None}


@pytest.mark.parametrize(
    ("learning", "avoided", "measured"),
    [
        (None, False, True),  # the paper
        ({"mode": "learn"}, False, True),  # learned, not planned with
        ({"mode": "plan"}, True, True),  # the default policy: charged as anyone
        ({"mode": "plan", "stubborn_toll": "exempt"}, True, False),
    ],
)
def test_a_stubborn_driver_is_planned_around_and_charged_by_the_policy(
    tmp_path: Path,
    paper: Scenario,
    learning: dict[str, Any] | None,
    avoided: bool,
    measured: bool,
) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        records = _first_ticks(client, paper, learning)
    assert len(records) == 3
    for record in records:
        assert ("4" not in _members(record)) is avoided
        flagged = [n for n in record["notes"] if "4 is flagged stubborn" in n]
        assert bool(flagged) is avoided
        assert ("4" in record["assessment"]["agents"]) is measured
