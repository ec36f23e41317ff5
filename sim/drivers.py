"""How the simulated vehicles answer the SP's references: the driver policies.

A policy turns the reference the SP issued at t_k into the plan the vehicle drives until
t_{k+1} (HighwayEnv layers its driver models on kinematics the same way):

* :class:`FollowReference` -- a CAV follows its reference exactly. (Eq. 19 with P = 1
  has the reference as its minimiser, since the reference satisfies the same
  constraints; the tests check it.)
* :class:`FollowReferenceSafely` -- a CAV that follows its reference where the reference
  keeps the safe distance to what is ahead of it, and else the closest plan that does
  (eq. 19 with P = 1 against that predecessor): the SUMO bridge's CAVs in the traffic
  mode, where the vehicle ahead may be one the SP does not plan for.
* :class:`HumanResponse` -- a human driver solves eq. 19 at every sampling time with its
  own compliance probability P_i = p(w_q q_i + w_c C + w_i c_i), computed from the costs
  the SP publishes (:class:`DriverModel`), and drives the first Delta of the solution. The
  selfish term (v(t_f) - v_d)^2 sits inside the integral of eq. 19; integrated over
  [t_k, t_f^k] it weighs (1 - P)(t_f^k - t_k). A *responsive* driver reacts to the costs
  with the scenario's weights, a *stubborn* one with small weights of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from planner.compliance import compliance_probability
from planner.forecast import human_response
from planner.problems import FixedHorizonSolver
from planner.record import CostsRecord
from planner.vehicles import LongitudinalTrajectory, Trajectory, VehicleState


@dataclass(frozen=True)
class DriverModel:
    """How a human driver turns published costs into a compliance probability (eq. 5)."""

    proclivity: float
    w_q: float
    w_c: float
    w_i: float

    def probability(self, global_cost: float, individual_cost: float) -> float:
        return compliance_probability(
            self.proclivity, global_cost, individual_cost, self.w_q, self.w_c, self.w_i
        )


@dataclass(frozen=True)
class Response:
    """What a driver does over [t_k, t_{k+1}): its plan, and its own P_i when human."""

    plan: LongitudinalTrajectory
    probability: float | None = None


class DriverPolicy(Protocol):
    def respond(
        self,
        vehicle_id: str,
        state: VehicleState,
        desired_speed_mps: float,
        reference: LongitudinalTrajectory,
        costs: CostsRecord,
        predecessor: Trajectory | None,
    ) -> Response:
        """The vehicle's answer to a fresh reference at t_k; ``predecessor`` is what it
        keeps its distance to (the plan published for the vehicle ahead)."""
        ...


class FollowReference:
    """A CAV: the reference is the plan."""

    def respond(
        self,
        vehicle_id: str,
        state: VehicleState,
        desired_speed_mps: float,
        reference: LongitudinalTrajectory,
        costs: CostsRecord,
        predecessor: Trajectory | None,
    ) -> Response:
        return Response(reference)


class FollowReferenceSafely:
    """A CAV: its reference where that keeps d(v) to ``predecessor``; else eq. 19 with
    P = 1, the plan nearest the reference's accelerations that does (the reference itself
    when none can)."""

    def __init__(self, solver: FixedHorizonSolver) -> None:
        self.solver = solver

    def respond(
        self,
        vehicle_id: str,
        state: VehicleState,
        desired_speed_mps: float,
        reference: LongitudinalTrajectory,
        costs: CostsRecord,
        predecessor: Trajectory | None,
    ) -> Response:
        if predecessor is None:
            return Response(reference)
        plan = human_response(
            self.solver, reference, 1.0, desired_speed_mps, state.x_m, state.speed_mps, predecessor
        )
        return Response(plan)


class HumanResponse:
    """A human driver: eq. 19 with the driver's own compliance probability."""

    def __init__(self, model: DriverModel, solver: FixedHorizonSolver) -> None:
        self.model = model
        self.solver = solver

    def respond(
        self,
        vehicle_id: str,
        state: VehicleState,
        desired_speed_mps: float,
        reference: LongitudinalTrajectory,
        costs: CostsRecord,
        predecessor: Trajectory | None,
    ) -> Response:
        p = self.model.probability(costs.global_cost, costs.individual_cost.get(vehicle_id, 0.0))
        plan = human_response(
            self.solver, reference, p, desired_speed_mps, state.x_m, state.speed_mps, predecessor
        )
        return Response(plan, p)
