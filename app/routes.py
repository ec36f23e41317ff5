"""HTTP routes: each translates a request into a SocialPlanner or ledger call and back."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from typing import Annotated, Any

from fastapi import (
    APIRouter,
    Depends,
    Header,
    Path,
    Query,
    Request,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from app.errors import Forbidden, Unauthorized, status_of
from app.metrics import Metrics
from app.reports import ReportWriter
from app.schemas import (
    ID_PATTERN,
    AdviceRead,
    ConfigUpdate,
    CredentialRead,
    ErrorRead,
    ManeuverCreate,
    ManeuverRead,
    PeriodCreate,
    ReportAck,
    ReportBatch,
    ReportCreate,
    TickCreate,
    TickRead,
    TopUpCreate,
    VehicleCreate,
    VehicleRead,
    VehicleUpdate,
    WsAdvice,
    WsTick,
)
from app.security import same_secret
from app.service import IssuedCredential, SocialPlanner
from app.settings import Settings
from registry import ManeuverRecord, StateReport, StoredTick, VehicleRecord


async def planner_of(request: Request) -> SocialPlanner:
    sp: SocialPlanner = request.app.state.planner
    return sp


async def metrics_of(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


async def settings_of(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


PlannerDep = Annotated[SocialPlanner, Depends(planner_of)]
SettingsDep = Annotated[Settings, Depends(settings_of)]
MetricsDep = Annotated[Metrics, Depends(metrics_of)]


async def writer_of(request: Request) -> ReportWriter:
    writer: ReportWriter = request.app.state.report_writer
    return writer


WriterDep = Annotated[ReportWriter, Depends(writer_of)]


def _bearer(authorization: str | None) -> str:
    if not authorization or not authorization.startswith("Bearer "):
        raise Unauthorized("a bearer credential is required")
    return authorization.removeprefix("Bearer ").strip()


def _role(token: str, settings: Settings) -> str | None:
    if same_secret(token, settings.operator_token.get_secret_value()):
        return "operator"
    if same_secret(token, settings.auditor_token.get_secret_value()):
        return "auditor"
    return None


async def _authenticate(sp: SocialPlanner, token: str) -> VehicleRecord | None:
    """The credential's vehicle: from the cache on the event loop, else from the database
    in a worker thread."""
    hit, vehicle = sp.cached_authentication(token)
    if hit:
        return vehicle
    return await run_in_threadpool(sp.authenticate, token)


# The dependencies are coroutines: each synchronous one would cost a worker-thread round
# trip per request, and a report passes through several.
async def current_vehicle(
    sp: PlannerDep, settings: SettingsDep, authorization: Annotated[str | None, Header()] = None
) -> VehicleRecord:
    token = _bearer(authorization)
    vehicle = await _authenticate(sp, token)
    if vehicle is None:
        if _role(token, settings) is not None:
            raise Forbidden("this endpoint is for vehicles")
        raise Unauthorized("unknown or expired vehicle credential")
    return vehicle


def _require(role: str, allowed: tuple[str, ...]) -> None:
    if role not in allowed:
        raise Forbidden(f"this endpoint needs scope {' or '.join(allowed)}")


async def _staff_role(sp: SocialPlanner, settings: Settings, authorization: str | None) -> str:
    token = _bearer(authorization)
    role = _role(token, settings)
    if role is None:
        if await _authenticate(sp, token) is not None:
            return "vehicle"
        raise Unauthorized("unknown credential")
    return role


async def operator(
    sp: PlannerDep, settings: SettingsDep, authorization: Annotated[str | None, Header()] = None
) -> str:
    role = await _staff_role(sp, settings, authorization)
    _require(role, ("operator",))
    return role


async def auditor(
    sp: PlannerDep, settings: SettingsDep, authorization: Annotated[str | None, Header()] = None
) -> str:
    role = await _staff_role(sp, settings, authorization)
    _require(role, ("operator", "auditor"))
    return role


CurrentVehicle = Annotated[VehicleRecord, Depends(current_vehicle)]
Operator = Annotated[str, Depends(operator)]
Auditor = Annotated[str, Depends(auditor)]

log = logging.getLogger("app")
StationId = Annotated[str, Path(pattern=ID_PATTERN, description="the vehicle's station id")]
ManeuverId = Annotated[str, Path(pattern=ID_PATTERN)]
PeriodId = Annotated[str, Path(pattern=ID_PATTERN)]
ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorRead, "description": description}
    for status, description in (
        (401, "no credential, a wrong one or an expired one"),
        (403, "not this caller's to read or change"),
        (404, "unknown vehicle, wallet, period or maneuver"),
        (409, "conflicts with the current state or an earlier request"),
        (413, "request body too large"),
        (422, "invalid input"),
        (503, "database unavailable"),
    )
}
router = APIRouter(prefix="/v1", responses=ERRORS)


def _credential(issued: IssuedCredential) -> CredentialRead:
    v = issued.vehicle
    return CredentialRead(
        station_id=v.vehicle_id,
        station_type=v.station_type,
        credential=issued.token,
        expires_at_us=v.credential_expires_at_us,
    )


def _maneuver(m: ManeuverRecord) -> ManeuverRead:
    return ManeuverRead(
        maneuver_id=m.maneuver_id,
        cav_id=m.cav_id,
        obstacle_id=m.obstacle_id,
        period_id=m.period_id,
        participants=m.participants,
        phase=m.phase,
        next_k=m.next_k,
    )


def _tick(t: StoredTick) -> TickRead:
    return TickRead(
        maneuver_id=t.maneuver_id,
        k=t.k,
        time_s=t.time_s,
        phase=t.phase,
        lateral_go=t.lateral_go,
        record=t.record,
    )


# -- operators ------------------------------------------------------------------------------


@router.post("/vehicles", status_code=201, response_model=CredentialRead, tags=["operator"])
def register_vehicle(
    body: VehicleCreate, sp: PlannerDep, settings: SettingsDep, _: Operator
) -> CredentialRead:
    """Register a vehicle and issue its credential (shown once, stored hashed)."""
    issued = sp.register_vehicle(
        body.station_id,
        body.station_type,
        body.desired_speed_mps,
        body.proclivity,
        settings.credential_lifetime_s,
    )
    return _credential(issued)


@router.post(
    "/vehicles/{station_id}/credentials",
    status_code=201,
    response_model=CredentialRead,
    tags=["operator"],
)
def rotate_credential(
    station_id: StationId, sp: PlannerDep, settings: SettingsDep, _: Operator
) -> CredentialRead:
    return _credential(sp.rotate_credential(station_id, settings.credential_lifetime_s))


@router.put("/vehicles/{station_id}", response_model=VehicleRead, tags=["operator"])
def update_vehicle(
    station_id: StationId, body: VehicleUpdate, sp: PlannerDep, _: Operator
) -> VehicleRead:
    """Change a vehicle's desired speed and the SP's prior q_i of its driver."""
    v = sp.registry.vehicles.update(station_id, body.desired_speed_mps, body.proclivity)
    return VehicleRead(
        station_id=v.vehicle_id,
        station_type=v.station_type,
        desired_speed_mps=v.desired_speed_mps,
        proclivity=v.proclivity,
    )


@router.post("/wallets/{station_id}/top-ups", status_code=201, tags=["operator"])
def top_up(
    station_id: StationId, body: TopUpCreate, sp: PlannerDep, metrics: MetricsDep, _: Operator
) -> dict[str, Any]:
    metrics.ledger_operations.labels("top_up").inc()
    return asdict(sp.ledger.top_up(station_id, body.amount_tokens, body.transfer_id))


@router.post("/periods", status_code=201, tags=["operator"])
def open_period(
    body: PeriodCreate, sp: PlannerDep, metrics: MetricsDep, _: Operator
) -> dict[str, Any]:
    """Open a driving period: every human driver listed commits its toll."""
    metrics.ledger_operations.labels("open_period").inc()
    return asdict(sp.open_period(body.period_id, body.tolls_tokens))


@router.put("/config", tags=["operator"])
def set_config(body: ConfigUpdate, sp: PlannerDep, _: Operator) -> dict[str, Any]:
    """Controller, planner and charge-rule parameters for maneuvers and periods to come."""
    values = body.model_dump(exclude_none=True)
    return {"version": sp.set_config(values), "values": values}


@router.get("/config", tags=["auditor"])
def get_config(sp: PlannerDep, _: Auditor) -> dict[str, Any]:
    version, values = sp.registry.config.get()
    return {"version": version, "values": values}


@router.post("/periods/{period_id}/close", tags=["operator"])
def close_period(
    period_id: PeriodId, sp: PlannerDep, metrics: MetricsDep, _: Operator
) -> dict[str, Any]:
    """Settle the period: charges to the pool, the rest of every toll back to its wallet."""
    metrics.ledger_operations.labels("close_period").inc()
    return asdict(sp.ledger.close_period(period_id))


# -- vehicles -------------------------------------------------------------------------------


def own(vehicle: VehicleRecord, station_id: str) -> None:
    """The station id comes from the credential: a vehicle acts for itself only."""
    if vehicle.vehicle_id != station_id:
        raise Forbidden(f"this credential belongs to {vehicle.vehicle_id!r}, not {station_id!r}")


def _state(vehicle: VehicleRecord, report: ReportCreate) -> StateReport:
    return StateReport(
        vehicle.vehicle_id,
        report.generation_time_s,
        report.position.x_m,
        report.position.y_m,
        report.heading_rad,
        report.speed_mps,
        report.acceleration_mps2,
    )


async def store_reports(
    writer: ReportWriter,
    settings: Settings,
    metrics: Metrics,
    vehicle: VehicleRecord,
    body: ReportCreate | ReportBatch,
) -> ReportAck:
    reports = body.reports if isinstance(body, ReportBatch) else [body]
    if len(reports) > settings.max_batch_reports:
        raise ValueError(f"at most {settings.max_batch_reports} reports per batch")
    stored = await writer.submit([_state(vehicle, r) for r in reports])
    ack = ReportAck(stored=sum(stored), ignored=len(stored) - sum(stored))
    metrics.reports.labels("stored").inc(ack.stored)
    metrics.reports.labels("ignored").inc(ack.ignored)
    return ack


@router.post("/vehicles/{station_id}/reports", response_model=ReportAck, tags=["vehicle"])
async def report_state(
    station_id: StationId,
    body: ReportCreate | ReportBatch,
    writer: WriterDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    vehicle: CurrentVehicle,
) -> ReportAck:
    """One state report or a batch. A report not newer than the stored one (late or
    duplicated) is ignored and counted as such, never an error."""
    own(vehicle, station_id)
    return await store_reports(writer, settings, metrics, vehicle, body)


@router.get(
    "/vehicles/{station_id}/advice/{maneuver_id}", response_model=AdviceRead, tags=["vehicle"]
)
def advice(
    station_id: StationId, maneuver_id: ManeuverId, sp: PlannerDep, vehicle: CurrentVehicle
) -> AdviceRead:
    """The caller's reference, the costs in force, its compliance, and C's lateral_go."""
    own(vehicle, station_id)
    return AdviceRead(**sp.advice(vehicle.vehicle_id, maneuver_id))


@router.get("/vehicles/{station_id}/wallet", tags=["vehicle"])
def own_wallet(station_id: StationId, sp: PlannerDep, vehicle: CurrentVehicle) -> dict[str, Any]:
    own(vehicle, station_id)
    wallet = sp.ledger.get_wallet(station_id)
    return asdict(wallet) | {"available_tokens": wallet.available_tokens}


@router.post("/maneuvers", status_code=201, response_model=ManeuverRead, tags=["vehicle"])
def request_lane_change(
    body: ManeuverCreate, sp: PlannerDep, vehicle: CurrentVehicle
) -> ManeuverRead:
    """A CAV asks for a cooperative lane change (Step 1)."""
    return _maneuver(
        sp.request_lane_change(
            vehicle.vehicle_id,
            body.maneuver_id,
            body.obstacle_id,
            body.period_id,
            body.continue_from_period,
        )
    )


@router.post("/maneuvers/{maneuver_id}/ticks", response_model=TickRead, tags=["vehicle"])
def tick(
    maneuver_id: ManeuverId,
    body: TickCreate,
    sp: PlannerDep,
    metrics: MetricsDep,
    vehicle: CurrentVehicle,
) -> TickRead:
    """The maneuver's CAV runs Steps 3-5 at t_k once every participant has reported."""
    return _tick(run_tick(sp, metrics, vehicle, maneuver_id, body.time_s))


