"""A process rebuilt from its JSON snapshot continues exactly like the original."""

import json

import pytest

from planner.maneuver import LaneChangeProcess
from planner.snapshot import restore, snapshot, vehicles_of
from sim.closed_loop import build_process, build_world, max_ticks, run_closed_loop
from sim.scenario import Scenario


def finished_process(scenario: Scenario) -> LaneChangeProcess:
    """The SP's process of a whole closed loop, at its end."""
    process, world = build_process(scenario), build_world(scenario)
    delta = scenario.maneuver.sampling_period_s
    for k in range(max_ticks(scenario)):
        record = process.tick(k * delta, world.states())
        if record.phase.ended:
            break
        world.advance(record, delta)
    return process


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
    data = snapshot(finished_process(paper))
    text = json.dumps(data, allow_nan=False)  # no inf/NaN leaks into the JSON
    assert json.loads(text)["phase"] == "completed"
    with pytest.raises(ValueError, match="version"):
        restore({**data, "version": 99}, paper.maneuver_params(), paper.vehicle_infos())


def test_snapshot_keeps_the_participants_as_they_started(paper: Scenario) -> None:
    process = finished_process(paper)
    data = json.loads(json.dumps(snapshot(process)))
    assert vehicles_of(data) == list(paper.vehicle_infos())
    again = restore(data, paper.maneuver_params())  # the vehicles come from the snapshot
    assert again.info == process.info
    with pytest.raises(ValueError, match="no vehicles"):
        restore({k: v for k, v in data.items() if k != "vehicles"}, paper.maneuver_params())


def test_a_version_1_snapshot_is_restored_in_the_new_vocabulary(paper: Scenario) -> None:
    """Snapshots stored before the compliance state took the record's names still load."""
    process = finished_process(paper)
    data = json.loads(json.dumps(snapshot(process)))
    old_names = {
        "individual_cost": "local_cost",
        "compliance_avg": "mbar",
        "compliance_probability": "probability",
        "compliance": "measured",
        "error": "errors",
    }
    compliance = {old_names.get(k, k): v for k, v in data["compliance"].items()}
    again = restore({**data, "version": 1, "compliance": compliance}, paper.maneuver_params())
    assert again.compliance.state == process.compliance.state
