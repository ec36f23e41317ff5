"""A process rebuilt from its JSON snapshot continues exactly like the original."""

import json

import pytest

from planner.closed_loop import run_closed_loop
from planner.scenario import Scenario
from planner.snapshot import restore, snapshot, vehicles_of


def test_restart_mid_maneuver_changes_nothing(paper: Scenario) -> None:
    straight = run_closed_loop(paper)
    k_lateral = round(straight.t_lateral_s / paper.maneuver.sampling_period_s)  # type: ignore[operator]
    # restart in the longitudinal phase, on the tick of t^l and during the lateral move
    restarted = run_closed_loop(paper, restart_at=(1, 17, k_lateral, k_lateral + 5))
    assert restarted.summary() | {"solve_ms_median": None} == straight.summary() | {
        "solve_ms_median": None
    }
    assert restarted.series() == straight.series()


def test_snapshot_is_plain_json_and_versioned(paper: Scenario) -> None:
    result = run_closed_loop(paper)
    data = snapshot(result.process)
    text = json.dumps(data, allow_nan=False)  # no inf/NaN leaks into the JSON
    assert json.loads(text)["phase"] == "completed"
    with pytest.raises(ValueError, match="version"):
        restore({**data, "version": 99}, paper.maneuver_params(), paper.vehicle_infos())


def test_snapshot_keeps_the_participants_as_they_started(paper: Scenario) -> None:
    result = run_closed_loop(paper)
    data = json.loads(json.dumps(snapshot(result.process)))
    assert vehicles_of(data) == list(paper.vehicle_infos())
    again = restore(data, paper.maneuver_params())  # the vehicles come from the snapshot
    assert again.info == result.process.info
    with pytest.raises(ValueError, match="no vehicles"):
        restore({k: v for k, v in data.items() if k != "vehicles"}, paper.maneuver_params())
