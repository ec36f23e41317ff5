"""The tick record: what the SP decided at one sampling time, defined once.

It is what the ledger charges (``assessment``), the vehicles act on (``references``,
``lateral``, ``lateral_go``, ``costs_in_force``), the auditors read and the simulator
plots, in one vocabulary from planner to ledger to API:

=================  ======================  ==========================================
paper              name                    where
=================  ======================  ==========================================
C(k)               ``global_cost``         costs in force at t_k; after the update
c_i(k)             ``individual_cost``     costs in force at t_k; after the update
M_i(k)             ``compliance``          measured at t_k (eq. 18)
M̄_i(k)             ``compliance_avg``      the windowed average (eq. 3)
P_i                ``compliance_probability``  the SP's estimate (eq. 5)
e_i(t_k)           ``error``               ||x_i(t_k) - x_ref(t_k)|| (eq. 17)
=================  ======================  ==========================================

Plain frozen dataclasses of JSON-able values (no numpy, no pydantic): ``to_dict()`` and
``TickRecord.from_dict()`` are exact inverses (floats survive the JSON round trip bit for
bit), and the service publishes the same type as its OpenAPI schema.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from planner.vehicles import LateralTrajectory, LongitudinalTrajectory


class Phase(StrEnum):
    LONGITUDINAL = "longitudinal"
    LATERAL = "lateral"
    COMPLETED = "completed"
    FAILED = "failed"

    @property
    def ended(self) -> bool:
        return self in (Phase.COMPLETED, Phase.FAILED)


class Blocker(StrEnum):
    """Why C did not start its lateral move at a tick: the planner's own verdict, typed.

    The first that applies, in the order of the planner's steps: C's OCP (eq. 13), the
    merging pair (eqs. 14-16), eq. 20, the lateral OCP (eq. 21). On the tick at which a
    maneuver fails (T reached) it is the cause of the failure.
    """

    U_TOO_CLOSE = "u_too_close"
    """C's OCP is infeasible: C is already closer to U than d(v_C) (eq. 11b at t_k)."""
    U_BLOCKS_SPEED = "u_blocks_speed"
    """C's OCP is infeasible: behind U, C cannot reach the band of v_d (eq. 13b) within T
    and keep U's safe distance (eq. 11b) on the way."""
    SPEED_OUT_OF_REACH = "speed_out_of_reach"
    """C's OCP is infeasible even without U: the band of v_d is out of reach within T
    (the bounds of eq. 10)."""
    NO_GAP_FRONT = "no_gap_front"
    """No feasible pair; in the gap beside C, vehicle i cannot be ahead of C by t_f
    (eq. 14 with 11c infeasible)."""
    NO_GAP_REAR = "no_gap_rear"
    """No feasible pair; in the gap beside C, vehicle i+1 cannot fall behind C by t_f
    (eq. 15 with 11d infeasible)."""
    NO_GAP_REACHABLE = "no_gap_reachable"
    """Traffic mode: no gap of S(t) can be reached within the horizon, by C alone or with
    the pair's help."""
    EQ20_U = "eq20_u"
    """A pair is feasible, but eq. 20 does not hold yet: C is closer to U than d(v_C)."""
    EQ20_FRONT = "eq20_front"
    """A pair is feasible, but eq. 20 does not hold yet: C is closer to i than d(v_C)."""
    EQ20_REAR = "eq20_rear"
    """A pair is feasible, but eq. 20 does not hold yet: i+1 is closer to C than d(v_i+1)."""
    LATERAL_INFEASIBLE = "lateral_infeasible"
    """Eq. 20 holds, but the lateral OCP (eq. 21) has no solution (C nearly at rest)."""


def finite_or_none(value: float | None) -> float | None:
    """JSON has no infinity: an unbounded value (an infeasible cost, a maneuver time not
    reached) is None."""
    return None if value is None or not math.isfinite(value) else float(value)


@dataclass(frozen=True)
class PairRecord:
    """The merging pair (i*, i*+1) in force; None ids are the virtual vehicles 0 and M+1."""

    front_id: str | None
    rear_id: str | None
    numbering: tuple[int, int]
    """The pair in the paper's numbering of S(t_0): 1 = front, 0 and M+1 virtual."""


@dataclass(frozen=True)
class CostsRecord:
    """C(k) and every c_i(k) published at t_k, to which the drivers react."""

    global_cost: float
    individual_cost: dict[str, float]
    """c_i(k) of each agent, by vehicle id."""


@dataclass(frozen=True)
class AgentAssessment:
    """One agent's measurement at t_k and its cost after the update."""

    compliance: float
    """M_i(k)."""
    compliance_avg: float
    """M̄_i(k)."""
    compliance_probability: float
    """P_i: the SP's estimate in force over [t_k, t_{k+1})."""
    error: float
    """e_i(t_k)."""
    individual_cost: float
    """c_i(k+1), after this tick's update (eq. 2)."""
    measured_from: str = "report"
    """report (its own), observation (what the CAVs saw: its report was not believed) or
    none (nothing credible near t_k: M_i = 0), see ``planner.measurement.Source``."""


@dataclass(frozen=True)
class AssessmentRecord:
    """The compliance loop after this tick: C(k+1) and each measured agent."""

    global_cost: float
    """C(k+1), after this tick's update (eq. 1)."""
    agents: dict[str, AgentAssessment]


