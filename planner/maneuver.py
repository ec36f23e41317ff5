"""The lane-changing process, Steps 1-5 of paper Sec. III-D, as a tick-driven state machine.

At every sampling time t_k = t_0 + k Delta (the paper's "t_{k+1} = t_k + k Delta" is a slip
for t_k + Delta) the SP, given the measured states:

1. measures e_i(t_k) = ||x_i(t_k) - x_ref_i(t_k)|| against the reference it issued at
   t_{k-1} (a reference re-solved from the state measured at t_k would give e = 0 by
   construction); at t_0 there is no earlier reference and e_i = 0;
2. advances the compliance loop (M_i, Mbar_i, P_i, C, c_i; :mod:`planner.compliance`);
3. re-solves C's OCP and all candidate pairs (:mod:`planner.merging`);
4. checks the longitudinal safety condition (eq. 20) for the chosen pair; when it holds,
   t^l = t_k, C solves its lateral OCP (eq. 21) and gets ``lateral_go``;
5. otherwise waits for t_{k+1}. T of eq. 13c bounds the longitudinal maneuver: when t_k
   reaches t_0 + T without eq. 20 holding, the maneuver has failed (the paper's "Inf").

From t^l to t_f^l the SP keeps measuring and updating the compliance loop, and plans lane
keeping for the fast lane with C inserted ahead of i*+1. The maneuver time is t_f^l - t_0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import numpy as np

from planner.compliance import (
    Agent,
    ComplianceController,
    ComplianceParams,
    ComplianceState,
    ControllerMode,
)
from planner.eq20 import eq20_blocker, eq20_over_move, nearest_beside
from planner.forecast import MergeForecaster
from planner.lateral_fast import build_lateral_solver
from planner.measurement import Source
from planner.merging import MergePlanner, PlannerMode, PlannerParams
from planner.options import Chooser, PairOption, PlanVehicle, TickPlan, argmin
from planner.problems import LateralResult, LateralSolver, OcpKind
from planner.record import (
    AgentAssessment,
    AssessmentRecord,
    Blocker,
    CostsRecord,
    LateralRecord,
    PairRecord,
    Phase,
    TickRecord,
    TrajectoryRecord,
    finite_or_none,
    numbering_of_pair,
)
from planner.response import LearnedResponses
from planner.traffic import plan_for_traffic
from planner.vehicles import (
    FAST_LANE,
    LongitudinalTrajectory,
    Trajectory,
    VehicleKind,
    VehicleState,
    lane_index,
)


@dataclass(frozen=True)
class ManeuverParams:
    planner: PlannerParams
    compliance: ComplianceParams
    mode: ControllerMode
    sampling_period_s: float
    """Delta."""
    lane_width_m: float
    wheelbase_m: float
    """L_w of eq. 9."""
    alpha_phi: float
    """Weight of steering energy in eq. 21."""
    reselect_pair: bool = True
    """Re-choose the pair at every t_k (Step 4); False keeps the pair chosen at t_0."""
    lateral_accel_max_mps2: float = 4.0
    """Bound on C's lateral acceleration v^2 phi / L_w during the lateral move."""

    def __post_init__(self) -> None:
        if not self.sampling_period_s > 0:
            raise ValueError("the sampling period must be positive")


@dataclass(frozen=True)
class VehicleInfo:
    vehicle_id: str
    kind: VehicleKind
    desired_speed_mps: float
    proclivity: float = 1.0
    measured: bool = True
    """False for a human driver planned around but not measured (no toll covers it)."""


def _agent(vehicle: VehicleInfo) -> Agent:
    return Agent(vehicle.vehicle_id, vehicle.kind is VehicleKind.HDV, vehicle.proclivity)