def run_tick(
    sp: SocialPlanner, metrics: Metrics, vehicle: VehicleRecord, maneuver_id: str, time_s: float
) -> StoredTick:
    record = sp.tick(vehicle.vehicle_id, maneuver_id, time_s)
    metrics.ticks.labels(record.phase).inc()
    for kind, times_ms in record.record.get("solve_ms", {}).items():
        for ms in times_ms:
            metrics.solves.labels(kind).observe(ms / 1000)
    return record


# -- auditors -------------------------------------------------------------------------------


@router.get("/vehicles/{station_id}", response_model=VehicleRead, tags=["auditor"])
def get_vehicle(station_id: StationId, sp: PlannerDep, _: Auditor) -> VehicleRead:
    v = sp.registry.vehicles.get(station_id)
    return VehicleRead(
        station_id=v.vehicle_id,
        station_type=v.station_type,
        desired_speed_mps=v.desired_speed_mps,
        proclivity=v.proclivity,
    )


@router.get("/wallets/{station_id}", tags=["auditor"])
def get_wallet(station_id: StationId, sp: PlannerDep, _: Auditor) -> dict[str, Any]:
    wallet = sp.ledger.get_wallet(station_id)
    return asdict(wallet) | {"available_tokens": wallet.available_tokens}


AfterQuery = Annotated[int, Query(ge=0, le=2**62, description="continue after this sequence")]
AfterKQuery = Annotated[int, Query(ge=-1, le=10**9, description="continue after this tick")]
LimitQuery = Annotated[int, Query(ge=1, le=1000)]


