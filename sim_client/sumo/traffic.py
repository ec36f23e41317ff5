"""SUMO's side of the bridge: the vehicles' states read each step, speeds and lane changes
set, SUMO's own models handed back; libsumo and TraCI behind the same calls."""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from sim_client.sumo.network import FAST_LANE, frame_lane, may_merge

SPEED_MODE_ALL_CHECKS = 31
"""SUMO's default: safe speed, acceleration and deceleration bounds, right of way."""
SPEED_MODE_NO_CHECKS = 0
"""The speed set is the speed driven (the bundled simulator's vehicles)."""
LANE_CHANGE_MODE_DEFAULT = 1621
"""LC2013 on its own: strategic, cooperative, speed-gain and keep-right changes."""
LANE_CHANGE_MODE_TRACI_ONLY = 256
"""No change of its own; a requested change waits until it collides with no one."""


@dataclass(frozen=True)
class Observed:
    """One vehicle as SUMO has it after a step, in the SP's frame: x along the road from
    ``origin_m``, y = lane x width + the lateral offset in the lane (0 slow, 1 fast)."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float
    lane: int
    """The SP's lane (0 slow, 1 fast)."""
    changing: bool
    """Between lanes (SUMO's continuous lane change)."""
    may_merge: bool = True
    """The fast lane lies beside it (not on an on-ramp's ramp)."""


class Traffic:
    """The calls the bridge makes on SUMO (``module`` is ``libsumo`` or ``traci``)."""

    def __init__(
        self, module: ModuleType, lane_width_m: float, origin_m: float, onramp: bool = False
    ) -> None:
        self.sumo: Any = module
        self.lane_width_m, self.origin_m = lane_width_m, origin_m
        self.onramp = onramp
        """An on-ramp network (``network.frame_lane``)."""
        self._junction: dict[str, tuple[str, int]] = {}
        """The lane each junction lane leads to (on-ramp networks)."""

    def start(self, command: list[str]) -> None:
        self.sumo.start(command)

    def close(self) -> None:
        try:
            self.sumo.close()
        except Exception:  # noqa: BLE001 - SUMO already gone: nothing to close
            pass

    def step(self) -> float:
        """One step; returns the time of the states SUMO now has (its clock minus a step:
        a vehicle inserted in a step stands where it departed, at its departure time)."""
        self.sumo.simulationStep()
        return float(self.sumo.simulation.getTime()) - float(self.sumo.simulation.getDeltaT())

    def departed(self) -> list[str]:
        return list(self.sumo.simulation.getDepartedIDList())

    def arrived(self) -> list[str]:
        return list(self.sumo.simulation.getArrivedIDList())

    def teleported(self) -> list[str]:
        return list(self.sumo.simulation.getStartingTeleportIDList())

    def collisions(self) -> list[tuple[str, str]]:
        return [(c.collider, c.victim) for c in self.sumo.simulation.getCollisions()]

    def vehicles(self) -> list[str]:
        return list(self.sumo.vehicle.getIDList())

    def observe(self, vehicle_id: str) -> Observed:
        v = self.sumo.vehicle
        x, _ = v.getPosition(vehicle_id)
        road, index = v.getRoadID(vehicle_id), v.getLaneIndex(vehicle_id)
        if self.onramp and road.startswith(":"):
            road, index = self._leads_to(v.getLaneID(vehicle_id))
        lane = frame_lane(road, index, self.onramp)
        lateral = float(v.getLateralLanePosition(vehicle_id))
        heading = math.radians(90.0 - float(v.getAngle(vehicle_id)))
        return Observed(
            float(x) - self.origin_m,
            lane * self.lane_width_m + lateral,
            (heading + math.pi) % (2 * math.pi) - math.pi,
            float(v.getSpeed(vehicle_id)),
            float(v.getAcceleration(vehicle_id)),
            lane,
            abs(lateral) > 1e-6,
            may_merge(road, self.onramp),
        )

    def _leads_to(self, lane_id: str) -> tuple[str, int]:
        """The edge and lane index a junction lane leads to."""
        found = self._junction.get(lane_id)
        if found is None:
            to = str(self.sumo.lane.getLinks(lane_id)[0][0])
            found = self._junction[lane_id] = (to.rsplit("_", 1)[0], int(to.rsplit("_", 1)[1]))
        return found

    def leader(self, vehicle_id: str, within_m: float) -> tuple[str, float] | None:
        found = self.sumo.vehicle.getLeader(vehicle_id, within_m)
        if not found or not found[0]:
            return None
        return str(found[0]), float(found[1])

    def set_speed(self, vehicle_id: str, speed_mps: float) -> None:
        self.sumo.vehicle.setSpeed(vehicle_id, max(speed_mps, 0.0))

    def release_speed(self, vehicle_id: str) -> None:
        """Back to SUMO's car-following model."""
        self.sumo.vehicle.setSpeed(vehicle_id, -1.0)
        self.sumo.vehicle.setSpeedMode(vehicle_id, SPEED_MODE_ALL_CHECKS)

    def speed_mode(self, vehicle_id: str, mode: int) -> None:
        self.sumo.vehicle.setSpeedMode(vehicle_id, mode)

    def lane_change_mode(self, vehicle_id: str, mode: int) -> None:
        self.sumo.vehicle.setLaneChangeMode(vehicle_id, mode)

    def change_to_fast_lane(self, vehicle_id: str, hold_s: float) -> None:
        self.sumo.vehicle.changeLane(vehicle_id, FAST_LANE, hold_s)
