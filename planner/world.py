"""Simulated vehicles that answer the SP: the "world" the lane-changing process drives.

* U (the slow vehicle) keeps its speed.
* C follows its longitudinal reference exactly, then its lateral trajectory after t^l.
* Fast-lane CAVs follow their references exactly. (Eq. 19 with P = 1 has the reference
  as its minimiser, since the reference satisfies the same constraints; tests check it.)
* Human drivers solve eq. 19 at every sampling time with their own compliance probability
  P_i = p(w_q q_i + w_c C + w_i c_i), computed from the costs the SP publishes, and drive
  the first Delta of the solution. The selfish term (v(t_f) - v_d)^2 sits inside the
  integral of eq. 19; integrated over [t_k, t_f^k] it weighs (1 - P)(t_f^k - t_k).

The world integrates the double integrator exactly over each sampling period, so a
vehicle that follows its reference is exactly on it at t_{k+1}.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from planner.compliance import compliance_probability
from planner.maneuver import TickReport
from planner.merging import Trajectory, positions_on_grid
from planner.ocp import FixedHorizonProblem, FixedHorizonSolver, OcpKind
from planner.vehicles import LongitudinalTrajectory, VehicleKind, VehicleState, cruise


@dataclass(frozen=True)
class DriverModel:
    """How a human driver turns published costs into a compliance probability (eq. 5)."""

    proclivity: float
    w_q: float
    w_c: float
    w_i: float

    def probability(self, global_cost: float, local_cost: float) -> float:
        return compliance_probability(
            self.proclivity, global_cost, local_cost, self.w_q, self.w_c, self.w_i
        )


@dataclass
class SimVehicle:
    vehicle_id: str
    kind: VehicleKind
    state: VehicleState
    desired_speed_mps: float
    driver: DriverModel | None = None
    plan: LongitudinalTrajectory | None = None


@dataclass
class Trace:
    """What every vehicle did: node states per sampling time and applied accelerations."""

    times_s: list[float] = field(default_factory=list)
    states: dict[str, list[VehicleState]] = field(default_factory=dict)
    accel_pieces: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    """(start, duration, u) pieces of applied longitudinal acceleration."""
    probability: dict[str, list[float]] = field(default_factory=dict)

    def energy(self, vehicle_id: str, until_s: float | None = None) -> float:
        """Integral of u^2 dt the vehicle applied (up to ``until_s``)."""
        total = 0.0
        for start, duration, u in self.accel_pieces.get(vehicle_id, []):
            if until_s is not None:
                duration = min(duration, max(until_s - start, 0.0))
            total += duration * u * u
        return total


class KinematicWorld:
    """Vehicles integrated exactly on the double integrator (lateral: C's bicycle plan)."""

    def __init__(
        self,
        vehicles: Sequence[SimVehicle],
        human_ocp: FixedHorizonSolver,
        cav_id: str,
        lane_width_m: float,
        start_s: float = 0.0,
    ) -> None:
        self.vehicles = {v.vehicle_id: v for v in vehicles}
        self.human_ocp = human_ocp
        self.cav_id = cav_id
        self.lane_width_m = lane_width_m
        self.time_s = start_s
        self.trace = Trace()
        self._record()

    def states(self) -> dict[str, VehicleState]:
        return {vid: v.state for vid, v in self.vehicles.items()}

    def advance(self, report: TickReport, step_s: float) -> None:
        """Drive every vehicle from t_k to t_k + ``step_s`` given the SP's decisions."""
        t0, t1 = self.time_s, self.time_s + step_s
        fresh = report.fresh_references
        global_cost, local_costs = report.costs_in_force
        for vehicle in self.vehicles.values():
            if vehicle.kind is VehicleKind.OBSTACLE:
                vehicle.plan = cruise(t0, vehicle.state.x_m, vehicle.state.speed_mps)
            elif fresh and vehicle.vehicle_id in report.references:
                reference = report.references[vehicle.vehicle_id]
                if vehicle.driver is None or vehicle.kind is VehicleKind.CAV:
                    vehicle.plan = reference
                else:
                    p = vehicle.driver.probability(
                        global_cost, local_costs.get(vehicle.vehicle_id, 0.0)
                    )
                    self.trace.probability.setdefault(vehicle.vehicle_id, []).append(p)
                    vehicle.plan = self._human_response(vehicle, reference, report, p)
            elif vehicle.plan is None:
                vehicle.plan = cruise(t0, vehicle.state.x_m, vehicle.state.speed_mps)
        for vehicle in self.vehicles.values():
            self._move(vehicle, report, t0, t1)
        self.time_s = t1
        self._record()

    # -- pieces -------------------------------------------------------------------------

    def _human_response(
        self,
        vehicle: SimVehicle,
        reference: LongitudinalTrajectory,
        report: TickReport,
        probability: float,
    ) -> LongitudinalTrajectory:
        if reference.intervals == 0:
            return reference
        start, step, n = reference.start_s, reference.step_s, reference.intervals
        predecessor = self._predecessor(vehicle, report)
        horizon = step * n
        problem = FixedHorizonProblem(
            kind=OcpKind.HUMAN_RESPONSE,
            start_s=start,
            horizon_s=horizon,
            x0_m=vehicle.state.x_m,
            v0_mps=vehicle.state.speed_mps,
            desired_speed_mps=vehicle.desired_speed_mps,
            weight_accel=1.0 - probability,
            weight_tracking=probability,
            weight_speed=(1.0 - probability) * horizon,
            reference_accel_mps2=reference.accel_mps2,
            predecessor_x_m=None
            if predecessor is None
            else positions_on_grid(predecessor, start, step, n),
        )
        result = self.human_ocp.solve(problem)
        if result.trajectory is None:
            # no safe selfish answer on this horizon: the driver takes the SP's reference
            return reference
        return result.trajectory

    def _predecessor(self, vehicle: SimVehicle, report: TickReport) -> Trajectory | None:
        """What the driver keeps its distance to: the nearest vehicle ahead in its lane, on
        the plan the SP published for it; C counts from the start of its lateral move."""
        lane = self.lane_width_m
        merging = report.lateral is not None
        ahead = [
            v
            for v in self.vehicles.values()
            if v.vehicle_id != vehicle.vehicle_id
            and v.kind is not VehicleKind.OBSTACLE
            and (abs(v.state.y_m - lane) < lane / 2 or (merging and v.vehicle_id == self.cav_id))
            and v.state.x_m > vehicle.state.x_m
        ]
        if not ahead:
            return None
        nearest = min(ahead, key=lambda v: v.state.x_m)
        if nearest.vehicle_id == self.cav_id and report.lateral is not None:
            return report.lateral
        return report.references.get(nearest.vehicle_id) or cruise(
            self.time_s, nearest.state.x_m, nearest.state.speed_mps
        )

    def _move(self, vehicle: SimVehicle, report: TickReport, t0: float, t1: float) -> None:
        lateral = report.lateral if vehicle.vehicle_id == self.cav_id else None
        if lateral is not None and t1 > lateral.start_s + 1e-12:
            x, y, theta = lateral.at(t1)
            vehicle.state = VehicleState(x, y, theta, lateral.speed_mps)
            self.trace.accel_pieces.setdefault(vehicle.vehicle_id, []).append((t0, t1 - t0, 0.0))
            return
        plan = vehicle.plan
        assert plan is not None
        pieces = self.trace.accel_pieces.setdefault(vehicle.vehicle_id, [])
        t = t0
        for duration, u in plan.accel_between(t0, t1):
            pieces.append((t, duration, u))
            t += duration
        x, v, _ = plan.at(t1)
        vehicle.state = VehicleState(x, vehicle.state.y_m, vehicle.state.heading_rad, v)

    def _record(self) -> None:
        self.trace.times_s.append(self.time_s)
        for vid, vehicle in self.vehicles.items():
            self.trace.states.setdefault(vid, []).append(vehicle.state)


def speeds_within_bounds(trace: Trace, low: float, high: float, ids: Sequence[str]) -> bool:
    return all(low - 1e-6 <= s.speed_mps <= high + 1e-6 for vid in ids for s in trace.states[vid])


def min_gap(trace: Trace, leader: str, follower: str) -> float:
    gaps = [
        a.x_m - b.x_m for a, b in zip(trace.states[leader], trace.states[follower], strict=True)
    ]
    return float(np.min(gaps))
