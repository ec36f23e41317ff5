"""What one co-simulation run measured, and its summary.

Throughput is counted where vehicles cross the bottleneck (the lane drop, or 50 m before
the road's end without one); travel times from entry to exit of the vehicles that left;
the minimum time headway over every follower with a leader (the nearest vehicle ahead
whose width overlaps its own, ``measures.leaders``; gap over the follower's speed, gap =
the leader's rear minus the follower's front); collisions and
emergency braking as SUMO counts them (``statistics.xml``), and every collision as it
happened.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from planner.record import TickRecord
from sim_client.sumo.anatomy import Anatomy
from sim_client.sumo.measures import MIN_SPEED_FOR_HEADWAY_MPS, leaders
from sim_client.sumo.network import VehicleSpec
from sim_client.sumo.scenario import Road

if TYPE_CHECKING:
    from sim_client.sumo.bridge import Tracked
    from sim_client.sumo.maneuvers import Maneuver, Outcome


def driver_class(spec: VehicleSpec) -> str:
    if spec.kind == "HDV":
        return "human (stubborn)" if spec.response_weights is not None else "human"
    return "CAV" if spec.kind == "CAV" else "slow vehicle"


@dataclass
class ManeuverLog:
    id: str
    cav: str
    outcome: str
    cause: str
    """``planner.record.Blocker`` of a failed maneuver's last tick, else ``EndCause``."""
    detail: str
    start_s: float
    participants: list[str]
    records: list[TickRecord]
    sp_ids: dict[str, str] = field(default_factory=dict)
    """The SUMO id of each SP id the maneuver named."""

    def pair(self) -> list[int] | None:
        last = next((r for r in reversed(self.records) if r.pair is not None), None)
        return None if last is None or last.pair is None else list(last.pair.numbering)

    def t_lateral_s(self) -> float | None:
        """t^l - t_0, when the lateral move started."""
        found = next((r.time_s for r in self.records if r.lateral_go), None)
        first = self.records[0].time_s if self.records else None
        return None if found is None or first is None else round(found - first, 6)

    def lateral_at_s(self) -> float | None:
        """t^l on the road's clock."""
        t_lateral = self.t_lateral_s()
        return None if t_lateral is None else round(self.start_s + t_lateral, 6)