def state_error(
    state: VehicleState, reference: LongitudinalTrajectory, lane_y_m: float, time_s: float
) -> float:
    """e_i(t_k) = ||x_i(t_k) - x_ref(t_k)|| over [x, y, theta, v] (eq. 17)."""
    x_ref, v_ref, _ = reference.at(time_s)
    dx, dy = state.x_m - x_ref, state.y_m - lane_y_m
    dv = state.speed_mps - v_ref
    return math.sqrt(dx * dx + dy * dy + state.heading_rad**2 + dv * dv)


class LaneChangeProcess:
    """The SP's side of one lane change by CAV ``cav_id`` behind the slow vehicle."""

    def __init__(
        self,
        params: ManeuverParams,
        cav_id: str,
        obstacle_id: str,
        vehicles: Sequence[VehicleInfo],
        start_s: float = 0.0,
        planner: MergePlanner | None = None,
        lateral_ocp: LateralSolver | None = None,
        compliance_state: ComplianceState | None = None,
    ) -> None:
        self.params = params
        self.cav_id, self.obstacle_id = cav_id, obstacle_id
        self.info = {v.vehicle_id: v for v in vehicles}
        for needed in (cav_id, obstacle_id):
            if needed not in self.info:
                raise ValueError(f"vehicle {needed!r} is not in the scenario")
        self.start_s = start_s
        self.planner = planner or MergePlanner(params.planner)
        self.lateral_ocp = lateral_ocp or build_lateral_solver(
            params.planner.limits, params.wheelbase_m, params.lane_width_m, params.planner.solver
        )
        agents = [_agent(v) for v in vehicles if v.kind is not VehicleKind.OBSTACLE and v.measured]
        self.compliance = ComplianceController(
            params.compliance, agents, params.mode, compliance_state
        )
        self.phase = Phase.LONGITUDINAL
        self.k = 0
        self.numbering: dict[str, int] = {}
        self.pair: PairOption | None = None
        self.locked_pair: tuple[str | None, str | None] | None = None
        self.references: dict[str, LongitudinalTrajectory] = {}
        self.lateral: LateralResult | None = None
        self.lateral_start_s: float | None = None
        self._sources: dict[str, str] = {}
        self.last_plan: TickPlan | None = None
        """The full plan of the last longitudinal tick (every pair option), for inspection."""
        self.learned: LearnedResponses | None = None
        """What the SP learned of the drivers, when it plans with it (set before each tick;
        None: the paper's planning)."""

    # -- public --------------------------------------------------------------------------

    def admit(self, vehicle: VehicleInfo, carried: tuple[float, float] | None = None) -> None:
        """Step 4: a fast-lane vehicle that came into S(t) is planned for from this tick
        on, and measured (M_i, c_i from their initial values, or from ``carried``: the
        c_i and M̄_i its driver's trip left) unless ``measured`` is False."""
        if vehicle.vehicle_id in self.info:
            return
        if vehicle.kind is VehicleKind.OBSTACLE:
            if self._traffic:  # planned around (predicted), never measured
                self.info[vehicle.vehicle_id] = vehicle
            return
        self.info[vehicle.vehicle_id] = vehicle
        if vehicle.measured:
            self.compliance.admit(_agent(vehicle), carried)

    def release(self, vehicle_id: str) -> None:
        """Step 4: a vehicle that left S(t) is no longer planned for or measured (what it
        was measured so far stays in the records)."""
        if vehicle_id in (self.cav_id, self.obstacle_id):
            raise ValueError("C and the slow vehicle take part to the end")
        self.info.pop(vehicle_id, None)
        self.compliance.release(vehicle_id)
        self.references.pop(vehicle_id, None)

    @property
    def maneuver_time_s(self) -> float:
        """t_f^l - t_0, or +inf when the maneuver is not (yet) complete."""
        if self.lateral is None or self.lateral.trajectory is None:
            return math.inf
        return self.lateral.trajectory.end_s - self.start_s

    def tick(
        self,
        time_s: float,
        states: Mapping[str, VehicleState],
        sources: Mapping[str, str] | None = None,
        allowances: Mapping[str, float] | None = None,
        alternatives: Mapping[str, Sequence[tuple[VehicleState, float]]] | None = None,
    ) -> TickRecord:
        """Steps 3-5 at t_k = ``time_s`` given every vehicle's state. ``sources`` says
        where each state comes from (``planner.measurement.Source``; default: its report);
        a human driver whose source is ``none`` is measured non-compliant. ``allowances``
        is the part of each error that measurement noise explains (it is forgiven).
        ``alternatives``: other states (each with its allowance) an agent may be measured
        from where the sources disagree: its error is the least of them all."""
        missing = set(self.info) - set(states)
        if missing:
            raise ValueError(f"no state reported for {sorted(missing)}")
        if self.phase is Phase.LATERAL and self._lateral_done(time_s):
            self.phase = Phase.COMPLETED
        sources = dict(sources or {})
        self._sources = {a: sources.get(a, Source.REPORT) for a in self.compliance.agents}
        if self.phase.ended:
            return self._record(time_s, self._costs(), None)
        costs = self._costs()
        unseen = [a for a, source in self._sources.items() if source == Source.NONE]
        errors = self._measured_errors(time_s, states, allowances or {}, alternatives or {})
        compliance = self.compliance.step(errors, unseen)
        if self.phase is Phase.LATERAL:
            self._plan_lane_keeping(time_s, states)
            return self._record(time_s, costs, compliance, fresh_references=True)
        return self._longitudinal(time_s, states, costs, compliance)

    def _measured_errors(
        self,
        time_s: float,
        states: Mapping[str, VehicleState],
        allowances: Mapping[str, float],
        alternatives: Mapping[str, Sequence[tuple[VehicleState, float]]],
    ) -> dict[str, float]:
        """Each agent's e_i(k), less what measurement noise explains, the least over the
        states it may be measured from."""
        errors = self._errors(time_s, states)
        for a, allowance in allowances.items():
            if a in errors:
                errors[a] = max(errors[a] - allowance, 0.0)
        for a, views in alternatives.items():
            if a in errors:
                for state, allowance in views:
                    error = self._error(a, state, time_s)
                    errors[a] = min(errors[a], max(error - allowance, 0.0))
        return errors

    def _longitudinal(
        self,
        time_s: float,
        states: Mapping[str, VehicleState],
        costs: CostsRecord,
        compliance: ComplianceState,
    ) -> TickRecord:
        """Steps 2-3 and 5 in the longitudinal phase: plan, choose the pair, check eq. 20,
        start the lateral move or fail at t_0 + T."""
        plan = self._plan(time_s, states, costs)
        self.last_plan = plan
        if not self.numbering:
            self.numbering = {vid: n + 1 for n, vid in enumerate(plan.candidates)}
        chosen = self._select(plan)
        if chosen is not None:
            self.pair = chosen
        self.references = dict(plan.references)
        notes = list(plan.notes)
        solve_ms = {
            str(kind): [1000 * t for t in times] for kind, times in plan.solve_times_s.items()
        }
        lateral_go = False
        d = self.params.planner.safety.distance_m
        # eq. 20 is checked for a pair this tick's plan found feasible; with none, the
        # process tries again at t_{k+1} (docs/planner.md)
        blocker = plan.blocker
        if chosen is not None:
            blocker = eq20_blocker(states, self.cav_id, self.obstacle_id, chosen, d)
        if chosen is not None and blocker is None:
            blocker = self._start_lateral(time_s, states, notes, solve_ms, chosen)
            lateral_go = blocker is None
        if not lateral_go and time_s - self.start_s >= self._deadline_s() - 1e-9:
            # eq. 13c: the longitudinal maneuver must end (t^l) by t_0 + T
            self.phase = Phase.FAILED
            notes.append(self._deadline_note())
        return self._record(
            time_s,
            costs,
            compliance,
            lateral_go=lateral_go,
            notes=notes,
            solve_ms=solve_ms,
            fresh_references=True,
            blocker=blocker,
        )

    # -- steps -------------------------------------------------------------------------

    def _costs(self) -> CostsRecord:
        """C(k) and every c_i(k) in force now, before this tick's update."""
        state = self.compliance.state
        return CostsRecord(state.global_cost, dict(state.individual_cost))

    def _errors(self, time_s: float, states: Mapping[str, VehicleState]) -> dict[str, float]:
        return {vid: self._error(vid, states[vid], time_s) for vid in self.compliance.agents}

    def _error(self, vid: str, state: VehicleState, time_s: float) -> float:
        """e_i(k): how far the agent's state lies from its reference at t_k."""
        lateral = self.lateral.trajectory if self.lateral else None
        if vid == self.cav_id and lateral is not None:
            x, y, theta = lateral.at(time_s)
            expected = np.array([x, y, theta, lateral.speed_mps])
            return float(np.linalg.norm(state.as_array() - expected))
        reference = self.references.get(vid)
        lane_y = 0.0 if vid == self.cav_id else self.params.lane_width_m
        return 0.0 if reference is None else state_error(state, reference, lane_y, time_s)

    @property
    def _traffic(self) -> bool:
        return self.params.planner.mode is PlannerMode.TRAFFIC

    def _fast_lane(self, states: Mapping[str, VehicleState]) -> list[PlanVehicle]:
        """The fast lane as planned: no obstacle (a truck is planned for by nobody; the
        traffic mode keeps C's move clear of it, ``_beside``)."""
        lane = self.params.lane_width_m
        return [
            self._plan_vehicle(vid, states)
            for vid, info in self.info.items()
            if info.kind is not VehicleKind.OBSTACLE
            and vid not in (self.cav_id, self.obstacle_id)
            and lane_index(states[vid].y_m, lane) == FAST_LANE
        ]

    def _beside(
        self, states: Mapping[str, VehicleState], pair: PairOption
    ) -> tuple[PlanVehicle | None, PlanVehicle | None]:
        """What C moves in between at its go: the nearer of the pair's i and the nearest
        fast-lane obstacle (a truck) ahead of C, and likewise behind it (the traffic mode
        plans no truck; it only keeps C's move clear of them)."""
        c_x, lane = states[self.cav_id].x_m, self.params.lane_width_m
        trucks = [
            self._plan_vehicle(vid, states)
            for vid, info in self.info.items()
            if info.kind is VehicleKind.OBSTACLE
            and vid != self.obstacle_id
            and lane_index(states[vid].y_m, lane) == FAST_LANE
        ]
        i, rear = (
            None if v is None else self._plan_vehicle(v, states)
            for v in (pair.front_id, pair.rear_id)
        )
        return nearest_beside(c_x, i, rear, trucks)

    def _plan_vehicle(self, vid: str, states: Mapping[str, VehicleState]) -> PlanVehicle:
        info, state = self.info[vid], states[vid]
        extra = 0.0
        if info.kind is VehicleKind.OBSTACLE and vid != self.obstacle_id and self._traffic:
            extra = self.params.planner.traffic.obstacle_extra_length_m
        return PlanVehicle(
            vid, info.kind, state.x_m, state.speed_mps, info.desired_speed_mps, extra
        )

    def _plan(
        self, time_s: float, states: Mapping[str, VehicleState], costs: CostsRecord
    ) -> TickPlan:
        choose = self._chooser(costs)
        if self.params.planner.mode is PlannerMode.TRAFFIC:
            plan = plan_for_traffic(
                self.planner,
                time_s,
                self._plan_vehicle(self.cav_id, states),
                self._plan_vehicle(self.obstacle_id, states),
                self._fast_lane(states),
                choose,
            )
        else:
            plan = self.planner.plan(
                time_s,
                self.start_s,
                self._plan_vehicle(self.cav_id, states),
                self._plan_vehicle(self.obstacle_id, states),
                self._fast_lane(states),
                only_pair=None if self.params.reselect_pair else self.locked_pair,
                choose=choose,
            )
        if self.learned is not None:
            plan.notes.extend(self._learned_notes(plan, costs))
        return plan

    def _chooser(self, costs: CostsRecord) -> Chooser:
        """Eq. 16's argmin, or, planning with what was learned, the chance constraint on
        the pair's compliance under the costs this tick publishes (the drivers act on them
        over [t_k, t_{k+1})) and eq. 19's forecast of its drivers with their learned P_i."""
        learned = self.learned
        if learned is None:
            return argmin
        return partial(
            learned.choose,
            global_cost=costs.global_cost,
            individual_cost=costs.individual_cost,
            forecast=self._forecaster().forecast,
        )

    def _forecaster(self) -> MergeForecaster:
        """Eq. 19 on the SP's side, by the solver of the pair's OCPs."""
        desired = {v: info.desired_speed_mps for v, info in self.info.items()}
        return MergeForecaster(
            self.planner.vehicle_ocp, self.params.planner.safety.distance_m, desired
        )

    def _learned_notes(self, plan: TickPlan, costs: CostsRecord) -> list[str]:
        assert self.learned is not None
        notes = [
            f"{v} is flagged stubborn (learned): planned around as an unmeasured vehicle"
            for v in plan.candidates
            if v in self.learned.stubborn
        ]
        plain = argmin(plan.options)
        if plan.chosen is not None and plain is not None and plain is not plan.chosen:
            chance = partial(
                self.learned.success,
                global_cost=costs.global_cost,
                individual_cost=costs.individual_cost,
            )
            notes.append(
                f"pair ({plan.chosen.front_id}, {plan.chosen.rear_id}) chosen over "
                f"({plain.front_id}, {plain.rear_id}): its drivers comply with probability "
                f"{chance(plan.chosen):.2f} (learned), the cheaper pair's {chance(plain):.2f}"
                + self._forecast_note(plain, costs)
            )
        return notes

    def _forecast_note(self, option: PairOption, costs: CostsRecord) -> str:
        assert self.learned is not None
        p = self.learned.probabilities(costs.global_cost, costs.individual_cost)
        forecast = self._forecaster().forecast(option, p)
        if forecast is None or forecast.short_share <= self.learned.forecast_tolerance:
            return ""
        return f"; eq. 19 forecasts it {forecast.short_m:.1f} m short of eq. 20 at t_f"

    def _deadline_s(self) -> float:
        """T (eq. 13c), or the traffic mode's deadline (its T bounds each horizon)."""
        planner = self.params.planner
        if planner.mode is PlannerMode.TRAFFIC:
            return planner.traffic.deadline_s
        return planner.maneuver_time_max_s

    def _deadline_note(self) -> str:
        if self.params.planner.mode is PlannerMode.TRAFFIC:
            return "the traffic mode's deadline reached before the merge was safe (eq. 20)"
        return "T reached before the merge was safe (eq. 20)"

    def _plan_lane_keeping(self, time_s: float, states: Mapping[str, VehicleState]) -> None:
        """During C's lateral move: plan lane keeping with C entering the lane ahead of
        i*+1."""
        inserted: dict[str, Trajectory] = {}
        if self.pair is not None and self.pair.rear_id is not None and self.lateral is not None:
            assert self.lateral.trajectory is not None
            inserted[self.pair.rear_id] = self.lateral.trajectory
        references, _ = self.planner.plan_lane_keeping(time_s, self._fast_lane(states), inserted)
        self.references = references

    def _lateral_done(self, time_s: float) -> bool:
        traj = self.lateral.trajectory if self.lateral else None
        return traj is not None and time_s >= traj.end_s - 1e-9

    def _select(self, plan: TickPlan) -> PairOption | None:
        if plan.chosen is not None and self.locked_pair is None:
            self.locked_pair = (plan.chosen.front_id, plan.chosen.rear_id)
        return plan.chosen

    def _start_lateral(
        self,
        time_s: float,
        states: Mapping[str, VehicleState],
        notes: list[str],
        solve_ms: dict[str, list[float]],
        pair: PairOption,
    ) -> Blocker | None:
        """C's lateral OCP (eq. 21) and, in the traffic mode, eq. 20 over its move; the
        move starts unless one blocks it (returned)."""
        c = states[self.cav_id]
        result = self.lateral_ocp.solve(
            time_s,
            c.x_m,
            c.speed_mps,
            self.params.alpha_phi,
            self.params.planner.alpha_t,
            lateral_accel_max_mps2=self.params.lateral_accel_max_mps2,
        )
        solve_ms.setdefault(OcpKind.LATERAL.value, []).append(1000 * result.solve_time_s)
        if not result.feasible:
            notes.append(f"lateral OCP {result.status}: waiting")
            return Blocker.LATERAL_INFEASIBLE
        if self._traffic:
            assert result.trajectory is not None
            i, rear = self._beside(states, pair)
            plan = None if i is None else self.references.get(i.vehicle_id)
            d = self.params.planner.safety.distance_m
            blocker = eq20_over_move(result.trajectory, i, plan, rear, d)
            if blocker is not None:
                notes.append(f"eq. 20 would not hold over C's lateral move ({blocker}): waiting")
                return blocker
        self.lateral = result
        self.lateral_start_s = time_s
        self.phase = Phase.LATERAL
        return None

    def _assessment(self, compliance: ComplianceState, costs: CostsRecord) -> AssessmentRecord:
        """The loop after this tick; planning with what was learned, each modelled
        driver's P_i is the learned one under the costs in force (what eq. 19 takes)."""
        assessment = assessment_of(compliance, self._sources)
        if self.learned is None:
            return assessment
        agents = dict(assessment.agents)
        for a, model in self.learned.models.items():
            if a in agents:
                p = model.probability(costs.global_cost, costs.individual_cost.get(a, 0.0))
                agents[a] = replace(agents[a], compliance_probability=p)
        return replace(assessment, agents=agents)

    def _pair_record(self) -> PairRecord | None:
        pair = self.pair
        if pair is None:
            return None
        numbering = numbering_of_pair(pair.front_id, pair.rear_id, self.numbering)
        # a member that joined S after t_0 has no number of S(t_0): its place in S(t_k)
        return PairRecord(pair.front_id, pair.rear_id, numbering or pair.numbering)

    def _record(
        self,
        time_s: float,
        costs: CostsRecord,
        compliance: ComplianceState | None,
        **fields: Any,
    ) -> TickRecord:
        """The record of this tick; counts the tick."""
        lateral = self.lateral.trajectory if self.lateral else None
        record = TickRecord(
            k=self.k,
            time_s=time_s,
            phase=self.phase,
            pair=self._pair_record(),
            numbering=dict(self.numbering),
            costs_in_force=costs,
            assessment=None if compliance is None else self._assessment(compliance, costs),
            references={v: TrajectoryRecord.of(t) for v, t in self.references.items()},
            fresh_references=fields.pop("fresh_references", False),
            lateral=None if lateral is None else LateralRecord.of(lateral),
            t_lateral_s=None
            if self.lateral_start_s is None
            else self.lateral_start_s - self.start_s,
            maneuver_time_s=finite_or_none(self.maneuver_time_s),
            **fields,
        )
        self.k += 1
        return record


def assessment_of(
    state: ComplianceState, sources: Mapping[str, str] | None = None
) -> AssessmentRecord:
    """The loop after a tick as the record shows it: each agent measured at this tick, and
    where its state came from."""
    sources = sources or {}
    return AssessmentRecord(
        state.global_cost,
        {
            a: AgentAssessment(
                compliance=state.compliance.get(a, 1.0),
                compliance_avg=state.compliance_avg[a],
                compliance_probability=state.compliance_probability[a],
                error=state.error.get(a, 0.0),
                individual_cost=state.individual_cost[a],
                measured_from=sources.get(a, Source.REPORT),
            )
            for a in state.compliance_probability  # the agents in S(t) now
        },
    )
