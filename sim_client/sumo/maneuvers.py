"""The SP's side of the bridge: vehicles registered as they enter, lane changes asked for,
ticked and answered, trips opened and settled.

A period is a trip (the paper's driving period): each human driver commits its toll as it
enters the network, in a period of its own opened for no CAV, and every maneuver it takes
part in assesses it there (the CAVs ask with ``driver_trips``); when it leaves the network
(its route's end, or SUMO removes it) its trip is closed: the charges of all its maneuvers
posted, the rest refunded. A vehicle takes part in one maneuver at a time: a CAV waits
while a vehicle in the SP's window at t_0, widened by a margin, is in another one.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

from planner.record import TickRecord
from planner.vehicles import (
    FAST_LANE,
    LateralTrajectory,
    LongitudinalTrajectory,
    Trajectory,
    cruise,
)
from sim_client.sdk import Conflict, ServiceError, SPError
from sim_client.sumo.anatomy import EndCause, Waiting, cause_of_failure
from sim_client.sumo.network import SLOW_LANE
from sim_client.sumo.traffic import LANE_CHANGE_MODE_DEFAULT, LANE_CHANGE_MODE_TRACI_ONLY

if TYPE_CHECKING:
    from sim_client.sumo.bridge import Bridge, Tracked

WAITS_MAX = 30
"""Ticks in a row refused with 409 (a report missing, or the maneuver ended on the
service) before the bridge aborts the maneuver: 3 s of simulated time."""


BESIDE_M = 50.0
"""The fast-lane vehicles whose speeds say how fast the lane moves beside a vehicle
(``zipper_m``)."""
SLOWER_BY_MPS = 2.0
"""How much slower than the vehicle's own lane the fast lane must move for it to keep its
lane (``zipper_m``)."""


class Outcome(StrEnum):
    COMPLETED = "completed"
    FAILED = "failed"
    """T reached before the merge was safe (eq. 20)."""
    ABORTED = "aborted"
    """A participant left the road (or the run ended) before the maneuver did."""
    REFUSED = "refused"
    """The SP refused the request (409: a vehicle not heard, a driver on no open trip)."""
    RELEASED_AT_LANE_END = "released_at_lane_end"
    """A CAV still in the slow lane near the lane drop, handed to LC2013."""


@dataclass
class Maneuver:
    id: str
    cav: str
    obstacle: str
    participants: list[str]
    """SUMO ids (C, U and S(t_0))."""
    start_s: float
    """t_0 on the road's clock (the SP's minus the run's offset)."""
    step_s: float
    next_k: int = 0
    waits: int = 0
    plans: dict[str, LongitudinalTrajectory] = field(default_factory=dict)
    lateral: LateralTrajectory | None = None
    records: list[TickRecord] = field(default_factory=list)
    sp_ids: dict[str, str] = field(default_factory=dict)
    """SUMO id of each SP id."""

    def next_time_s(self) -> float:
        return round(self.start_s + self.next_k * self.step_s, 6)

    def speeds(self, at_s: float) -> dict[str, float]:
        """What each vehicle under a reference drives at ``at_s``: its plan's speed; C at
        its lateral trajectory's constant speed once it moves."""
        out = {vid: plan.at(at_s)[1] for vid, plan in self.plans.items()}
        if self.lateral is not None:
            out[self.cav] = self.lateral.speed_mps
        return out

    def predecessor(
        self,
        vehicle_id: str,
        references: Mapping[str, LongitudinalTrajectory],
        lateral: LateralTrajectory | None,
        seen: Mapping[str, tuple[float, int, float]],
        time_s: float,
    ) -> Trajectory | None:
        """What a driver keeps its distance to: the nearest participant ahead in the fast
        lane, on the plan the SP published for it; C once its lateral move started (as
        ``sim.world`` does)."""
        x = seen[vehicle_id][0]
        if vehicle_id == self.cav and lateral is None and self.obstacle in seen:
            x_u, _, v_u = seen[self.obstacle]  # C, in the slow lane: U ahead of it
            return cruise(time_s, x_u, v_u)
        ahead = [
            (xv, vid, v)
            for vid, (xv, lane, v) in seen.items()
            if vid not in (vehicle_id, self.obstacle)
            and (lane == FAST_LANE or (lateral is not None and vid == self.cav))
            and xv > x
        ]
        if not ahead:
            return None
        x_ahead, nearest, v_ahead = min(ahead)
        if nearest == self.cav and lateral is not None:
            return lateral
        sp_id = next((s for s, v in self.sp_ids.items() if v == nearest), nearest)
        found = references.get(sp_id)
        return found if found is not None else cruise(time_s, x_ahead, v_ahead)