@dataclass
class RunLog:
    reports: int = 0
    reports_refused: int = 0
    ticks_waited: int = 0
    shared_participants: int = 0
    """Vehicles the SP put into a second maneuver while they followed a first (each keeps
    following the first)."""
    collisions: list[tuple[float, str, str]] = field(default_factory=list)
    maneuvers: list[ManeuverLog] = field(default_factory=list)
    anatomy: Anatomy = field(default_factory=Anatomy.empty)
    outcomes: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    released: list[tuple[str, float]] = field(default_factory=list)
    tokens: dict[str, list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0, 0]))
    """By driver class: committed, forfeited, refunded."""
    forfeited: dict[str, list[int]] = field(default_factory=lambda: defaultdict(list))
    """By driver class: each settled toll's forfeited tokens."""
    probabilities: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    entered: dict[str, float] = field(default_factory=dict)
    travel: list[tuple[str, float]] = field(default_factory=list)
    crossings: list[float] = field(default_factory=list)
    series: list[tuple[float, int, float]] = field(default_factory=list)
    """(t, vehicles on the road, their mean speed)."""
    trajectories: list[tuple[float, str, str, float, float, int, float, float]] = field(
        default_factory=list
    )
    keep_trajectories: bool = True
    widths_m: dict[str, float] = field(default_factory=dict)
    """Each station type's width (the scenario's; SUMO's default car's without one)."""
    cav_lane_changes: int = 0
    """CAVs that moved from the slow lane to the fast lane, by whatever model."""
    _lane: dict[str, int] = field(default_factory=dict)
    min_headway_s: float = math.inf
    vehicles_max: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    ledger_verified: bool | None = None
    sumo_statistics: dict[str, float] = field(default_factory=dict)
    _x: dict[str, float] = field(default_factory=dict)

    # -- events --------------------------------------------------------------------------

    def collision(self, t: float, collider: str, victim: str) -> None:
        self.collisions.append((t, collider, victim))

    def outcome(self, outcome: Outcome, vehicle_id: str, t: float, detail: str = "") -> None:
        self.outcomes[outcome.value] += 1
        if outcome.value == "released_at_lane_end":
            self.released.append((vehicle_id, t))

    def maneuver(self, maneuver: Maneuver, outcome: Outcome, cause: str, detail: str) -> None:
        self.outcomes[outcome.value] += 1
        log = ManeuverLog(
            maneuver.id,
            maneuver.cav,
            outcome.value,
            cause,
            detail,
            maneuver.start_s,
            list(maneuver.participants),
            list(maneuver.records),
            dict(maneuver.sp_ids),
        )
        self.maneuvers.append(log)
        self.anatomy.ended(maneuver.cav, cause, log.lateral_at_s())

    def trip(self, spec: VehicleSpec | None, committed: int, forfeited: int, refunded: int) -> None:
        """A human driver's trip settled as it left (or as the run ended)."""
        cls = driver_class(spec) if spec is not None else "human"
        totals = self.tokens[cls]
        totals[0] += committed
        totals[1] += forfeited
        totals[2] += refunded
        self.forfeited[cls].append(forfeited)

    def probability(self, spec: VehicleSpec, p: float) -> None:
        self.probabilities[driver_class(spec)].append(p)

    def left(self, t: float, specs: list[VehicleSpec]) -> None:
        for spec in specs:
            if spec.id in self.entered:
                self.travel.append((driver_class(spec), t - self.entered.pop(spec.id)))
            self._x.pop(spec.id, None)
            self._lane.pop(spec.id, None)

    def sample(self, t: float, vehicles: Mapping[str, Tracked], road: Road) -> None:
        """One step: trajectories, crossings of the bottleneck, headways, the series."""
        bottleneck = (road.lane_drop_m or road.length_m - 50.0) - road.origin_m
        placed: list[tuple[float, float, float, float, float]] = []
        speeds = []
        for vid, tracked in vehicles.items():
            s = tracked.seen
            if s is None or tracked.virtual:
                continue
            self.entered.setdefault(vid, t)
            before = self._x.get(vid)
            if before is not None and before < bottleneck <= s.x_m:
                self.crossings.append(t)
            self._x[vid] = s.x_m
            if tracked.spec.kind == "CAV" and self._lane.get(vid, s.lane) == 0 < s.lane:
                self.cav_lane_changes += 1
            self._lane[vid] = s.lane
            speeds.append(s.speed_mps)
            width = self.widths_m.get(tracked.spec.kind, 1.8)
            placed.append((s.x_m, s.y_m, tracked.length_m, width, s.speed_mps))
            if self.keep_trajectories:
                self.trajectories.append(
                    (t, vid, tracked.spec.kind, s.x_m, s.y_m, s.lane, s.speed_mps, s.accel_mps2)
                )
        if placed:  # followers behind the vehicle ahead whose width overlaps their own
            x, y, length, width, v = np.array(placed).T
            pairs = leaders(np.zeros(len(x)), x, y, length, width)
            v_f = v[pairs.follower]
            fast = v_f >= MIN_SPEED_FOR_HEADWAY_MPS
            if fast.any():
                least = float(np.min(pairs.gap_m[fast] / v_f[fast]))
                self.min_headway_s = min(self.min_headway_s, least)
        self.vehicles_max = max(self.vehicles_max, len(speeds))
        self.series.append((t, len(speeds), float(np.mean(speeds)) if speeds else 0.0))

    def read_statistics(self, path: Path) -> None:
        """SUMO's own counts (``--statistic-output``): collisions, emergency stops and
        braking, teleports, vehicles inserted and still waiting to enter."""
        if not path.exists():
            return
        root = ElementTree.parse(path).getroot()
        wanted = {
            "safety": ("collisions", "emergencyStops", "emergencyBraking"),
            "teleports": ("total",),
            "vehicles": ("loaded", "inserted", "running", "waiting"),
        }
        for tag, keys in wanted.items():
            element = root.find(tag)
            for key in keys if element is not None else ():
                value = element.get(key) if element is not None else None
                if value is not None:
                    self.sumo_statistics[f"{tag}.{key}"] = float(value)

    # -- summary -------------------------------------------------------------------------

    def summary(self, duration_s: float) -> dict[str, Any]:
        times = [tt for _, tt in self.travel]
        speeds = [v for _, n, v in self.series if n]
        stats = self.sumo_statistics
        return {
            "sim_s": round(self.sim_s, 3),
            "wall_s": round(self.wall_s, 3),
            "sim_s_per_wall_s": round(self.sim_s / self.wall_s, 3) if self.wall_s else None,
            "vehicles_max": self.vehicles_max,
            "throughput_veh_per_h": round(len(self.crossings) * 3600.0 / duration_s, 1),
            "travel_time_mean_s": _round(np.mean(times)) if times else None,
            "travel_time_p95_s": _round(np.percentile(times, 95)) if times else None,
            "vehicles_finished": len(times),
            "speed_mean_mps": _round(np.mean(speeds)) if speeds else None,
            "lane_changes_completed": self.outcomes.get("completed", 0),
            "cav_lane_changes": self.cav_lane_changes,
            "lane_changes_failed": self.outcomes.get("failed", 0)
            + self.outcomes.get("released_at_lane_end", 0),
            "maneuvers": dict(self.outcomes),
            "collisions": int(stats.get("safety.collisions", len(self.collisions))),
            "collisions_seen": [list(c) for c in self.collisions],
            "emergency_braking": int(stats.get("safety.emergencyBraking", 0)),
            "emergency_stops": int(stats.get("safety.emergencyStops", 0)),
            "teleports": int(stats.get("teleports.total", 0)),
            "vehicles_waiting_to_enter": int(stats.get("vehicles.waiting", 0)),
            "min_time_headway_s": _round(self.min_headway_s)
            if math.isfinite(self.min_headway_s)
            else None,
            "tokens": {
                cls: {"committed": c, "forfeited": f, "refunded": r}
                for cls, (c, f, r) in sorted(self.tokens.items())
            },
            "compliance_probability_mean": {
                cls: _round(np.mean(ps)) for cls, ps in sorted(self.probabilities.items())
            },
            "reports": self.reports,
            "reports_refused": self.reports_refused,
            "ticks_waited": self.ticks_waited,
            "shared_participants": self.shared_participants,
            "ledger_verified": self.ledger_verified,
            **self.anatomy.summary(),
        }


def _round(value: Any, digits: int = 3) -> float:
    return round(float(value), digits)
