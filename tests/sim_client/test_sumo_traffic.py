"""The planner's traffic mode on SUMO, against a real (embedded) service: a CAV that follows
its U at the safe distance fails in the paper's mode (its OCP to v_d is infeasible behind
U) and merges in the traffic mode; two merges side by side share a vehicle of the fast
lane (the i+1 of one is the i of the other) and both complete."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from planner.record import Blocker, Phase
from sim_client.runner import Service
from sim_client.sumo import install
from sim_client.sumo.metrics import ManeuverLog
from sim_client.sumo.run import RunMode, co_service, run_modes
from sim_client.sumo.scenario import CoScenario, Placed, load_co_scenario

try:
    install.find_sumo()
    SUMO_MISSING: str | None = None
except install.SumoUnavailable as exc:
    SUMO_MISSING = str(exc)
needs_sumo = pytest.mark.skipif(SUMO_MISSING is not None, reason=str(SUMO_MISSING))

U_SPEED = 22.0


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    _, ccc = load_co_scenario("paper")
    with co_service(ccc, tmp_path_factory.mktemp("sp"), None, None) as s:
        yield s


def _road(vehicles: list[Placed], duration_s: float) -> CoScenario:
    """The paper's road and SP parameters with other vehicles placed on it."""
    co, _ = load_co_scenario("paper")
    return co.model_copy(
        update={
            "vehicles": vehicles,
            "sumo": co.sumo.model_copy(update={"duration_s": duration_s}),
        }
    )


def _safe_distance(speed_mps: float) -> float:
    _, ccc = load_co_scenario("paper")
    return ccc.safety.reaction_time_s * speed_mps + ccc.safety.standstill_gap_m


def _cav(vid: str, x_m: float) -> Placed:
    return Placed(id=vid, kind="CAV", lane=0, x_m=x_m, speed_mps=U_SPEED, desired_speed_mps=30.0)


def _u(vid: str, x_m: float) -> Placed:
    return Placed(id=vid, kind="obstacle", lane=0, x_m=x_m, speed_mps=U_SPEED)


def _fast(vid: str, x_m: float, kind: str = "HDV") -> Placed:
    return Placed.model_validate(
        {"id": vid, "kind": kind, "lane": 1, "x_m": x_m, "speed_mps": 25.0, "proclivity": 0.5}
    )


@pytest.mark.slow
@needs_sumo
def test_a_cav_following_its_u_at_the_safe_distance_merges_only_in_the_traffic_mode(
    service: Service, tmp_path: Path
) -> None:
    """C drives at U's speed exactly d(v) behind it; the fast lane has a gap C reaches
    by slowing down. The paper's C must reach v_d within T and keep d(v) to U: no plan,
    T reached. The traffic mode lines C up with the gap and merges."""
    co = _road(
        [
            _u("U", 80.0),
            _cav("C", 80.0 - _safe_distance(U_SPEED)),
            _fast("1", 75.0),
            _fast("2", 15.0, kind="CAV"),
        ],
        duration_s=12.0,
    )
    _, ccc = load_co_scenario("paper")
    paper, traffic = run_modes(co, ccc, tmp_path, [RunMode.SP, RunMode.SP_TRAFFIC], service)

    (failed,) = paper.log.maneuvers
    assert failed.outcome == Phase.FAILED.value, failed.detail
    assert failed.cause == Blocker.U_BLOCKS_SPEED.value
    assert paper.summary["lane_changes_by_sp"] == 0

    (merged,) = traffic.log.maneuvers
    assert merged.outcome == Phase.COMPLETED.value, merged.detail
    assert merged.t_lateral_s() is not None
    assert _last_lane(traffic.log.trajectories, "C") == 1
    assert traffic.summary["lane_changes_completed_share"] == 1.0
    for run in (paper, traffic):
        assert run.summary["collisions"] == 0 and run.summary["ledger_verified"] is True


