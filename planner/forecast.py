"""Eq. 19 as the SP's forecast: how a human driver will answer a reference.

The paper's SP "estimate[s] [the HDV's] trajectory" by eq. 19: the driver minimises
P_i (u - u_ref)^2 + (1 - P_i)(u^2 + (v(t_f) - v_d)^2) over [t_k, t_f^k], keeping its safe
distance to the vehicle ahead. The bundled simulator's human drivers drive that answer
with their own P_i (sim.drivers.HumanResponse); the SP, planning with what it learned of a
driver (planner.response), forecasts it with the driver's learned P_i, and asks of each
candidate pair whether the gap its drivers will leave C at t_f satisfies eq. 20
(``MergeForecast``). One function builds eq. 19's problem for both.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np

from planner.merging import positions_on_grid
from planner.options import PairOption
from planner.problems import FixedHorizonProblem, FixedHorizonSolver, OcpKind, OcpResult
from planner.vehicles import LongitudinalTrajectory, Trajectory


def human_response(
    solver: FixedHorizonSolver,
    reference: LongitudinalTrajectory,
    probability: float,
    desired_speed_mps: float,
    x0_m: float,
    v0_mps: float,
    predecessor: Trajectory | None = None,
) -> LongitudinalTrajectory:
    """Eq. 19's answer of a driver at (x0, v0) with compliance probability P to
    ``reference`` over the reference's horizon, on the solver's grid; the reference itself
    when it has no horizon or when eq. 19 has no safe selfish answer on it (the driver then
    takes the SP's reference)."""
    if reference.intervals == 0:
        return reference
    p = probability
    start, horizon = reference.start_s, reference.step_s * reference.intervals
    n = solver.settings.intervals
    step = horizon / n
    accel = reference.accel_mps2
    if reference.intervals != n:  # what is left of a late record, on the solver's grid
        accel = np.array([reference.at(start + j * step)[2] for j in range(n)], dtype=float)
    problem = FixedHorizonProblem(
        kind=OcpKind.HUMAN_RESPONSE,
        start_s=start,
        horizon_s=horizon,
        x0_m=x0_m,
        v0_mps=v0_mps,
        desired_speed_mps=desired_speed_mps,
        weight_accel=1.0 - p,
        weight_tracking=p,
        weight_speed=(1.0 - p) * horizon,
        reference_accel_mps2=accel,
        predecessor_x_m=None
        if predecessor is None
        else positions_on_grid(predecessor, start, step, n),
    )
    trajectory = solver.solve(problem).trajectory
    return reference if trajectory is None else trajectory


@dataclass(frozen=True)
class MergeForecast:
    """What eq. 19 forecasts of a candidate pair at C's t_f: how many metres short of
    eq. 20's safe distances (``*_distance_m``) the forecast drivers leave C (0: safe)."""

    front_short_m: float = 0.0
    rear_short_m: float = 0.0
    front_distance_m: float = 1.0
    rear_distance_m: float = 1.0

    @property
    def short_m(self) -> float:
        return max(self.front_short_m, self.rear_short_m)

    @property
    def short_share(self) -> float:
        """The larger shortfall as a share of its safe distance."""
        return max(
            self.front_short_m / self.front_distance_m, self.rear_short_m / self.rear_distance_m
        )


class MergeForecaster:
    """Forecasts a pair's human drivers by eq. 19 with the P_i the SP plans with; a CAV, a
    virtual vehicle and a driver without a P_i follow their references (P = 1)."""

    def __init__(
        self,
        solver: FixedHorizonSolver,
        safety_distance: Callable[[float], float],
        desired_speed_mps: Mapping[str, float],
    ) -> None:
        self.solver = solver
        self.safety_distance = safety_distance
        self.desired_speed_mps = desired_speed_mps

    def forecast(
        self, option: PairOption, probabilities: Mapping[str, float]
    ) -> MergeForecast | None:
        """The pair's forecast at the t_f of C's plan for it (None: nothing to forecast:
        the pair is infeasible or C's plan is not known)."""
        cav = option.cav.trajectory if option.cav else None
        if not option.feasible or cav is None:
            return None
        end = cav.end_s
        x_c, v_c, _ = cav.at(end)
        front = self._answer(option.front_id, option.front, probabilities, None)
        rear = self._answer(option.rear_id, option.rear, probabilities, front)
        forecast = MergeForecast()
        if front is not None:
            d = self.safety_distance(v_c)
            short = max(0.0, d - (front.at(end)[0] - x_c))
            forecast = replace(forecast, front_short_m=short, front_distance_m=d)
        if rear is not None:
            x_r, v_r, _ = rear.at(end)
            d = self.safety_distance(v_r)
            forecast = replace(forecast, rear_short_m=max(0.0, d - (x_c - x_r)), rear_distance_m=d)
        return forecast

    def _answer(
        self,
        vehicle_id: str | None,
        result: OcpResult | None,
        probabilities: Mapping[str, float],
        predecessor: Trajectory | None,
    ) -> LongitudinalTrajectory | None:
        reference = None if result is None else result.trajectory
        if vehicle_id is None or reference is None:
            return None
        p = probabilities.get(vehicle_id)
        if p is None or p >= 1.0:
            return reference
        desired = self.desired_speed_mps.get(vehicle_id, reference.v0_mps)
        return human_response(
            self.solver, reference, p, desired, reference.x0_m, reference.v0_mps, predecessor
        )
