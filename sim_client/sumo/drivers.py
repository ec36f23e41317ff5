"""Human drivers who come back: a population of people behind the human vehicles.

Without it every human vehicle SUMO inserts is a driver of its own, met once: the SP never
sees a driver twice, and there is nothing to learn of one (docs/learning.md). With
``[demand] drivers = N`` the human vehicles are driven by N people: each vehicle that
enters takes the driver who has been off the road longest (a new one, drawn the same
way, when every one is on the road), under that driver's id, q_i and response to the
costs, so that run after run on one service the SP meets the same drivers again. The
drivers are drawn once from the demand's q distribution and stubborn share, by
``drivers_seed``, whatever the run's seed.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from sim_client.sumo.network import VehicleSpec, draw_q
from sim_client.sumo.scenario import Demand

DRIVER_PREFIX = "driver-"
"""A returning driver's id on the SP: ``driver-<n>``, the same in every run."""


@dataclass(frozen=True)
class Driver:
    """One person: its id, q_i and response weights (None: the scenario's; a stubborn
    driver's are ``stubborn_weights``)."""

    id: str
    proclivity: float
    response_weights: tuple[float, float] | None

    def drives(self, spec: VehicleSpec) -> VehicleSpec:
        """The vehicle as this driver drives it."""
        return replace(spec, proclivity=self.proclivity, response_weights=self.response_weights)


class Population:
    """The drivers, and who is on the road."""

    def __init__(self, demand: Demand) -> None:
        if demand.drivers is None:
            raise ValueError("the demand names no population of drivers")
        self.demand = demand
        self.rng = np.random.default_rng(demand.drivers_seed)
        self.drivers: list[Driver] = []
        self.free: deque[Driver] = deque()
        self.driving: dict[str, Driver] = {}
        """The driver of each human vehicle on the road, by SUMO id."""
        for _ in range(demand.drivers):
            self.free.append(self._draw())

    @property
    def grown(self) -> int:
        """Drivers drawn beyond the population because all were on the road at once."""
        assert self.demand.drivers is not None
        return len(self.drivers) - self.demand.drivers

    def _draw(self) -> Driver:
        d = self.demand
        q = draw_q(self.rng, d.q)
        weights = d.stubborn_weights if self.rng.random() < d.stubborn_share else None
        driver = Driver(f"{DRIVER_PREFIX}{len(self.drivers)}", q, weights)
        self.drivers.append(driver)
        return driver

    def grow_to(self, count: int) -> None:
        """At least ``count`` drivers drawn (those drawn here are not yet free)."""
        while len(self.drivers) < count:
            self._draw()

    def take(self, vehicle_id: str) -> Driver:
        """The driver of the human vehicle ``vehicle_id`` that just entered."""
        driver = self.free.popleft() if self.free else self._draw()
        self.driving[vehicle_id] = driver
        return driver

    def leave(self, vehicle_id: str) -> None:
        """The vehicle left the road: its driver is free again (last in the queue)."""
        driver = self.driving.pop(vehicle_id, None)
        if driver is not None:
            self.free.append(driver)
