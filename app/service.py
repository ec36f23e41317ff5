"""The Social Planner: maneuvers driven by the vehicles' reports, on planner/ and ledger/.

Holds no math and no SQL: the planner decides, the registry and the ledger remember. Every
tick restores the lane-changing process from its stored snapshot and stores the new one,
so any SP process, or one restarted mid-maneuver, continues the same maneuver.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from app.errors import Conflict, Forbidden
from app.security import digest, new_token
from ledger.errors import (
    AlreadyExists,
    ConflictingUpdate,
    InvalidInput,
    NotFound,
    PeriodClosed,
)
from ledger.models import PeriodStatus
from ledger.rules import ChargeRule
from ledger.schemas import AssessmentRow
from ledger.service import Ledger
from planner.compliance import ControllerMode
from planner.maneuver import (
    LaneChangeProcess,
    ManeuverParams,
    Phase,
    TickReport,
    VehicleInfo,
)
from planner.merging import MergePlanner
from planner.ocp import LateralOcp
from planner.scenario import Scenario, parse_scenario
from planner.snapshot import restore, snapshot, trajectory_to_dict, vehicles_of
from planner.vehicles import VehicleKind, VehicleState
from registry import (
    REPORT_HISTORY_S,
    ManeuverRecord,
    Registry,
    StoredTick,
    VehicleRecord,
)

AUTH_CACHE_S = 2.0
AUTH_CACHE_SIZE = 100_000


@dataclass(frozen=True)
class IssuedCredential:
    vehicle: VehicleRecord
    token: str


class SocialPlanner:
    def __init__(self, ledger: Ledger, registry: Registry, scenario: Scenario) -> None:
        self.ledger, self.registry, self.scenario = ledger, registry, scenario
        self._solvers_by_params: dict[Any, tuple[MergePlanner, LateralOcp]] = {}
        self._auth_cache: dict[str, tuple[VehicleRecord | None, float]] = {}

    # -- parameters ----------------------------------------------------------------------

    def scenario_with(self, config: dict[str, Any]) -> Scenario:
        """The base scenario with the operator's overrides, validated like a file."""
        if not config:
            return self.scenario
        data = self.scenario.model_dump(mode="json")
        for section in ("compliance", "maneuver", "weights"):
            data[section].update(config.get(section, {}))
        return parse_scenario(data, "configuration")

    def set_config(self, config: dict[str, Any]) -> int:
        """Replace the parameter overrides; maneuvers already running keep theirs."""
        self.scenario_with(config)
        ChargeRule(**config.get("charge_rule", {}))
        return self.registry.config.set(config)

    def params_for(self, config: dict[str, Any]) -> ManeuverParams:
        mode = ControllerMode(config.get("controller_mode", ControllerMode.BOTH.value))
        return self.scenario_with(config).maneuver_params(mode)

    def _solvers(self, params: ManeuverParams) -> tuple[MergePlanner, LateralOcp]:
        key = (params.planner, params.wheelbase_m, params.lane_width_m)
        if key not in self._solvers_by_params:
            self._solvers_by_params[key] = (
                MergePlanner(params.planner),
                LateralOcp(params.planner.limits, params.wheelbase_m, params.lane_width_m),
            )
        return self._solvers_by_params[key]

    def open_period(self, period_id: str, tolls: dict[str, int]) -> Any:
        """Open a period under the charge rule in force (the ledger freezes it)."""
        _, config = self.registry.config.get()
        return self.ledger.open_period(
            period_id, tolls, rule=ChargeRule(**config.get("charge_rule", {}))
        )

    # -- vehicles ------------------------------------------------------------------------

    def register_vehicle(
        self,
        vehicle_id: str,
        station_type: str,
        desired_speed_mps: float | None,
        proclivity: float,
        lifetime_s: float,
        wallet: bool = True,
    ) -> IssuedCredential:
        token = new_token()
        expires = int((time.time() + lifetime_s) * 1_000_000)
        record = self.registry.vehicles.register(
            vehicle_id, station_type, digest(token), expires, desired_speed_mps, proclivity
        )
        if wallet and station_type != "obstacle":
            try:
                self.ledger.create_wallet(vehicle_id, is_human=station_type == "HDV")
            except AlreadyExists:
                pass
        return IssuedCredential(record, token)

    def rotate_credential(self, vehicle_id: str, lifetime_s: float) -> IssuedCredential:
        record = self.registry.vehicles.get(vehicle_id)
        token = new_token()
        expires = int((time.time() + lifetime_s) * 1_000_000)
        self.registry.vehicles.set_credential(vehicle_id, digest(token), expires)
        self._auth_cache.clear()
        return IssuedCredential(record, token)

    def cached_authentication(self, token: str) -> tuple[bool, VehicleRecord | None]:
        """(True, what ``authenticate`` would answer) when the cache knows the credential,
        else (False, None); never touches the database."""
        cached = self._auth_cache.get(digest(token))
        if cached is None or cached[1] <= time.monotonic():
            return False, None
        return True, self._unexpired(cached[0])

    @staticmethod
    def _unexpired(record: VehicleRecord | None) -> VehicleRecord | None:
        if record is None or record.credential_expires_at_us < time.time() * 1_000_000:
            return None
        return record

    def authenticate(self, token: str) -> VehicleRecord | None:
        """The vehicle whose unexpired credential this is. Lookups are cached for
        ``AUTH_CACHE_S``: a credential rotated on another SP process stops working there
        within that time."""
        key = digest(token)
        now = time.monotonic()
        cached = self._auth_cache.get(key)
        if cached is not None and cached[1] > now:
            record: VehicleRecord | None = cached[0]
        else:
            record = self.registry.vehicles.by_credential(key)
            if len(self._auth_cache) >= AUTH_CACHE_SIZE:
                self._auth_cache.clear()
            self._auth_cache[key] = (record, now + AUTH_CACHE_S)
        return self._unexpired(record)

    # -- maneuvers -----------------------------------------------------------------------

    def request_lane_change(
        self,
        cav_id: str,
        maneuver_id: str,
        obstacle_id: str,
        period_id: str | None,
        continue_from_period: str | None = None,
    ) -> ManeuverRecord:
        """Step 1: C asks; S(t_0) is taken from the latest reports."""
        cav = self.registry.vehicles.get(cav_id)
        if cav.station_type != "CAV":
            raise Forbidden("only a CAV can request a cooperative lane change")
        obstacle = self.registry.vehicles.get(obstacle_id)
        if obstacle.station_type != "obstacle":
            raise Conflict(f"{obstacle_id!r} is not a slow vehicle (station type obstacle)")
        try:
            self.registry.maneuvers.get(maneuver_id)
        except NotFound:
            pass
        else:
            raise AlreadyExists(f"maneuver {maneuver_id!r} exists already")
        if period_id is not None:
            period = self.ledger.get_period(period_id)  # NotFound when unknown
            if period.status != PeriodStatus.OPEN:
                raise Conflict(f"period {period_id!r} is {period.status}")
            if period.last_k is not None:
                raise Conflict(f"period {period_id!r} has assessed another maneuver already")
        _, config = self.registry.config.get()
        scenario = self.scenario_with(config)
        lane, m = scenario.road.lane_width_m, scenario.maneuver
        reports = self.registry.reports.latest()
        if cav_id not in reports:
            raise Conflict(f"no state report from {cav_id!r} yet")
        c = reports[cav_id]
        # S(t_0) holds the vehicles heard from around t_0 (C's latest report): one silent
        # for longer than Delta/2 is not known to be there, and could never be ticked
        oldest = c.generation_time_s - m.sampling_period_s / 2
        reports = {vid: r for vid, r in reports.items() if r.generation_time_s >= oldest}
        if obstacle_id not in reports:
            raise Conflict(f"no state report from {obstacle_id!r} at t_0 = {c.generation_time_s}")
        u = reports[obstacle_id]
        participants = [cav_id, obstacle_id]
        for vid, r in sorted(reports.items()):
            if vid in participants or abs(r.y_m - lane) >= lane / 2:
                continue
            if c.x_m - m.sensor_rear_m <= r.x_m <= u.x_m + m.sensor_front_m:
                participants.append(vid)
        if period_id is not None:
            tolls = {t.vehicle_id for t in period.tolls}
            outside = [
                v
                for v in participants
                if v not in tolls and self.registry.vehicles.get(v).station_type == "HDV"
            ]
            if outside:
                raise Conflict(
                    f"human drivers {outside} are in range but not in period {period_id!r}: "
                    "open the period with them"
                )
        params = self.params_for(config)
        planner, lateral = self._solvers(params)
        # desired speeds not registered are the speeds at t_0 (S(t_0) itself is chosen on
        # the latest reports: at most Delta/2 away from t_0's positions)
        at_t0, _ = self._states_at(participants, c.generation_time_s, m.sampling_period_s)
        infos = self._infos(participants, {v: s.speed_mps for v, s in at_t0.items()})
        process = LaneChangeProcess(
            params, cav_id, obstacle_id, infos, c.generation_time_s, planner, lateral
        )
        if continue_from_period is not None:
            previous = self.ledger.controller_state(continue_from_period)
            process.compliance.seed(
                previous.global_cost, previous.individual_cost, previous.compliance_avg
            )
        return self.registry.maneuvers.create(
            maneuver_id, cav_id, obstacle_id, period_id, participants, snapshot(process), config
        )

    def _infos(self, participants: list[str], speeds: dict[str, float]) -> list[VehicleInfo]:
        infos = []
        for vid in participants:
            record = self.registry.vehicles.get(vid)
            kind = VehicleKind(record.station_type)
            desired = record.desired_speed_mps or speeds[vid]
            infos.append(VehicleInfo(vid, kind, desired, record.proclivity))
        return infos

    def tick(self, cav_id: str, maneuver_id: str, time_s: float) -> StoredTick:
        """Steps 3-5 at t_k, on the participants' reports nearest t_k. Idempotent per t_k."""
        maneuver = self.registry.maneuvers.get(maneuver_id)
        if maneuver.cav_id != cav_id:
            raise Forbidden("only the maneuver's CAV drives its ticks")
        scenario = self.scenario_with(maneuver.config)
        delta = scenario.maneuver.sampling_period_s
        start = float(maneuver.snapshot["start_s"])
        k = round((time_s - start) / delta)
        if not math.isclose(start + k * delta, time_s, abs_tol=delta / 100) or k < 0:
            raise InvalidInput(f"t_k must be t_0 + k Delta = {start} + k {delta}")
        if k < maneuver.next_k:
            done = self.registry.maneuvers.ticks(maneuver_id, after_k=k - 1, limit=1)
            if done and done[0].k == k:
                self._catch_up(maneuver, done[0])  # completes one a crash cut short
                return done[0]
            raise Conflict(f"tick {k} is not recorded")
        if maneuver.next_k > 0:  # first, the previous tick's assessment, if a crash lost it
            self._catch_up(maneuver, maneuver.next_k - 1)
        if k > maneuver.next_k:
            raise Conflict(f"the next tick is k = {maneuver.next_k}, not {k}")
        if maneuver.phase in (Phase.COMPLETED, Phase.FAILED):
            raise Conflict(f"the maneuver has ended ({maneuver.phase})")
        states, notes = self._states_at(maneuver.participants, time_s, delta)
        params = self.params_for(maneuver.config)
        planner, lateral = self._solvers(params)
        infos = None
        if vehicles_of(maneuver.snapshot) is None:  # a maneuver stored before they were kept
            infos = self._infos(
                maneuver.participants, {v: state.speed_mps for v, state in states.items()}
            )
        process = restore(maneuver.snapshot, params, infos, planner, lateral)
        report = process.tick(time_s, states)
        record = tick_record(report, process)
        record["notes"].extend(notes)
        tick = StoredTick(
            maneuver_id, report.k, time_s, report.phase.value, report.lateral_go, record
        )
        try:
            self.registry.maneuvers.save_tick(maneuver, snapshot(process), tick)
        except ConflictingUpdate:
            return self.tick(cav_id, maneuver_id, time_s)  # another process ticked: replay
        # the tick is stored first and assessed from its record, so a crash in between is
        # completed from the same values (a replay of t_k, or the next tick's catch-up)
        self._assess(maneuver, tick)
        return tick

    def _states_at(
        self, participants: list[str], time_s: float, delta: float
    ) -> tuple[dict[str, VehicleState], list[str]]:
        """Each participant's state at t_k: its report nearest t_k, carried to t_k at the
        reported speed and acceleration (a report at t_k itself is used as it is)."""
        latest = self.registry.reports.latest(participants)
        late = sorted(
            v
            for v in participants
            if v not in latest or latest[v].generation_time_s < time_s - delta / 2
        )
        if late:
            raise Conflict(f"waiting for state reports at t = {time_s} from {late}")
        history = self.registry.reports.between(
            participants, time_s - REPORT_HISTORY_S, time_s + REPORT_HISTORY_S
        )
        states: dict[str, VehicleState] = {}
        notes: list[str] = []
        for v in participants:
            nearest = min(
                [*history.get(v, []), latest[v]],
                key=lambda r: (abs(r.generation_time_s - time_s), r.generation_time_s),
            )
            dt = time_s - nearest.generation_time_s
            reported = VehicleState(
                nearest.x_m, nearest.y_m, nearest.heading_rad, nearest.speed_mps
            )
            states[v] = reported.predicted(dt, nearest.accel_mps2)
            if abs(dt) > delta / 2:
                notes.append(
                    f"no report from {v} within Delta/2 of t_k: its state is predicted from "
                    f"its report at {nearest.generation_time_s} s"
                )
        return states, notes

    def _catch_up(self, maneuver: ManeuverRecord, tick: StoredTick | int) -> None:
        """Assess a stored tick (or tick k) if a crash stopped the SP between storing and
        assessing it; reads only, unless the period lacks it."""
        if maneuver.period_id is None or not self._humans(maneuver):
            return
        period = self.ledger.get_period(maneuver.period_id)
        k = tick if isinstance(tick, int) else tick.k
        if period.status != PeriodStatus.OPEN or (period.last_k is not None and period.last_k >= k):
            return
        if isinstance(tick, int):
            done = self.registry.maneuvers.ticks(maneuver.maneuver_id, after_k=k - 1, limit=1)
            if not done or done[0].k != k:
                return
            tick = done[0]
        self._assess(maneuver, tick)

    def _humans(self, maneuver: ManeuverRecord) -> list[str]:
        stored = vehicles_of(maneuver.snapshot)
        if stored is not None:
            kinds = {info.vehicle_id: info.kind.value for info in stored}
        else:
            kinds = {v: self.registry.vehicles.get(v).station_type for v in maneuver.participants}
        return [v for v in maneuver.participants if kinds.get(v) == VehicleKind.HDV.value]

    def _assess(self, maneuver: ManeuverRecord, tick: StoredTick) -> None:
        """Append the tick's assessment of every human driver to the period (idempotent)."""
        state = tick.record["compliance"]
        if maneuver.period_id is None or state is None:
            return
        humans = self._humans(maneuver)
        if not humans:
            return
        rows = [
            AssessmentRow(
                v,
                state["local_cost"][v],
                state["measured"].get(v, 1.0),
                state["mbar"][v],
                state["probability"][v],
                state["errors"].get(v, 0.0),
            )
            for v in humans
        ]
        try:
            self.ledger.record_assessments(maneuver.period_id, tick.k, state["global_cost"], rows)
        except PeriodClosed:
            pass  # the operator settled the period: the rest of the maneuver is not charged

    def latest_tick(self, maneuver_id: str) -> StoredTick | None:
        maneuver = self.registry.maneuvers.get(maneuver_id)
        if maneuver.next_k == 0:
            return None
        ticks = self.registry.maneuvers.ticks(maneuver_id, after_k=maneuver.next_k - 2, limit=1)
        return ticks[0] if ticks else None

    def advice(self, vehicle_id: str, maneuver_id: str) -> dict[str, Any]:
        """What the SP tells one vehicle after the latest tick."""
        maneuver = self.registry.maneuvers.get(maneuver_id)
        if vehicle_id not in maneuver.participants:
            raise Forbidden(f"{vehicle_id!r} takes no part in maneuver {maneuver_id!r}")
        tick = self.latest_tick(maneuver_id)
        if tick is None:
            raise Conflict("no tick yet: the maneuver's CAV has not started it")
        record = tick.record
        compliance = record["compliance"] or {}
        return {
            "maneuver_id": maneuver_id,
            "station_id": vehicle_id,
            "k": tick.k,
            "time_s": tick.time_s,
            "phase": tick.phase,
            "role": _role(vehicle_id, maneuver, record),
            "advised_trajectory": record["references"].get(vehicle_id),
            "global_cost": record["costs_in_force"]["global_cost"],
            "individual_cost": record["costs_in_force"]["local_cost"].get(vehicle_id, 0.0),
            "compliance_avg": compliance.get("mbar", {}).get(vehicle_id),
            "lateral_go": tick.lateral_go if vehicle_id == maneuver.cav_id else None,
            "lateral": record["lateral"],
            "references": record["references"],
        }