@dataclass(frozen=True)
class TrajectoryRecord:
    """A longitudinal reference: piecewise-constant acceleration on a uniform grid."""

    start_s: float
    step_s: float
    x0_m: float
    v0_mps: float
    accel_mps2: list[float]

    @classmethod
    def of(cls, trajectory: LongitudinalTrajectory) -> TrajectoryRecord:
        return cls(
            float(trajectory.start_s),
            float(trajectory.step_s),
            float(trajectory.x0_m),
            float(trajectory.v0_mps),
            [float(u) for u in trajectory.accel_mps2],
        )

    def trajectory(self) -> LongitudinalTrajectory:
        return LongitudinalTrajectory(
            self.start_s, self.step_s, self.x0_m, self.v0_mps, np.asarray(self.accel_mps2, float)
        )


@dataclass(frozen=True)
class LateralRecord:
    """C's lateral move: node states [x, y, theta] at constant speed, and the steering."""

    start_s: float
    step_s: float
    speed_mps: float
    states: list[list[float]]
    steer_rad: list[float]

    @classmethod
    def of(cls, trajectory: LateralTrajectory) -> LateralRecord:
        return cls(
            float(trajectory.start_s),
            float(trajectory.step_s),
            float(trajectory.speed_mps),
            [[float(v) for v in row] for row in trajectory.states],
            [float(phi) for phi in trajectory.steer_rad],
        )

    def trajectory(self) -> LateralTrajectory:
        return LateralTrajectory(
            self.start_s,
            self.step_s,
            self.speed_mps,
            np.asarray(self.states, dtype=float),
            np.asarray(self.steer_rad, dtype=float),
        )


@dataclass(frozen=True)
class TickRecord:
    """What the SP decided at t_k = ``time_s``."""

    k: int
    time_s: float
    phase: Phase
    pair: PairRecord | None
    """The pair in force (chosen at this tick, or the last one chosen)."""
    numbering: dict[str, int]
    """The paper's numbering of S(t_0): the front vehicle is 1."""
    costs_in_force: CostsRecord
    assessment: AssessmentRecord | None
    """None once the maneuver has ended (nothing is measured)."""
    references: dict[str, TrajectoryRecord]
    """Every participant's reference: a driver keeps its distance to its predecessor's."""
    fresh_references: bool
    """True when ``references`` were planned at this tick (vehicles re-plan on them)."""
    lateral_go: bool = False
    """C may start its lateral move now (eq. 20 holds)."""
    lateral: LateralRecord | None = None
    t_lateral_s: float | None = None
    """t^l - t_0, once the lateral move has started."""
    maneuver_time_s: float | None = None
    """t_f^l - t_0, once the lateral move is planned."""
    notes: list[str] = field(default_factory=list)
    solve_ms: dict[str, list[float]] = field(default_factory=dict)
    """Solve times of this tick's OCPs by kind (merging_cav, front, rear, ...)."""
    blocker: Blocker | None = None
    """Why C did not start its lateral move at this longitudinal tick (None when it did,
    and in the lateral and ended phases); on the tick that fails the maneuver, the
    failure's cause."""
    region_id: str | None = None
    """The region of road whose C(k) this maneuver reads (``costs_in_force.global_cost``
    is the region's C in force at t_k; ``planner.regions``); None: the maneuver keeps a C
    of its own (a stepped maneuver in one period, the paper's setting)."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON document of this record (see :meth:`from_dict`)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TickRecord:
        pair = data["pair"]
        costs = data["costs_in_force"]
        assessment = data["assessment"]
        lateral = data["lateral"]
        return cls(
            k=int(data["k"]),
            time_s=float(data["time_s"]),
            phase=Phase(data["phase"]),
            pair=None
            if pair is None
            else PairRecord(
                pair["front_id"], pair["rear_id"], (pair["numbering"][0], pair["numbering"][1])
            ),
            numbering={str(v): int(n) for v, n in data["numbering"].items()},
            costs_in_force=CostsRecord(
                float(costs["global_cost"]), _floats(costs["individual_cost"])
            ),
            assessment=None
            if assessment is None
            else AssessmentRecord(
                float(assessment["global_cost"]),
                {v: AgentAssessment(**a) for v, a in assessment["agents"].items()},
            ),
            references={v: TrajectoryRecord(**t) for v, t in data["references"].items()},
            fresh_references=bool(data["fresh_references"]),
            lateral_go=bool(data["lateral_go"]),
            lateral=None if lateral is None else LateralRecord(**lateral),
            t_lateral_s=data["t_lateral_s"],
            maneuver_time_s=data["maneuver_time_s"],
            notes=list(data["notes"]),
            solve_ms={kind: list(times) for kind, times in data["solve_ms"].items()},
            blocker=None if data.get("blocker") is None else Blocker(data["blocker"]),
            region_id=data.get("region_id"),
        )

    # -- views --------------------------------------------------------------------------

    def role_of(self, vehicle_id: str, cav_id: str, obstacle_id: str) -> str:
        """The vehicle's part in the maneuver: merging, obstacle, front, rear or
        lane_keeping."""
        if vehicle_id == cav_id:
            return "merging"
        if vehicle_id == obstacle_id:
            return "obstacle"
        if self.pair is not None and vehicle_id == self.pair.front_id:
            return "front"
        if self.pair is not None and vehicle_id == self.pair.rear_id:
            return "rear"
        return "lane_keeping"


def _floats(values: dict[str, Any]) -> dict[str, float]:
    return {str(k): float(v) for k, v in values.items()}


def numbering_of_pair(
    front_id: str | None, rear_id: str | None, numbering: dict[str, int]
) -> tuple[int, int] | None:
    """(i*, i*+1) in the paper's numbering of S(t_0); None when a member joined S after
    t_0 (it has no number)."""
    front = 0 if front_id is None else numbering.get(front_id)
    rear = len(numbering) + 1 if rear_id is None else numbering.get(rear_id)
    if front is None or rear is None:
        return None
    return front, rear