@pytest.mark.slow
@needs_sumo
def test_two_merges_share_a_vehicle_of_the_fast_lane_and_both_complete(
    service: Service, tmp_path: Path
) -> None:
    """C1 and C2, each behind its own U at the safe distance, ask at once; vehicle 2 of the
    fast lane is within both windows (behind C1, ahead of C2): both plan for it, as the
    i+1 of one merge and the i of the next."""
    co = _road(
        [
            _u("U1", 230.0),
            _cav("C1", 230.0 - _safe_distance(U_SPEED)),
            _u("U2", 130.0),
            _cav("C2", 130.0 - _safe_distance(U_SPEED)),
            _fast("1", 225.0),
            _fast("2", 165.0),
            _fast("3", 95.0, kind="CAV"),
            _fast("4", 30.0),
        ],
        duration_s=15.0,
    )
    _, ccc = load_co_scenario("paper")
    (run,) = run_modes(co, ccc, tmp_path, [RunMode.SP_TRAFFIC], service)

    by_cav = {m.cav: m for m in run.log.maneuvers}
    assert set(by_cav) == {"C1", "C2"}
    first, second = by_cav["C1"], by_cav["C2"]
    for m in (first, second):
        assert m.outcome == Phase.COMPLETED.value, m.detail
    assert "2" in _planned(first) & _planned(second)  # given references by both
    assert _overlap(first, second) > 0  # under way at the same time
    assert run.summary["shared_participants"] >= 1
    assert {_last_lane(run.log.trajectories, c) for c in ("C1", "C2")} == {1}
    assert run.summary["collisions"] == 0 and run.summary["ledger_verified"] is True


def _last_lane(trajectories: list[tuple[object, ...]], vehicle: str) -> object:
    return [row for row in trajectories if row[1] == vehicle][-1][5]


def _planned(m: ManeuverLog) -> set[str]:
    """Every vehicle the maneuver gave a reference at some tick (by SUMO id)."""
    return {sp.split(".", 1)[1] for r in m.records for sp in r.references}


def _overlap(a: ManeuverLog, b: ManeuverLog) -> float:
    """How long two maneuvers were under way together (s)."""

    def span(m: ManeuverLog) -> tuple[float, float]:
        times = [r.time_s for r in m.records]
        return m.start_s, m.start_s + times[-1] - times[0]

    (a0, a1), (b0, b1) = span(a), span(b)
    return min(a1, b1) - max(a0, b0)


@pytest.mark.slow
@needs_sumo
def test_a_human_driver_of_the_closing_lane_is_advised_as_c_and_merges(
    service: Service, tmp_path: Path
) -> None:
    """The slow lane ends 200 m ahead of human driver D, the fast lane beside it is
    taken. D's own app asks (the lane end is U); the SP plans D's merge, D answers with
    eq. 19 and its own P, is measured and charged in its trip, and changes lanes when the
    SP says so. Without ``advise_humans`` the SP plans nothing for D."""
    co = _road(
        [
            Placed.model_validate(
                {"id": "D", "kind": "HDV", "lane": 0, "x_m": 200.0, "speed_mps": U_SPEED}
                | {"proclivity": 0.5, "desired_speed_mps": 30.0}
            ),
            _fast("1", 203.0),
            _fast("2", 160.0, kind="CAV"),
            _fast("3", 120.0),
        ],
        duration_s=15.0,
    )
    co = co.model_copy(update={"road": co.road.model_copy(update={"lane_drop_m": 500.0})})
    _, ccc = load_co_scenario("paper")
    (run,) = run_modes(co, ccc, tmp_path / "advised", [RunMode.SP_TRAFFIC], service)

    (advised,) = run.log.maneuvers
    assert advised.cav == "D" and "lane_end" in advised.participants
    assert advised.outcome == Phase.COMPLETED.value, advised.detail
    d = next(sp for sp, v in advised.sp_ids.items() if v == "D")
    assert all(d in r.assessment.agents for r in advised.records if r.assessment)
    assert any(d in r.references for r in advised.records)
    assert _last_lane(run.log.trajectories, "D") == 1
    assert run.summary["human_lane_changes_by_sp"] == 1
    assert run.summary["lane_change_requests"] == 0  # (no CAV asked)
    assert run.summary["tokens"]["human"]["committed"] >= 20
    assert run.summary["collisions"] == 0 and run.summary["ledger_verified"] is True

    quiet = co.model_copy(
        update={
            "bridge": co.bridge.model_copy(
                update={"traffic": co.bridge.traffic.model_copy(update={"advise_humans": False})}
            )
        }
    )
    (alone,) = run_modes(quiet, ccc, tmp_path / "quiet", [RunMode.SP_TRAFFIC], service)
    assert alone.log.maneuvers == []