class Maneuvers:
    """Every maneuver of one run (``bridge.service`` is the SP)."""

    def __init__(self, bridge: Bridge) -> None:
        self.bridge = bridge
        assert bridge.service is not None
        self.service = bridge.service
        self.active: dict[str, Maneuver] = {}
        self.count = 0
        self.trips: dict[str, str] = {}
        """The open trip (period) of each human driver on the road, by SUMO id."""

    # -- entering ------------------------------------------------------------------------

    def register(self, fresh: list[Tracked]) -> dict[str, str]:
        """Each vehicle known to the SP with its q_i and desired speed; a human driver's
        wallet topped up and its trip opened with its toll. Returns each one's credential."""
        operator, bridge = self.service.operator, self.bridge
        credentials: dict[str, str] = {}
        for tracked in fresh:
            spec = tracked.spec
            try:
                issued = operator.register(
                    tracked.sp_id, spec.kind, spec.proclivity, spec.desired_speed_mps or None
                )
            except Conflict:  # registered by an earlier run on this service
                issued = operator.rotate_credential(tracked.sp_id)
            credentials[tracked.sp_id] = tracked.credential = issued.credential
            tracked.report_key = issued.report_key
            if spec.kind == "HDV":
                run_vehicle = f"{bridge.tag}.{spec.id}"  # one per run, a driver or not
                operator.top_up(
                    tracked.sp_id, bridge.co.bridge.top_up_tokens, f"{run_vehicle}.topup"
                )
                trip = f"{run_vehicle}.trip"
                operator.open_period(trip, {tracked.sp_id: bridge.co.bridge.toll_tokens})
                self.trips[spec.id] = trip
        return credentials

    # -- asking --------------------------------------------------------------------------

    def start_requests(self, now_s: float) -> None:
        bridge = self.bridge
        for tracked in list(bridge.vehicles.values()):
            s = tracked.seen
            if (
                not self._asks(tracked)
                or tracked.maneuver is not None
                or tracked.released
                or s is None
                or s.lane != SLOW_LANE
            ):
                continue
            if not s.may_merge or s.changing:
                tracked.waiting = Waiting.CANNOT_MERGE
                continue
            if now_s < tracked.retry_at_s:
                tracked.waiting = Waiting.RETRY_WAIT
                continue
            obstacle = self._obstacle(tracked)
            held = obstacle is not None and obstacle.maneuver is not None
            if obstacle is None or (held and bridge.co.bridge.one_maneuver_per_vehicle):
                tracked.waiting = Waiting.NO_U if obstacle is None else Waiting.U_HELD
                continue
            if self._fast_lane_slower(tracked, obstacle):
                tracked.waiting = Waiting.FAST_LANE_SLOWER
                continue
            window = self._window(tracked, obstacle)
            if window is None:  # a vehicle in range is in another maneuver: wait
                tracked.waiting = Waiting.WINDOW_HELD
                continue
            t = time.perf_counter()
            self._request(tracked, obstacle, window, now_s)
            bridge.clock.requests_s += time.perf_counter() - t

    def _asks(self, tracked: Tracked) -> bool:
        """Who asks for a lane change out of the slow lane: a CAV; with ``advise_humans``
        a human driver too (its own app asks, for it)."""
        kind = tracked.spec.kind
        return kind == "CAV" or (kind == "HDV" and self.bridge.co.bridge.advise_humans)

    def _obstacle(self, tracked: Tracked) -> Tracked | None:
        """U for a vehicle that may ask: a slow vehicle close ahead, or the lane end (a
        human driver asks only behind the lane end, within ``human_request_m`` of it)."""
        bridge, rules = self.bridge, self.bridge.co.bridge
        if tracked.spec.kind == "HDV":
            return bridge.lane_end(tracked, rules.human_request_m)
        leader = bridge.traffic.leader(tracked.spec.id, rules.request_gap_m)
        obstacle = None if leader is None else bridge.vehicles.get(leader[0])
        if obstacle is None or obstacle.spec.kind != "obstacle":
            behind_car = leader is not None and not rules.lane_end_behind_leader
            obstacle = None if behind_car else bridge.lane_end(tracked)
        return obstacle

    def _fast_lane_slower(self, tracked: Tracked, obstacle: Tracked) -> bool:
        """(``zipper_m``) The fast lane beside it (within ``BESIDE_M``) moves more than
        ``SLOWER_BY_MPS`` slower than its own lane (U, or itself behind the lane end) and
        the lane end is farther than ``zipper_m``: a merge now would stop it in a lane that
        still moves."""
        bridge = self.bridge
        zipper, drop = bridge.co.bridge.zipper_m, bridge.co.road.lane_drop_m
        s, u = tracked.seen, obstacle.seen
        if zipper is None or drop is None or s is None or u is None:
            return False
        if drop - bridge.co.road.origin_m - s.x_m <= zipper:
            return False
        own = s.speed_mps if obstacle.virtual else u.speed_mps
        beside = [
            t.seen.speed_mps
            for t in bridge.vehicles.values()
            if t.seen is not None
            and t.seen.lane == FAST_LANE
            and abs(t.seen.x_m - s.x_m) <= BESIDE_M
        ]
        return bool(beside) and sum(beside) / len(beside) < own - SLOWER_BY_MPS

    def _window(self, cav: Tracked, obstacle: Tracked) -> list[Tracked] | None:
        """The fast-lane vehicles in (the widened) range, None when one is busy."""
        setup, margin = self.bridge.ccc.maneuver, self.bridge.co.bridge.period_margin_m
        assert cav.seen is not None and obstacle.seen is not None
        low = cav.seen.x_m - setup.sensor_rear_m - margin
        high = obstacle.seen.x_m + setup.sensor_front_m + margin
        found = [
            t
            for t in self.bridge.vehicles.values()
            if t.seen is not None and t.seen.lane == FAST_LANE and low <= t.seen.x_m <= high
        ]
        busy = any(t.maneuver is not None for t in found)
        return None if busy and self.bridge.co.bridge.one_maneuver_per_vehicle else found

    def _request(
        self, cav: Tracked, obstacle: Tracked, window: list[Tracked], now_s: float
    ) -> None:
        bridge = self.bridge
        self.count += 1
        maneuver_id = f"{cav.sp_id}.m{self.count}"
        cav.retry_at_s = now_s + bridge.co.bridge.retry_after_s
        if cav.stream is None:  # a human driver's app: its ticks go over a stream of its own
            bridge.open_stream(cav)
        try:  # the request is REST only (and not retried: not idempotent)
            created = self.service.vehicle(cav.sp_id, cav.credential).request_lane_change(
                maneuver_id, obstacle.sp_id, driver_trips=True
            )
        except ServiceError as exc:
            bridge.log.outcome(Outcome.REFUSED, cav.spec.id, now_s, detail=str(exc))
            if cav.spec.kind == "CAV":
                bridge.log.anatomy.refused(cav.spec.id)
            return
        bridge.log.anatomy.requested(cav.spec.id, now_s, human=cav.spec.kind == "HDV")
        cav.waiting = ""
        if cav.spec.kind == "HDV":  # the advised driver changes lanes when the SP says go
            bridge.traffic.lane_change_mode(cav.spec.id, LANE_CHANGE_MODE_TRACI_ONLY)
        sp_ids = {p: bridge.sumo_id(p) for p in created.participants}
        maneuver = Maneuver(
            maneuver_id,
            cav.spec.id,
            obstacle.spec.id,
            list(sp_ids.values()),
            now_s,
            bridge.co.sumo.step_s,
            sp_ids=sp_ids,
        )
        self.active[maneuver_id] = maneuver
        for vid in list(maneuver.participants):
            tracked = bridge.vehicles.get(vid)
            if tracked is None:
                continue
            if tracked.maneuver is None:
                tracked.maneuver = maneuver_id
                if vid != maneuver.obstacle:
                    bridge.take(vid)
            else:  # it follows another maneuver under way, and takes part in this one
                bridge.log.shared_participants += 1
        self._tick(maneuver)

    # -- ticking -------------------------------------------------------------------------

    def tick_all(self, sp_now_s: float) -> None:
        """Every maneuver's due ticks, in order (one a round; a tick that waited for a
        report is asked again at the next step, and the one after catches up)."""
        for _ in range(3):
            due = [
                m
                for m in self.active.values()
                if self.bridge.sp_time(m.next_time_s()) <= sp_now_s + 1e-9
            ]
            if not due:
                return
            for m in due:
                self._tick(m)

    def _tick(self, maneuver: Maneuver) -> None:
        bridge = self.bridge
        cav = bridge.vehicles[maneuver.cav]
        assert cav.stream is not None
        at_s = bridge.sp_time(maneuver.next_time_s())
        t = time.perf_counter()
        try:
            tick = bridge.loop.run_until_complete(cav.stream.tick(maneuver.id, at_s))
        except Conflict as exc:
            bridge.log.ticks_waited += 1  # a report missing: asked again next step
            maneuver.waits += 1
            if maneuver.waits >= WAITS_MAX:
                self._abort(
                    maneuver,
                    EndCause.TICKS_REFUSED,
                    f"{WAITS_MAX} ticks refused in a row, the last: {exc}",
                )
            return
        except SPError as exc:
            self.finish(maneuver, Outcome.ABORTED, EndCause.SERVICE_ENDED, str(exc))
            return
        finally:
            elapsed = time.perf_counter() - t
            bridge.clock.ticks_s += elapsed
            bridge.clock.tick_ms.append(1000 * elapsed)
        record = tick.record
        maneuver.waits = 0
        maneuver.records.append(record)
        maneuver.next_k = record.k + 1
        self._apply(maneuver, record)

    def _apply(self, maneuver: Maneuver, record: TickRecord) -> None:
        bridge = self.bridge
        if record.fresh_references and not record.phase.ended:
            self._follow_participants(maneuver, record)
            seen = {}
            for vid in maneuver.participants:
                observed = bridge.vehicles[vid].seen if vid in bridge.vehicles else None
                if observed is not None:
                    seen[vid] = (observed.x_m, observed.lane, observed.speed_mps)
            bridge.respond(maneuver, record, seen)
        if record.lateral is not None and maneuver.lateral is None:
            maneuver.lateral = record.lateral.trajectory()
            maneuver.plans.pop(maneuver.cav, None)
            bridge.change_lane(maneuver.cav)
        if record.phase.ended:
            if record.phase.value == "completed":
                outcome, cause = Outcome.COMPLETED, EndCause.COMPLETED.value
            else:
                outcome, cause = Outcome.FAILED, cause_of_failure(maneuver.records)
            self.finish(maneuver, outcome, cause, "; ".join(record.notes))

    def _follow_participants(self, maneuver: Maneuver, record: TickRecord) -> None:
        """S(t) as the tick has it (the SP re-forms it at every tick): a vehicle given a
        reference joins, one no longer given one is handed back to SUMO. A joiner that
        already follows another maneuver keeps following that one (counted)."""
        bridge = self.bridge
        current = {maneuver.sp_ids.setdefault(sp, bridge.sumo_id(sp)) for sp in record.references}
        current |= {maneuver.cav, maneuver.obstacle}
        for vid in sorted(current - set(maneuver.participants)):
            maneuver.participants.append(vid)
            tracked = bridge.vehicles.get(vid)
            if tracked is None:
                continue
            if tracked.maneuver is None:
                tracked.maneuver = maneuver.id
                bridge.take(vid)
            elif tracked.maneuver != maneuver.id:
                bridge.log.shared_participants += 1
        for vid in [v for v in maneuver.participants if v not in current]:
            maneuver.participants.remove(vid)
            maneuver.plans.pop(vid, None)
            bridge.release(vid, maneuver.id)

    # -- ending --------------------------------------------------------------------------

    def finish(self, maneuver: Maneuver, outcome: Outcome, cause: str, detail: str = "") -> None:
        """Release the participants to SUMO and log the outcome and its cause (the drivers'
        trips go on)."""
        bridge = self.bridge
        self.active.pop(maneuver.id, None)
        for vid in maneuver.participants:
            bridge.release(vid, maneuver.id)
            self._hand_over(vid)
        cav = bridge.vehicles.get(maneuver.cav)
        if cav is not None and outcome is not Outcome.COMPLETED:
            cav.retry_at_s = bridge.now_s + bridge.co.bridge.retry_after_s
        if cav is not None and cav.spec.kind == "HDV":  # a human driver again
            bridge.traffic.lane_change_mode(maneuver.cav, LANE_CHANGE_MODE_DEFAULT)
        bridge.log.maneuver(maneuver, outcome, cause, detail)

    def _hand_over(self, vehicle_id: str) -> None:
        """A vehicle released by one maneuver that takes part in another under way follows
        that one from its next tick."""
        tracked = self.bridge.vehicles.get(vehicle_id)
        if tracked is None or tracked.maneuver is not None:
            return
        if self.bridge.co.bridge.one_maneuver_per_vehicle:
            return  # (a joiner of a second maneuver is planned around there only)
        for other in self.active.values():
            if vehicle_id in other.participants:
                tracked.maneuver = other.id
                if vehicle_id != other.obstacle:
                    self.bridge.take(vehicle_id)
                return

    def left(self, gone: list[str], now_s: float) -> None:
        """Vehicles that left the road (their route's end, or SUMO removed them): the
        operator aborts their maneuvers (the last tick assessed first), and each human
        driver's trip is settled."""
        gone_set = set(gone)
        for maneuver in list(self.active.values()):
            lost = [v for v in maneuver.participants if v in gone_set]
            if lost:
                self._abort(
                    maneuver,
                    EndCause.PARTICIPANT_LEFT,
                    f"{', '.join(lost)} left the road at t = {now_s:.1f} s",
                )
        self._settle([v for v in gone if v in self.trips])

    def close_all(self) -> None:
        """The run ended: every maneuver aborted, every trip still open settled."""
        for maneuver in list(self.active.values()):
            self._abort(maneuver, EndCause.RUN_ENDED, "the run ended")
        self._settle(sorted(self.trips))

    def _settle(self, drivers: list[str]) -> None:
        """Close each driver's trip and log its toll: committed, forfeited, refunded."""
        bridge, toll = self.bridge, self.bridge.co.bridge.toll_tokens
        for vid in drivers:
            settled = self.service.operator.close_period(self.trips[vid])
            del self.trips[vid]  # (a close that failed is tried again at the run's end)
            sp_id = bridge.sp_id(vid)
            charged = settled.charged_tokens.get(sp_id, 0)
            refunded = settled.refunded_tokens.get(sp_id, toll - charged)
            bridge.log.trip(bridge.specs.get(vid), toll, charged, refunded)

    def give_up(self, driver: str) -> None:
        """A human driver at the lane end stops following the SP's advice: the maneuver it
        is C of ends, and LC2013 takes it in as it would any driver."""
        for maneuver in list(self.active.values()):
            if maneuver.cav == driver:
                self._abort(maneuver, EndCause.LANE_END_REACHED, "C reached the lane end")

    def _abort(self, maneuver: Maneuver, cause: EndCause, detail: str) -> None:
        try:
            self.service.operator.abort_maneuver(maneuver.id)
        except Conflict:
            pass  # it had ended meanwhile
        self.finish(maneuver, Outcome.ABORTED, cause.value, detail)