def _page(page: Any) -> dict[str, Any]:
    return {"items": [asdict(item) for item in page.items], "next_after": page.next_after}


@router.get("/wallets/{station_id}/entries", tags=["auditor"])
def wallet_entries(
    station_id: StationId,
    sp: PlannerDep,
    settings: SettingsDep,
    _: Auditor,
    after: AfterQuery = 0,
    limit: LimitQuery = 100,
) -> dict[str, Any]:
    """A wallet's transfers in journal order, one page at a time."""
    limit = min(limit, settings.max_page_size)
    return _page(sp.ledger.wallet_entries(station_id, after_seq=after, limit=limit))


@router.get("/periods/{period_id}/assessments", tags=["auditor"])
def period_assessments(
    period_id: PeriodId,
    sp: PlannerDep,
    settings: SettingsDep,
    _: Auditor,
    after: AfterQuery = 0,
    limit: LimitQuery = 100,
) -> dict[str, Any]:
    """Every tick's assessment of every driver of the period, with the tokens charged."""
    limit = min(limit, settings.max_page_size)
    return _page(sp.ledger.period_assessments(period_id, after_seq=after, limit=limit))


@router.get("/periods/{period_id}/transfers", tags=["auditor"])
def period_transfers(
    period_id: PeriodId,
    sp: PlannerDep,
    settings: SettingsDep,
    _: Auditor,
    after: AfterQuery = 0,
    limit: LimitQuery = 100,
) -> dict[str, Any]:
    """The period's settlements: tolls committed, charges posted, remainders voided."""
    limit = min(limit, settings.max_page_size)
    return _page(sp.ledger.period_transfers(period_id, after_seq=after, limit=limit))


