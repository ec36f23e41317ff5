"""Request dependencies: the Social Planner, settings, metrics, the report writer, who is
calling (a vehicle, the operator or an auditor) and the page parameters.

They are coroutines: each synchronous one would cost a worker-thread round trip per
request, and a report passes through several.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Header, Path, Query, Request
from fastapi.concurrency import run_in_threadpool

from app.batching import Batcher
from app.errors import Forbidden, Unauthorized
from app.limits import Holds
from app.metrics import Metrics
from app.push import Hub
from app.reports import ReportWriter
from app.security import same_secret
from app.settings import Settings
from app.sp import SocialPlanner
from app.supervisor import Loops
from app.timing import Timing
from registry import ID_REGEX, VehicleRecord
from wire.service import ErrorRead


def _state(name: str) -> Any:
    """The dependency on one of the service's parts (``app.state.<name>``)."""

    async def part(request: Request) -> Any:
        return getattr(request.app.state, name)

    return Depends(part)


PlannerDep = Annotated[SocialPlanner, _state("planner")]
HubDep = Annotated[Hub, _state("hub")]
WaitsDep = Annotated[Holds, _state("waits")]
TimingDep = Annotated[Timing, _state("timing")]
SettingsDep = Annotated[Settings, _state("settings")]
MetricsDep = Annotated[Metrics, _state("metrics")]
WriterDep = Annotated[ReportWriter, _state("report_writer")]


def bearer(authorization: str | None) -> str:
    """The credential of an ``Authorization: Bearer <credential>`` header: printable
    ASCII, never empty (only ASCII spaces around it are dropped)."""
    if not authorization or not authorization.startswith("Bearer "):
        raise Unauthorized("a bearer credential is required")
    return credential_of(authorization.removeprefix("Bearer "))


def credential_of(text: str) -> str:
    token = text.strip(" \t")
    if not token or not token.isascii() or not token.isprintable() or " " in token:
        raise Unauthorized("the bearer credential is empty or malformed")
    return token


def staff_role(token: str, settings: Settings) -> str | None:
    for role, secret in (
        ("operator", settings.operator_token),
        ("auditor", settings.auditor_token),
    ):
        expected = secret.get_secret_value()
        if expected and same_secret(token, expected):
            return role
    return None


class Lookups:
    """Credential lookups that miss the cache, gathered for ``LOOKUP_WAIT_S`` and made in
    one database read in one worker thread (``app.batching``): a process's streams
    re-check their credentials every few seconds, and a thread trip and a read each would
    cost more than the reports."""

    def __init__(self, sp: SocialPlanner) -> None:
        self.sp = sp
        self.batches: Batcher[str, VehicleRecord | None] = Batcher(
            self._read, LOOKUP_WAIT_S, MAX_LOOKUPS, Loops("credential lookups")
        )

    async def _read(self, tokens: list[str]) -> list[VehicleRecord | None]:
        distinct = list(dict.fromkeys(tokens))
        found = await run_in_threadpool(self.sp.credentials.authenticate_many, distinct)
        by_token = dict(zip(distinct, found, strict=True))
        return [by_token[token] for token in tokens]


LOOKUP_WAIT_S = 0.002
MAX_LOOKUPS = 2_000
"""Credentials in one lookup, at most."""
_LOOKUPS: weakref.WeakKeyDictionary[SocialPlanner, Lookups] = weakref.WeakKeyDictionary()


async def authenticate(sp: SocialPlanner, token: str) -> VehicleRecord | None:
    """The credential's vehicle: from the cache on the event loop, else from the database,
    looked up together with the other misses of the same moment."""
    hit, vehicle = sp.credentials.cached(token)
    if hit:
        return vehicle
    lookups = _LOOKUPS.get(sp)
    if lookups is None:
        lookups = _LOOKUPS[sp] = Lookups(sp)
    return (await lookups.batches.submit([token]))[0]


async def current_vehicle(
    sp: PlannerDep, settings: SettingsDep, authorization: Annotated[str | None, Header()] = None
) -> VehicleRecord:
    token = bearer(authorization)
    vehicle = await authenticate(sp, token)
    if vehicle is None:
        if staff_role(token, settings) is not None:
            raise Forbidden("this endpoint is for vehicles")
        raise Unauthorized("unknown or expired vehicle credential")
    return vehicle


async def _caller_role(sp: SocialPlanner, settings: Settings, authorization: str | None) -> str:
    token = bearer(authorization)
    role = staff_role(token, settings)
    if role is None:
        if await authenticate(sp, token) is not None:
            return "vehicle"
        raise Unauthorized("unknown credential")
    return role


def _require(role: str, allowed: tuple[str, ...]) -> None:
    if role not in allowed:
        raise Forbidden(f"this endpoint needs scope {' or '.join(allowed)}")


async def operator(
    sp: PlannerDep, settings: SettingsDep, authorization: Annotated[str | None, Header()] = None
) -> str:
    role = await _caller_role(sp, settings, authorization)
    _require(role, ("operator",))
    return role


async def auditor(
    sp: PlannerDep, settings: SettingsDep, authorization: Annotated[str | None, Header()] = None
) -> str:
    role = await _caller_role(sp, settings, authorization)
    _require(role, ("operator", "auditor"))
    return role


CurrentVehicle = Annotated[VehicleRecord, Depends(current_vehicle)]
Operator = Annotated[str, Depends(operator)]
Auditor = Annotated[str, Depends(auditor)]


def own(vehicle: VehicleRecord, station_id: str) -> None:
    """The station id comes from the credential: a vehicle acts for itself only."""
    if vehicle.vehicle_id != station_id:
        raise Forbidden(f"this credential belongs to {vehicle.vehicle_id!r}, not {station_id!r}")


StationId = Annotated[str, Path(pattern=ID_REGEX, description="the vehicle's station id")]
ManeuverId = Annotated[str, Path(pattern=ID_REGEX)]
PeriodId = Annotated[str, Path(pattern=ID_REGEX)]
RegionId = Annotated[str, Path(pattern=ID_REGEX)]


@dataclass(frozen=True)
class PageParams:
    after: int
    """Continue after this sequence number (or tick)."""
    limit: int
    """At most this many items (clamped to the service's page size)."""


MAX_AFTER = 2**62


async def page_params(
    settings: SettingsDep,
    after: Annotated[int, Query(ge=0, le=MAX_AFTER, description="continue after this")] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> PageParams:
    return PageParams(after, min(limit, settings.max_page_size))


async def tick_page_params(
    settings: SettingsDep,
    after_k: Annotated[int, Query(ge=-1, le=10**9, description="continue after this tick")] = -1,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> PageParams:
    return PageParams(after_k, min(limit, settings.max_page_size))


PageDep = Annotated[PageParams, Depends(page_params)]
TickPageDep = Annotated[PageParams, Depends(tick_page_params)]

ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorRead, "description": description}
    for status, description in (
        (401, "no credential, a wrong one or an expired one"),
        (403, "not this caller's to read or change"),
        (404, "unknown vehicle, wallet, period or maneuver"),
        (409, "conflicts with the current state or an earlier request"),
        (413, "request body too large"),
        (422, "invalid input (a body that is not JSON included)"),
        (503, "database unavailable or the service overloaded (see Retry-After)"),
    )
}
"""The error answers every route documents."""
