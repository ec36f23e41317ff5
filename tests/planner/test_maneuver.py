"""The lane-changing process: errors, eq. 20, the T rule, the lateral move, resuming."""

import math
from dataclasses import replace

import numpy as np
import pytest

from planner.eq20 import longitudinally_safe
from planner.lateral import LateralOcp
from planner.maneuver import LaneChangeProcess, state_error
from planner.merging import MergePlanner
from planner.options import PairOption, TickPlan
from planner.problems import LateralResult, SolveStatus
from planner.record import Phase
from planner.vehicles import LongitudinalTrajectory, SafetyParams, VehicleState
from sim.closed_loop import build_process, build_world, run_closed_loop
from sim.scenario import Scenario


def test_state_error_is_the_norm_over_the_full_state() -> None:
    reference = LongitudinalTrajectory(0.0, 0.5, 10.0, 20.0, np.array([1.0, 1.0]))
    x, v, _ = reference.at(0.5)
    state = VehicleState(x + 0.3, 4.0, 0.0, v - 0.4)
    assert state_error(state, reference, 4.0, 0.5) == pytest.approx(0.5)
    assert state_error(VehicleState(x, 4.2, 0.0, v), reference, 4.0, 0.5) == pytest.approx(0.2)


def test_eq20_with_virtual_vehicles() -> None:
    d = SafetyParams(0.6, 1.5).distance_m
    states = {
        "C": VehicleState(100.0, 0.0, 0.0, 25.0),  # d_C = 16.5
        "U": VehicleState(117.0, 0.0, 0.0, 20.0),
        "a": VehicleState(117.0, 4.0, 0.0, 25.0),
        "b": VehicleState(83.0, 4.0, 0.0, 25.0),  # d_b = 16.5
    }
    pair = PairOption(1, "a", "b", SolveStatus.OPTIMAL, 1.0, 0)
    assert longitudinally_safe(states, "C", "U", pair, d)
    assert not longitudinally_safe(
        {**states, "b": VehicleState(84.0, 4.0, 0.0, 25.0)}, "C", "U", pair, d
    )
    ahead_of_all = PairOption(0, None, "b", SolveStatus.OPTIMAL, 1.0, 0)
    assert longitudinally_safe(
        {**states, "a": VehicleState(101.0, 4.0, 0.0, 25.0)}, "C", "U", ahead_of_all, d
    )
    assert not longitudinally_safe(
        {**states, "U": VehicleState(110.0, 0.0, 0.0, 20.0)}, "C", "U", ahead_of_all, d
    )


class NeverLateral(LateralOcp):
    """A lateral OCP that never finds a solution."""

    def __init__(self) -> None:
        pass

    def solve(self, *args: object, **kwargs: object) -> LateralResult:  # type: ignore[override]
        return LateralResult(SolveStatus.FAILED, math.inf, None, 0.0, "stub")


def test_the_maneuver_fails_at_t_when_the_lateral_move_never_starts(paper: Scenario) -> None:
    params = paper.maneuver_params()
    process = LaneChangeProcess(
        params, "C", "U", paper.vehicle_infos(), 0.0, lateral_ocp=NeverLateral()
    )
    states = {v.id: v.state() for v in paper.vehicles}
    # hold the world still: eq. 20 never holds for the chosen pair, the lateral OCP never runs
    delta = params.sampling_period_s
    k = 0
    while process.phase is Phase.LONGITUDINAL and k < 200:
        process.tick(k * delta, states)
        k += 1
    assert process.phase is Phase.FAILED
    assert (k - 1) * delta == pytest.approx(paper.maneuver.maneuver_time_max_s)
    assert math.isinf(process.maneuver_time_s)


def test_missing_states_are_refused(paper: Scenario) -> None:
    process = LaneChangeProcess(paper.maneuver_params(), "C", "U", paper.vehicle_infos())
    with pytest.raises(ValueError, match="no state"):
        process.tick(0.0, {"C": paper.merging.state()})
    with pytest.raises(ValueError, match="not in the scenario"):
        LaneChangeProcess(paper.maneuver_params(), "C", "Z", paper.vehicle_infos())


def test_lateral_move_respects_the_lateral_acceleration_bound(paper: Scenario) -> None:
    result = run_closed_loop(paper)
    lateral = result.last.lateral
    assert lateral is not None
    traj = lateral.trajectory()
    a_lat = traj.speed_mps**2 * np.abs(traj.steer_rad) / paper.road.wheelbase_m
    assert a_lat.max() <= paper.limits.lateral_accel_max_mps2 * (1 + 1e-5)
    assert traj.states[-1][1] == pytest.approx(paper.road.lane_width_m, abs=1e-6)
    # C ends in the fast lane between CAV 3 and HDV 4
    end = {vid: states[-1] for vid, states in result.trace.states.items()}
    assert end["3"].x_m > end["C"].x_m > end["4"].x_m
    assert end["C"].y_m == pytest.approx(paper.road.lane_width_m, abs=1e-6)


class ForgetsThePair:
    """A merge planner whose plan at one tick finds no feasible pair."""

    def __init__(self, inner: MergePlanner, at_call: int) -> None:
        self.inner, self.at_call, self.calls = inner, at_call, 0

    def plan(self, *args: object, **kwargs: object) -> TickPlan:
        plan = self.inner.plan(*args, **kwargs)  # type: ignore[arg-type]
        self.calls += 1
        return replace(plan, chosen=None) if self.calls == self.at_call else plan


def _first_lateral_go(paper: Scenario, forget_at_call: int | None) -> int:
    process, world = build_process(paper), build_world(paper)
    if forget_at_call is not None:
        process.planner = ForgetsThePair(process.planner, forget_at_call)  # type: ignore[assignment]
    delta = process.params.sampling_period_s
    for k in range(100):
        report = process.tick(k * delta, world.states())
        if report.lateral_go:
            return k
        world.advance(report, delta)
    raise AssertionError("never merged")


def test_eq20_is_checked_only_for_a_pair_found_feasible_at_this_tick(paper: Scenario) -> None:
    k_go = _first_lateral_go(paper, None)
    assert k_go == 38
    # the tick at which eq. 20 first holds finds no feasible pair: no lateral move on the
    # strength of an earlier tick's pair; the next tick (pair feasible again) starts it
    assert _first_lateral_go(paper, forget_at_call=k_go + 1) == k_go + 1


def test_no_lane_change_at_standstill(paper: Scenario) -> None:
    params = paper.maneuver_params()
    ocp = LateralOcp(params.planner.limits, params.wheelbase_m, params.lane_width_m)
    for speed in (0.0, 0.1, -1.0):
        result = ocp.solve(0.0, 0.0, speed, params.alpha_phi, params.planner.alpha_t)
        assert result.status is SolveStatus.INFEASIBLE and result.trajectory is None
        assert "m/s" in result.message
    assert ocp.solve(0.0, 0.0, 20.0, params.alpha_phi, params.planner.alpha_t).feasible
