"""The OCPs against their analytic solutions where no constraint is active, and their
constraints and verdicts where constraints are."""

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from planner.ipopt import FixedHorizonOcp, MergingCavOcp
from planner.lateral import LateralOcp
from planner.merging import PlannerParams
from planner.problems import (
    FixedHorizonProblem,
    MergingCavProblem,
    OcpKind,
    SolveStatus,
    analytic_merging_time,
)

ALPHA_T, ALPHA_U = 0.6, 0.4


def solve_cav(
    ocp: MergingCavOcp,
    v0: float = 23.0,
    gap_u: float = 500.0,
    v_u: float = 30.0,
    horizon_max: float = 10.0,
):  # type: ignore[no-untyped-def]
    return ocp.solve(
        MergingCavProblem(0.0, 0.0, v0, 30.0, 0.5, gap_u, v_u, ALPHA_T, ALPHA_U, 0.1, horizon_max)
    )


def test_cav_ocp_matches_the_hamiltonian_solution(cav_ocp: MergingCavOcp) -> None:
    result = solve_cav(cav_ocp)
    assert result.status is SolveStatus.OPTIMAL
    tau = analytic_merging_time(23.0, 30.0, 0.5, ALPHA_T, ALPHA_U)
    assert tau == pytest.approx(6.5 * math.sqrt(ALPHA_U / (2 * ALPHA_T)))
    assert result.trajectory is not None
    assert result.trajectory.end_s == pytest.approx(tau, rel=1e-6)
    assert np.allclose(result.trajectory.accel_mps2, 6.5 / tau, atol=1e-6)
    assert result.cost == pytest.approx(ALPHA_T * tau + 0.5 * ALPHA_U * 6.5**2 / tau, rel=1e-8)
    _, _, v = result.trajectory.nodes()
    assert v[-1] == pytest.approx(29.5, abs=1e-6)


def test_cav_ocp_keeps_its_distance_to_u(
    cav_ocp: MergingCavOcp, planner_params: PlannerParams
) -> None:
    result = solve_cav(cav_ocp, gap_u=32.0, v_u=22.0)
    free = solve_cav(cav_ocp)
    assert result.status is SolveStatus.OPTIMAL and result.trajectory is not None
    t, x, v = result.trajectory.nodes()
    gaps = 32.0 + 22.0 * t - x - planner_params.safety.distance_m(v)
    assert gaps.min() >= -1e-6
    assert gaps.min() < 1e-3  # the constraint is active ...
    assert result.cost > free.cost  # ... and costs something
    assert abs(v[-1] - 30.0) <= 0.5 + 1e-6


def test_cav_ocp_infeasible_is_a_result(cav_ocp: MergingCavOcp) -> None:
    assert solve_cav(cav_ocp, gap_u=8.0, v_u=16.0).status is SolveStatus.INFEASIBLE
    short = solve_cav(cav_ocp, horizon_max=0.05)
    assert short.status is SolveStatus.INFEASIBLE and short.trajectory is None
    assert math.isinf(short.cost)


def problem(kind: OcpKind, **changes: object) -> FixedHorizonProblem:
    base = dict(
        kind=kind,
        start_s=0.0,
        horizon_s=3.75,
        x0_m=40.0,
        v0_mps=27.0,
        desired_speed_mps=30.0,
        weight_accel=0.5 * ALPHA_U,
        weight_speed=1.0,
    )
    return FixedHorizonProblem(**{**base, **changes})  # type: ignore[arg-type]


def test_vehicle_ocp_matches_the_hamiltonian_solution(vehicle_ocp: FixedHorizonOcp) -> None:
    """Eq. 14 without active constraints: u = 2 a_v (v_d - v0) / (a_u + 2 a_v t_f)."""
    result = vehicle_ocp.solve(problem(OcpKind.KEEP_LANE))
    u = 2 * 1.0 * 3.0 / (ALPHA_U + 2 * 1.0 * 3.75)
    assert result.status is SolveStatus.OPTIMAL and result.trajectory is not None
    assert np.allclose(result.trajectory.accel_mps2, u, atol=1e-6)
    expected = 0.5 * ALPHA_U * u * u * 3.75 + (27.0 + u * 3.75 - 30.0) ** 2
    assert result.cost == pytest.approx(expected, rel=1e-7)