@router.get("/periods/{period_id}/controller", tags=["auditor"])
def controller_history(
    period_id: PeriodId,
    sp: PlannerDep,
    settings: SettingsDep,
    _: Auditor,
    after_k: AfterKQuery = -1,
    limit: LimitQuery = 100,
) -> dict[str, Any]:
    """C(k) and every c_i(k) of the period, tick by tick."""
    limit = min(limit, settings.max_page_size)
    return _page(sp.ledger.controller_history(period_id, after_k=after_k, limit=limit))


@router.get("/periods/{period_id}", tags=["auditor"])
def get_period(period_id: PeriodId, sp: PlannerDep, _: Auditor) -> dict[str, Any]:
    return asdict(sp.ledger.get_period(period_id))


@router.get("/maneuvers/{maneuver_id}", response_model=ManeuverRead, tags=["auditor"])
def get_maneuver(maneuver_id: ManeuverId, sp: PlannerDep, _: Auditor) -> ManeuverRead:
    return _maneuver(sp.registry.maneuvers.get(maneuver_id))


@router.get("/maneuvers/{maneuver_id}/ticks", response_model=list[TickRead], tags=["auditor"])
def maneuver_ticks(
    maneuver_id: ManeuverId,
    sp: PlannerDep,
    settings: SettingsDep,
    _: Auditor,
    after_k: AfterKQuery = -1,
    limit: LimitQuery = 100,
) -> list[TickRead]:
    sp.registry.maneuvers.get(maneuver_id)
    limit = max(1, min(limit, settings.max_page_size))
    return [_tick(t) for t in sp.registry.maneuvers.ticks(maneuver_id, after_k, limit)]