def _role(vehicle_id: str, maneuver: ManeuverRecord, record: dict[str, Any]) -> str:
    if vehicle_id == maneuver.cav_id:
        return "merging"
    if vehicle_id == maneuver.obstacle_id:
        return "obstacle"
    pair = record["pair"]
    if pair and vehicle_id == pair["front_id"]:
        return "front"
    if pair and vehicle_id == pair["rear_id"]:
        return "rear"
    return "lane_keeping"


def tick_record(report: TickReport, process: LaneChangeProcess) -> dict[str, Any]:
    """The JSON view of one tick: what vehicles and auditors read back."""
    pair = report.pair
    state = report.compliance
    lateral = report.lateral
    return {
        "k": report.k,
        "time_s": report.time_s,
        "phase": report.phase.value,
        "pair": None
        if pair is None
        else {
            "front_id": pair.front_id,
            "rear_id": pair.rear_id,
            "numbering": [
                0 if pair.front_id is None else report.numbering.get(pair.front_id),
                len(report.numbering) + 1
                if pair.rear_id is None
                else report.numbering.get(pair.rear_id),
            ],
        },
        "lateral_go": report.lateral_go,
        "t_lateral_s": None
        if process.lateral_start_s is None
        else process.lateral_start_s - process.start_s,
        "maneuver_time_s": None
        if not math.isfinite(process.maneuver_time_s)
        else process.maneuver_time_s,
        "costs_in_force": {
            "global_cost": report.costs_in_force[0],
            "local_cost": dict(report.costs_in_force[1]),
        },
        "compliance": None
        if state is None
        else {
            "global_cost": state.global_cost,
            "local_cost": dict(state.local_cost),
            "mbar": dict(state.mbar),
            "probability": dict(state.probability),
            "measured": dict(state.measured),
            "errors": dict(state.errors),
        },
        "fresh_references": report.fresh_references,
        "references": {v: trajectory_to_dict(t) for v, t in report.references.items()},
        "lateral": None
        if lateral is None
        else {
            "start_s": lateral.start_s,
            "step_s": lateral.step_s,
            "speed_mps": lateral.speed_mps,
            "states": lateral.states.tolist(),
            "steer_rad": lateral.steer_rad.tolist(),
        },
        "notes": list(report.notes),
        "solve_ms": {}
        if report.plan is None
        else {
            str(kind): [1000 * t for t in times]
            for kind, times in report.plan.solve_times_s.items()
        },
    }


__all__ = ["Conflict", "Forbidden", "IssuedCredential", "NotFound", "SocialPlanner", "tick_record"]