def test_front_and_rear_meet_the_merge_constraints(
    vehicle_ocp: FixedHorizonOcp, planner_params: PlannerParams
) -> None:
    d = planner_params.safety.distance_m
    merge_x, merge_v = 128.5, 29.5
    front = vehicle_ocp.solve(problem(OcpKind.FRONT, merge_x_m=merge_x, merge_gap_m=d(merge_v)))
    assert front.status is SolveStatus.OPTIMAL and front.trajectory is not None
    _, xf, _ = front.trajectory.nodes()
    assert xf[-1] - merge_x >= d(merge_v) - 1e-6
    rear = vehicle_ocp.solve(
        problem(
            OcpKind.REAR,
            x0_m=20.0,
            v0_mps=26.0,
            desired_speed_mps=26.0,
            merge_x_m=merge_x,
            predecessor_x_m=xf,
        )
    )
    assert rear.status is SolveStatus.OPTIMAL and rear.trajectory is not None
    _, xr, vr = rear.trajectory.nodes()
    assert merge_x - xr[-1] >= d(vr[-1]) - 1e-6
    assert np.all(xf - xr - d(vr) >= -1e-6)  # eq. 11a to the planned front vehicle
    lim = planner_params.limits
    assert np.all(rear.trajectory.accel_mps2 >= lim.accel_min_mps2 - 1e-9)
    assert np.all(vr >= lim.speed_min_mps - 1e-6)


def test_rear_that_cannot_fall_back_is_infeasible(vehicle_ocp: FixedHorizonOcp) -> None:
    result = vehicle_ocp.solve(problem(OcpKind.REAR, x0_m=120.0, merge_x_m=128.5))
    assert result.status is SolveStatus.INFEASIBLE and result.trajectory is None


def test_front_that_cannot_get_ahead_is_infeasible(vehicle_ocp: FixedHorizonOcp) -> None:
    p = problem(OcpKind.FRONT, x0_m=0.0, merge_x_m=128.5, merge_gap_m=19.2)
    result = vehicle_ocp.solve(p)
    assert result.status is SolveStatus.INFEASIBLE
    assert "extreme-profile" in result.message  # decided without the solver
    assert not vehicle_ocp.solve(p, exact_feasibility=False).feasible


@pytest.mark.slow
def test_exact_feasibility_agrees_with_ipopt(vehicle_ocp: FixedHorizonOcp) -> None:
    """The hardest-braking test and IPOPT give the same verdicts on random REAR/KEEP QPs."""
    rng = np.random.default_rng(7)
    verdicts = []
    for _ in range(60):
        horizon = float(rng.uniform(0.5, 5.0))
        kind = OcpKind.REAR if rng.random() < 0.6 else OcpKind.KEEP_LANE
        x0, v0 = 0.0, float(rng.uniform(16.0, 34.0))
        n = vehicle_ocp.settings.intervals
        t = np.linspace(0.0, horizon, n + 1)
        lead_v = float(rng.uniform(15.0, 32.0))
        pred = float(rng.uniform(5.0, 40.0)) + lead_v * t
        p = problem(
            kind,
            horizon_s=horizon,
            x0_m=x0,
            v0_mps=v0,
            merge_x_m=float(rng.uniform(0.0, 150.0)),
            predecessor_x_m=pred,
        )
        fast = vehicle_ocp.solve(p)
        slow = vehicle_ocp.solve(p, exact_feasibility=False)
        verdicts.append(fast.status)
        # IPOPT may give up on an infeasible QP (FAILED) rather than prove it infeasible
        assert fast.status in (SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE)
        assert fast.feasible == slow.feasible
        if fast.feasible:
            assert fast.cost == pytest.approx(slow.cost, rel=1e-9, abs=1e-9)
    assert SolveStatus.INFEASIBLE in verdicts and SolveStatus.OPTIMAL in verdicts


def test_human_response_with_full_compliance_is_the_reference(
    vehicle_ocp: FixedHorizonOcp,
) -> None:
    """Eq. 19 with P = 1 returns the reference: why CAVs can follow theirs directly."""
    reference = vehicle_ocp.solve(problem(OcpKind.KEEP_LANE))
    assert reference.trajectory is not None
    response = vehicle_ocp.solve(
        problem(
            OcpKind.HUMAN_RESPONSE,
            weight_accel=0.0,
            weight_tracking=1.0,
            weight_speed=0.0,
            reference_accel_mps2=reference.trajectory.accel_mps2,
        )
    )
    assert response.trajectory is not None
    assert np.allclose(response.trajectory.accel_mps2, reference.trajectory.accel_mps2, atol=1e-6)