@router.get("/ledger/verify", tags=["auditor"])
def verify(sp: PlannerDep, _: Auditor) -> dict[str, Any]:
    return asdict(sp.ledger.verify())


# -- the 10 Hz stream ------------------------------------------------------------------------


class TokenBucket:
    """At most ``rate`` messages per second on average, bursts up to ``burst``."""

    def __init__(self, rate: float, burst: float, clock: Any = time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.tokens, self.last = burst, clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


def _ws_message(
    sp: SocialPlanner,
    settings: Settings,
    metrics: Metrics,
    vehicle: VehicleRecord,
    message: Any,
) -> dict[str, Any]:
    """One stream message: {"type": "tick" | "advice", ...} -> the answer (reports are
    handled by the stream itself, batched with everyone's)."""
    if not isinstance(message, dict) or "type" not in message:
        raise ValueError('a message is an object with a "type": report, tick or advice')
    kind = message["type"]
    if kind == "tick":
        body_tick = WsTick.model_validate(message)
        record = run_tick(sp, metrics, vehicle, body_tick.maneuver_id, body_tick.time_s)
        return {"type": "tick", **_tick(record).model_dump()}
    if kind == "advice":
        body_advice = WsAdvice.model_validate(message)
        return {"type": "advice", **sp.advice(vehicle.vehicle_id, body_advice.maneuver_id)}
    raise ValueError(f"unknown message type {kind!r}")


@router.websocket("/vehicles/{station_id}/stream")
async def stream(websocket: WebSocket, station_id: str) -> None:
    """A vehicle's stream for the 10 Hz loop: reports in, acks, ticks and advice out.

    Authenticate with ``Authorization: Bearer <credential>`` (or ``?credential=``). Close
    codes: 4401 no or bad credential, 4403 another vehicle's stream. Messages over the
    rate limit are answered with status 429 and dropped.
    """
    app = websocket.app
    sp: SocialPlanner = app.state.planner
    settings: Settings = app.state.settings
    metrics: Metrics = app.state.metrics
    writer: ReportWriter = app.state.report_writer
    header = websocket.headers.get("authorization", "")
    token = header.removeprefix("Bearer ").strip() or websocket.query_params.get("credential")
    await websocket.accept()
    vehicle = await run_in_threadpool(sp.authenticate, token) if token else None
    if vehicle is None:
        await websocket.close(code=4401, reason="unknown or expired vehicle credential")
        return
    if vehicle.vehicle_id != station_id:
        await websocket.close(code=4403, reason=f"this credential belongs to {vehicle.vehicle_id}")
        return
    bucket = TokenBucket(settings.ws_messages_per_s, settings.ws_burst)
    while True:
        try:
            message = await websocket.receive_json()
        except WebSocketDisconnect:
            return
        except (ValueError, KeyError):
            await websocket.send_json({"type": "error", "status": 422, "detail": "not JSON"})
            continue
        if not bucket.take():
            metrics.websocket_messages.labels("rate_limited").inc()
            await websocket.send_json(
                {"type": "error", "status": 429, "detail": "message rate over the limit"}
            )
            continue
        try:
            if isinstance(message, dict) and message.get("type") == "report":
                body = ReportCreate.model_validate(message.get("report"))
                ack = await store_reports(writer, settings, metrics, vehicle, body)
                answer = {"type": "ack", **ack.model_dump()}
            else:
                answer = await run_in_threadpool(
                    _ws_message, sp, settings, metrics, vehicle, message
                )
            metrics.websocket_messages.labels("ok").inc()
        except ValidationError as exc:
            answer = {"type": "error", "status": 422, "detail": str(exc.errors()[:3])}
        except Exception as exc:  # noqa: BLE001 - mapped like HTTP errors, never a crash
            status = status_of(exc)
            if status == 500:
                log.exception("unexpected error on a vehicle stream")
            answer = {
                "type": "error",
                "status": status,
                "detail": "internal error" if status == 500 else str(exc),
            }
        await websocket.send_json(answer)