@pytest.mark.slow
@needs_sumo
def test_an_advised_driver_at_the_lane_end_gives_up_and_lc2013_takes_it_in(
    service: Service, tmp_path: Path
) -> None:
    """D is 15 m before the lane end, within ``lane_end_release_m`` (20 m): it asks, and
    the same step gives the advice up (its maneuver aborted, ``lane_end_reached``); SUMO's
    own lane changing takes it into the fast lane, and it does not ask again."""
    co = _road(
        [
            Placed.model_validate(
                {"id": "D", "kind": "HDV", "lane": 0, "x_m": 385.0, "speed_mps": 10.0}
                | {"proclivity": 0.5, "desired_speed_mps": 30.0}
            ),
            _fast("1", 330.0),
        ],
        duration_s=12.0,
    )
    co = co.model_copy(update={"road": co.road.model_copy(update={"lane_drop_m": 500.0})})
    _, ccc = load_co_scenario("paper")
    (run,) = run_modes(co, ccc, tmp_path, [RunMode.SP_TRAFFIC], service)

    (given_up,) = run.log.maneuvers
    assert given_up.cav == "D" and given_up.outcome == "aborted"
    assert given_up.cause == "lane_end_reached"
    assert _last_lane(run.log.trajectories, "D") == 1
    assert run.summary["collisions"] == 0 and run.summary["ledger_verified"] is True


def _crawling(vid: str, x_m: float) -> Placed:
    return Placed.model_validate(
        {"id": vid, "kind": "HDV", "lane": 1, "x_m": x_m, "speed_mps": 5.0}
        | {"proclivity": 0.5, "desired_speed_mps": 5.0}
    )


@pytest.mark.slow
@needs_sumo
def test_far_from_the_lane_end_a_cav_keeps_its_lane_beside_a_slower_fast_lane(
    service: Service, tmp_path: Path
) -> None:
    """C behind a truck at 22 m/s, the fast lane beside it a queue crawling at 5 m/s, the
    lane end 1.2 km ahead: with ``zipper_m`` = 300 m C keeps its lane
    (``fast_lane_slower``) where a merge would stop it; without it C asks at once."""
    queue = [_crawling(f"q{j}", 130.0 + 12.0 * j) for j in range(12)]
    co = _road([_u("U", 240.0), _cav("C", 240.0 - _safe_distance(U_SPEED)), *queue], 2.0)
    zipper = co.bridge.traffic.model_copy(update={"zipper_m": 300.0})
    co = co.model_copy(
        update={
            "road": co.road.model_copy(update={"lane_drop_m": 1400.0}),
            "bridge": co.bridge.model_copy(update={"traffic": zipper}),
        }
    )
    _, ccc = load_co_scenario("paper")
    (run,) = run_modes(co, ccc, tmp_path / "zipper", [RunMode.SP_TRAFFIC], service)
    assert run.log.maneuvers == []

    traffic = co.bridge.traffic.model_copy(update={"zipper_m": None})
    eager = co.model_copy(update={"bridge": co.bridge.model_copy(update={"traffic": traffic})})
    (asked,) = run_modes(eager, ccc, tmp_path / "eager", [RunMode.SP_TRAFFIC], service)
    assert [m.cav for m in asked.log.maneuvers][:1] == ["C"]
    assert asked.summary["collisions"] == 0
