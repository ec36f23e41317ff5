"""A simulated human driver answers any reference, also what is left of a late one."""

import numpy as np
import pytest

from planner.merging import PlannerParams
from planner.record import CostsRecord
from planner.vehicles import LongitudinalTrajectory, VehicleState, cruise
from sim.drivers import DriverModel, FollowReferenceSafely, HumanResponse
from sim.solvers import human_solver


def test_a_driver_answers_what_is_left_of_a_late_reference(
    planner_params: PlannerParams,
) -> None:
    solver = human_solver(planner_params)
    n = solver.settings.intervals
    step = 0.1
    reference = LongitudinalTrajectory(0.0, step, 20.0, 25.0, np.full(n, 0.5))
    late = reference.from_time(0.25)  # a record that came 2.5 steps late
    assert late.intervals < n
    driver = HumanResponse(DriverModel(1.0, 1.0, 1.0, 1.0), solver)
    x, v, _ = late.at(0.25)
    answer = driver.respond(
        "h", VehicleState(x, 4.0, 0.0, v), 30.0, late, CostsRecord(0.0, {}), None
    )
    followed = answer.plan
    assert followed.start_s == 0.25
    assert abs(followed.end_s - late.end_s) < 1e-9  # over what is left of the reference
    assert abs(followed.at(late.end_s)[0] - late.at(late.end_s)[0]) < 0.5


def test_a_cav_follows_its_reference_unless_it_runs_into_what_is_ahead(
    planner_params: PlannerParams,
) -> None:
    """A CAV on a reference at 25 m/s: with free road it drives the reference exactly;
    behind a slower vehicle 50 m ahead (one the SP does not plan for) it keeps d(v) to it
    at every node, braking where the reference does not."""
    solver = human_solver(planner_params)
    n = solver.settings.intervals
    reference = LongitudinalTrajectory(0.0, 0.3, 100.0, 25.0, np.zeros(n))
    state = VehicleState(100.0, 0.0, 0.0, 25.0)
    cav = FollowReferenceSafely(solver)
    costs = CostsRecord(0.0, {})
    assert cav.respond("c", state, 30.0, reference, costs, None).plan is reference
    far = cruise(0.0, 1000.0, 25.0)  # a predecessor the reference keeps clear of
    assert cav.respond("c", state, 30.0, reference, costs, far).plan.accel_mps2 == (
        pytest.approx(reference.accel_mps2)
    )
    slower = cruise(0.0, 150.0, 16.0)
    plan = cav.respond("c", state, 30.0, reference, costs, slower).plan
    times, x, v = plan.nodes()
    ahead = [slower.at(float(t))[0] for t in times]
    d = planner_params.safety.distance_m
    assert all(ahead[j] - x[j] >= d(v[j]) - 1e-6 for j in range(n + 1))
    assert v[-1] < 21.0  # it braked
    _, x_ref, v_ref = reference.nodes()
    assert ahead[-1] - x_ref[-1] < d(v_ref[-1])  # the reference alone would close in
