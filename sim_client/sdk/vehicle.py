"""A vehicle's client: its own credential, no operator token.

>>> with VehicleClient("http://127.0.0.1:8000", "hdv-4", credential) as hdv:   # doctest: +SKIP
...     hdv.report_state(time_s=0.0, x_m=20.0, y_m=4.0, heading_rad=0.0, speed_mps=26.0)
...     advice = hdv.advice("merge-1")          # wire.schemas.AdviceRead
...     advice.advised_trajectory, advice.individual_cost
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import httpx

from sim_client.sdk import calls
from sim_client.sdk.core import DEFAULT_TIMEOUT_S, AsyncSession, SyncSession
from sim_client.sdk.retry import RetryPolicy
from wire.clock import ClockMode
from wire.learning import DriverEvidencePage, DriverModelRead
from wire.schemas import (
    AdviceRead,
    ManeuverCreate,
    ManeuverRead,
    Position,
    ReportAck,
    ReportCreate,
    TickRead,
    WalletRead,
)


def state_report(
    time_s: float,
    x_m: float,
    y_m: float,
    heading_rad: float,
    speed_mps: float,
    acceleration_mps2: float = 0.0,
) -> ReportCreate:
    """A state report (CAM-like): generation time, position, heading, speed, acceleration
    (the SP carries a report to t_k at its speed and acceleration)."""
    return ReportCreate(
        generation_time_s=time_s,
        position=Position(x_m=x_m, y_m=y_m),
        heading_rad=heading_rad,
        speed_mps=speed_mps,
        acceleration_mps2=acceleration_mps2,
    )


def lane_change(
    maneuver_id: str,
    obstacle_id: str,
    period_id: str | None = None,
    continue_from_period: str | None = None,
    clock: ClockMode | None = None,
    driver_trips: bool = False,
) -> ManeuverCreate:
    return ManeuverCreate(
        maneuver_id=maneuver_id,
        obstacle_id=obstacle_id,
        period_id=period_id,
        continue_from_period=continue_from_period,
        clock=None if clock is None else ClockMode(clock).value,
        driver_trips=driver_trips,
    )


class VehicleClient:
    """One vehicle (``station_id``) acting with its own ``credential``.

    Pass ``http=`` to share one ``httpx.Client`` (one connection pool) among many vehicles,
    or ``transport=httpx.ASGITransport(app)`` / ``MockTransport`` to run in-process.
    Reports and ticks are retried with backoff (the service makes them idempotent)."""

    def __init__(
        self,
        base_url: str,
        station_id: str,
        credential: str,
        *,
        http: httpx.Client | None = None,
        transport: httpx.BaseTransport | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
    ) -> None:
        self.base_url, self.station_id, self.credential = base_url, station_id, credential
        self.session = SyncSession(
            base_url, credential, http=http, transport=transport, timeout_s=timeout_s, retry=retry
        )

    def report(self, reports: ReportCreate | Sequence[ReportCreate]) -> ReportAck:
        """One report or a batch; reports not newer than the stored one are ``ignored``."""
        return self.session.run(calls.report(self.station_id, reports))

    def report_state(self, **state: Any) -> ReportAck:
        """``report(state_report(**state))``."""
        return self.report(state_report(**state))

    def advice(self, maneuver_id: str) -> AdviceRead:
        return self.session.run(calls.advice(self.station_id, maneuver_id))

    def wallet(self) -> WalletRead:
        return self.session.run(calls.own_wallet(self.station_id))

    def model(self) -> DriverModelRead:
        """What the SP has learned of this driver's response to the costs."""
        return self.session.run(calls.own_model(self.station_id))

    def model_evidence(self, after: int | None = None, limit: int = 100) -> DriverEvidencePage:
        return self.session.run(calls.own_evidence(self.station_id, after, limit))

    def request_lane_change(
        self,
        maneuver_id: str,
        obstacle_id: str,
        period_id: str | None = None,
        continue_from_period: str | None = None,
        clock: ClockMode | None = None,
        driver_trips: bool = False,
    ) -> ManeuverRead:
        """A CAV asks for a cooperative lane change (Step 1); not retried (not idempotent).
        ``clock = wall``: the SP ticks it by itself and pushes the advice;
        ``driver_trips``: each human driver assessed in its own trip, not in ``period_id``."""
        body = lane_change(
            maneuver_id, obstacle_id, period_id, continue_from_period, clock, driver_trips
        )
        return self.session.run(calls.request_lane_change(body))

    def tick(self, maneuver_id: str, time_s: float) -> TickRead:
        """The maneuver's CAV runs Steps 3-5 at t_k = ``time_s``."""
        return self.session.run(calls.tick(maneuver_id, time_s))

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> VehicleClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


class AsyncVehicleClient:
    """``VehicleClient`` over ``httpx.AsyncClient``: the same calls, awaited."""

    def __init__(
        self,
        base_url: str,
        station_id: str,
        credential: str,
        *,
        http: httpx.AsyncClient | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
    ) -> None:
        self.base_url, self.station_id, self.credential = base_url, station_id, credential
        self.session = AsyncSession(
            base_url, credential, http=http, transport=transport, timeout_s=timeout_s, retry=retry
        )

    async def report(self, reports: ReportCreate | Sequence[ReportCreate]) -> ReportAck:
        return await self.session.run(calls.report(self.station_id, reports))

    async def report_state(self, **state: Any) -> ReportAck:
        return await self.report(state_report(**state))

    async def advice(self, maneuver_id: str) -> AdviceRead:
        return await self.session.run(calls.advice(self.station_id, maneuver_id))

    async def wallet(self) -> WalletRead:
        return await self.session.run(calls.own_wallet(self.station_id))

    async def model(self) -> DriverModelRead:
        return await self.session.run(calls.own_model(self.station_id))

    async def request_lane_change(
        self,
        maneuver_id: str,
        obstacle_id: str,
        period_id: str | None = None,
        continue_from_period: str | None = None,
        clock: ClockMode | None = None,
        driver_trips: bool = False,
    ) -> ManeuverRead:
        body = lane_change(
            maneuver_id, obstacle_id, period_id, continue_from_period, clock, driver_trips
        )
        return await self.session.run(calls.request_lane_change(body))

    async def tick(self, maneuver_id: str, time_s: float) -> TickRead:
        return await self.session.run(calls.tick(maneuver_id, time_s))

    async def aclose(self) -> None:
        await self.session.close()

    async def __aenter__(self) -> AsyncVehicleClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()