def test_selfish_human_response(vehicle_ocp: FixedHorizonOcp) -> None:
    """Eq. 19 with P = 0: min int u^2 + H (v(t_f) - v_d)^2, so u = H dv / (1 + H^2)."""
    horizon, dv = 2.0, 2.0
    response = vehicle_ocp.solve(
        problem(
            OcpKind.HUMAN_RESPONSE,
            horizon_s=horizon,
            v0_mps=26.0,
            desired_speed_mps=28.0,
            weight_accel=1.0,
            weight_tracking=0.0,
            weight_speed=horizon,
            reference_accel_mps2=np.full(vehicle_ocp.settings.intervals, -3.0),
        )
    )
    assert response.trajectory is not None
    assert np.allclose(response.trajectory.accel_mps2, horizon * dv / (1 + horizon**2), atol=1e-6)


def test_vehicle_ocp_rejects_malformed_data(vehicle_ocp: FixedHorizonOcp) -> None:
    with pytest.raises(ValueError):
        vehicle_ocp.solve(problem(OcpKind.KEEP_LANE, horizon_s=0.0))
    with pytest.raises(ValueError):
        vehicle_ocp.solve(problem(OcpKind.KEEP_LANE, predecessor_x_m=np.zeros(3)))


def test_lateral_ocp_reaches_the_fast_lane(
    lateral_ocp: LateralOcp, planner_params: PlannerParams
) -> None:
    result = lateral_ocp.solve(3.0, 100.0, 29.5, alpha_phi=1.0, alpha_t=ALPHA_T)
    assert result.feasible and result.trajectory is not None
    end = result.trajectory.states[-1]
    assert end[1] == pytest.approx(4.0, abs=1e-6)
    assert end[2] == pytest.approx(0.0, abs=1e-6)
    assert 0.05 < result.move_time_s < 3.0
    assert np.all(np.abs(result.trajectory.steer_rad) <= planner_params.limits.steer_max_rad + 1e-7)
    ys = result.trajectory.states[:, 1]
    assert ys.min() >= -2.0 - 1e-9 and ys.max() <= 6.0 + 1e-9
    # a costlier steering makes the move slower
    slow = lateral_ocp.solve(3.0, 100.0, 29.5, alpha_phi=100.0, alpha_t=ALPHA_T)
    assert slow.move_time_s > result.move_time_s


def test_the_expanded_lateral_ocp_has_the_graphs_optimum(
    lateral_ocp: LateralOcp, planner_params: PlannerParams, paper
) -> None:
    """The SP solves eq. 21 expanded to scalar expressions (faster); the same problem as an
    MX graph gives the same steering and states."""
    graph = LateralOcp(
        planner_params.limits, paper.road.wheelbase_m, paper.road.lane_width_m, expand=False
    )
    for speed in (12.0, 29.5):
        ours = lateral_ocp.solve(3.0, 100.0, speed, alpha_phi=1.0, alpha_t=ALPHA_T)
        theirs = graph.solve(3.0, 100.0, speed, alpha_phi=1.0, alpha_t=ALPHA_T)
        assert ours.trajectory is not None and theirs.trajectory is not None
        assert ours.cost == pytest.approx(theirs.cost, rel=1e-9)
        np.testing.assert_allclose(ours.trajectory.states, theirs.trajectory.states, atol=1e-7)
        np.testing.assert_allclose(
            ours.trajectory.steer_rad, theirs.trajectory.steer_rad, atol=1e-7
        )


def test_ipopt_solves_from_several_threads_agree_with_one_thread(
    lateral_ocp: LateralOcp, vehicle_ocp: FixedHorizonOcp
) -> None:
    """The service solves from a pool of threads (and warms its solvers in one): IPOPT's
    MUMPS keeps global state and a solver's stats describe its last call, so concurrent
    solves are serialized; each thread gets its own problem's answer."""
    alphas = [0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
    alone = {a: lateral_ocp.solve(3.0, 100.0, 29.5, alpha_phi=a, alpha_t=ALPHA_T) for a in alphas}
    keep = vehicle_ocp.solve(problem(OcpKind.KEEP_LANE))
    with ThreadPoolExecutor(max_workers=4) as pool:
        lateral = list(
            pool.map(
                lambda a: (a, lateral_ocp.solve(3.0, 100.0, 29.5, alpha_phi=a, alpha_t=ALPHA_T)),
                alphas * 3,
            )
        )
        longitudinal = list(
            pool.map(lambda _: vehicle_ocp.solve(problem(OcpKind.KEEP_LANE)), range(12))
        )
    for a, result in lateral:
        assert result.status is alone[a].status
        assert result.move_time_s == pytest.approx(alone[a].move_time_s, rel=1e-9)
    for result in longitudinal:
        assert result.status is keep.status and result.cost == pytest.approx(keep.cost, rel=1e-9)
