"""The SP on its own clock, through a real service: the simulator's vehicles paced in real
time, reporting over their streams and acting on the pushed references, nobody asking
for a tick."""

from __future__ import annotations

import pytest

from planner.compliance import ControllerMode
from sim.closed_loop import run_closed_loop
from sim.results import RunResult
from sim.scenario import load_scenario
from sim_client.embedded import embedded_server
from sim_client.runner import Service, WallStats, play_wall

pytestmark = pytest.mark.slow
ATTEMPTS = 10
"""Real time on shared cores: a run in which some tick came late (the vehicles then
followed older references, as they would on a road) or some report was dropped or late
is not a run with nothing late, and is played again, at most this often."""


LOST = "lost: no report"
"""How the SP ends a maneuver whose vehicles stopped reporting: here, the test's own
vehicles stalled on the shared cores (a disturbance like a late tick, played again); any
other early end fails the test."""


def on_time(stats: WallStats, result: RunResult) -> bool:
    """Nothing late: the maneuver was not lost, every tick reached the vehicles in time,
    every report was stored before its tick (none dropped by an overloaded service, none
    predicted)."""
    return (
        stats.ended_reason is None
        and stats.late_ticks == 0
        and stats.dropped_reports == 0
        and not any(r.notes for r in result.records)
    )


def test_wall_mode_takes_the_stepped_decisions_on_the_paper_scenario() -> None:
    paper = load_scenario()
    stepped = run_closed_loop(paper)
    runs: list[tuple[WallStats, RunResult]] = []
    with embedded_server() as server:
        with Service.connect(server.url, server.operator_token, server.auditor_token) as service:
            for attempt in range(ATTEMPTS):
                stats = WallStats()
                result = play_wall(
                    service, paper, ControllerMode.BOTH, f"wall-{attempt}", stats=stats
                )
                runs.append((stats, result))
                assert stats.ended_reason is None or stats.ended_reason.startswith(LOST), stats
                assert result.summary()["ledger_verified"] is True
                if on_time(stats, result):
                    break
    stats, wall = runs[-1]
    assert on_time(stats, wall), [
        (s.late_ticks, s.dropped_reports, s.ended_reason) for s, _ in runs
    ]
    ours, theirs = wall.summary(), stepped.summary()
    assert ours["merging_pair"] == theirs["merging_pair"]
    assert ours["ticks"] == theirs["ticks"]
    assert wall.last.t_lateral_s == pytest.approx(stepped.last.t_lateral_s, abs=1e-6)
    # the compliance series, within rounding of the states' timing: the vehicles' clock
    # near 7e8 s is a sum of 0.1 s steps (about 1e-7 s off per step, micrometres of
    # position), against e_max = 0.2 m
    assert ours["C_final"] == pytest.approx(theirs["C_final"], rel=2e-3)
    for vid, value in theirs["Mbar_final"].items():
        assert ours["Mbar_final"][vid] == pytest.approx(value, abs=1e-3)
    for vid, value in theirs["c_final"].items():
        assert ours["c_final"][vid] == pytest.approx(value, abs=2e-3)
    for vid, value in theirs["P_final"].items():
        assert ours["P_final"][vid] == pytest.approx(value, abs=2e-3)
    # every vehicle was pushed every tick's advice without asking
    assert set(stats.pushes) == {v.id for v in paper.vehicles}
    assert all(count >= ours["ticks"] for count in stats.pushes.values()), stats.pushes
