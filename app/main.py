"""The FastAPI application: ``create_app(settings)`` assembles the routers by audience,
maps domain errors to statuses in one place and wires the stores.

uvicorn --factory app.main:create_app
"""

from __future__ import annotations

import asyncio
import functools
import logging
import os
import socket
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.exceptions import HTTPException
from starlette.routing import Match

from app.agreed_clock import AgreedClock
from app.api import auditor, learning, live, observers, operator, relay, stream, vehicle
from app.api.deps import authenticate, bearer, staff_role
from app.api.fast_reports import FastReports
from app.api.stream import Streams
from app.clock import WallClock
from app.errors import EXPECTED, Unauthorized, error_response
from app.housekeeping import Housekeeping
from app.leases import AdvisoryLeases, Leases, SoleLeases
from app.limits import Holds
from app.live import LiveFeed
from app.logs import (
    RequestIdMiddleware,
    check_single_worker,
    protect_uvicorn_loggers,
    request_id_of,
    startup_line,
    with_request_id,
)
from app.metrics import Metrics
from app.middleware import RequestGuard
from app.openapi import add_docs
from app.push import Hub
from app.relay import CHANNEL, Relay
from app.reports import ReportWriter
from app.settings import PLACEHOLDER, Settings, get_settings
from app.sp import Runtime, SocialPlanner
from app.sp.maneuvers import Listener
from app.supervisor import Hooks, Supervisor
from app.timing import SYSTEM, Timing
from db import replicas
from db.engine import make_engine
from db.schema import current_revision, head_revision, upgrade_to_head
from ledger.service import Ledger
from registry import ClockBounds, Registry
from registry.reports.loop_writes import LoopWrites, SqliteLoopWrites
from sim.scenario import Scenario, load_scenario
from wire.live import RoadFrame
from wire.service import HealthRead, ReadyRead

log = logging.getLogger("app")
ROUTERS = (
    operator.router,
    vehicle.router,
    auditor.router,
    observers.router,
    learning.router,
    stream.router,
    relay.router,
    live.router,
)
DESCRIPTION = (
    "The Social Planner of *Towards Achieving Cooperation Compliance of Human Drivers in "
    "Mixed Traffic* (Li and Cassandras): vehicles report their states, a CAV asks for a "
    "cooperative lane change, the SP plans it by optimal control, measures each human "
    "driver's compliance and charges refundable tolls. Authorize with a bearer token: a "
    "vehicle's credential (issued by the operator), or the operator's or an auditor's "
    "token. The vehicles' WebSocket stream is documented in docs/stream.md."
)


def _stores(engine: Any, settings: Settings, clock: Callable[[], float]) -> tuple[Ledger, Registry]:
    """The ledger and the registry on ``engine`` (a ``db.engine.make_engine`` engine)."""
    # as many worker threads as connections: no thread waits for one
    anyio.to_thread.current_default_thread_limiter().total_tokens = settings.db_pool_size
    ledger = Ledger(engine, clock=clock)
    ledger.setup()
    bounds = ClockBounds(
        settings.clock_rate_max, settings.clock_jump_max_s, settings.first_report_window_s
    )
    return ledger, Registry(engine, clock, settings.history_spacing_s, bounds)


def _replicas(
    settings: Settings,
    scenario: Scenario,
    registry: Registry,
    hub: Hub,
    metrics: Metrics,
    clock: Callable[[], float],
) -> tuple[Leases, Relay | None, AgreedClock]:
    """On PostgreSQL, the leases of the wall maneuvers, the push relay between replicas
    and the database's clock read on the lease session; on SQLite (one process) every
    maneuver is this one's, nothing crosses and the process's clock is the agreed one."""
    url = settings.database_url
    if not replicas.is_postgresql(url):
        return SoleLeases(), None, AgreedClock(clock)
    name = replica_name(settings)
    delta_s = scenario.maneuver.sampling_period_s
    leases = AdvisoryLeases(
        replicas.LockSession(url),
        name,
        delta_s,
        settings.lease_depose_after_s,
        local=clock,
        skew_bound_s=settings.clock_skew_max_s,
    )
    relay = Relay(
        functools.partial(replicas.publish_forever, url, CHANNEL),
        functools.partial(replicas.listen_forever, url, CHANNEL),
        name,
        hub,
        registry,
        metrics,
    )
    return leases, relay, leases.agreed


async def _agree(agreed: AgreedClock, metrics: Metrics) -> None:
    """The agreed clock read once before any tick or request."""
    for _ in range(2):  # the first reading opens the lease session: the second is the good one
        await asyncio.to_thread(agreed.sync)
    metrics.show_clock(agreed.offset_s, agreed.measured_skewed)


def replica_name(settings: Settings) -> str:
    """This replica's name: ``CCC_REPLICA_ID``, else the host name and process id."""
    return settings.replica_id or f"{socket.gethostname()}-{os.getpid()}"


def _report_writer(
    settings: Settings, registry: Registry, metrics: Metrics, timing: Timing
) -> ReportWriter:
    records = (
        LoopWrites(registry.reports)
        if registry.engine.dialect.name == "postgresql"
        else SqliteLoopWrites(registry.reports, metrics.report_batches_handed_over.inc)
    )
    return ReportWriter(
        records,
        max_wait_s=settings.report_batch_wait_s,
        retry_after_s=settings.report_retry_after_s,
        queue_delay_max_s=settings.report_queue_delay_s,
        shed_interval_s=settings.report_shed_interval_s,
        on_refused=lambda reason, count: metrics.reports.labels(f"refused_{reason}").inc(count),
        on_batch=lambda count, seconds: metrics.report_batches.observe(seconds),
        timing=timing,
    )


def _add_state(app: FastAPI, settings: Settings, timing: Timing) -> Metrics:
    """What the routes share: settings, metrics, the streams (their message budgets on
    ``timing``), the push and the waits."""
    app.state.settings = settings
    app.state.metrics = metrics = Metrics()
    app.state.streams = Streams(settings, clock=timing.monotonic)
    app.state.waits = Holds(settings.max_waits_per_vehicle, settings.max_waits, "waiting requests")
    app.state.supervisor = Supervisor()
    return metrics


async def _start(
    app: FastAPI,
    settings: Settings,
    scenario: Scenario,
    engine: Any,
    clock: Callable[[], float],
    timing: Timing,
) -> None:
    """The stores on ``engine``, the SP on ``clock`` with its runtime (the report writer's
    hearing, the agreed clock, the pushes) given at construction, and its background parts
    on ``timing`` added to the supervisor in their order and started."""
    app.state.timing = timing
    ledger, registry = _stores(engine, settings, clock)
    metrics: Metrics = app.state.metrics
    app.state.report_writer = writer = _report_writer(settings, registry, metrics, timing)
    feed = _live_feed(app, settings, scenario, registry, timing)  # the live view
    app.state.hub = hub = Hub(metrics, asyncio.get_running_loop(), watcher=feed)
    leases, relay, agreed = _replicas(settings, scenario, registry, hub, metrics, clock)
    listeners: list[Listener] = [hub] if relay is None else [hub, relay]
    runtime = Runtime(writer.heard, writer.listened_s, agreed, listeners)
    app.state.planner = sp = SocialPlanner(ledger, registry, scenario, settings, clock, runtime)
    await _agree(agreed, metrics)  # opens the lease session: after what may refuse to start
    app.state.head_revision = head_revision()
    app.state.housekeeping = chores = Housekeeping(
        sp, settings, metrics, warm_up=settings.warm_up_on_start, timing=timing
    )
    app.state.wall_clock = wall = WallClock(
        sp, settings, metrics, clock, leases, agreed, sleep=timing.sleep
    )
    app.state.relay = relay
    app.state.supervisor = parts = Supervisor()  # this start's parts, none of an earlier one
    if relay is not None:
        parts.add("push relay", relay)
    parts.add("report writer", writer)
    parts.add("housekeeping", chores)
    parts.add("wall clock", wall)
    parts.add("collector watch", Hooks(metrics.watch_collector, metrics.stop_watching))
    parts.add("live feed", feed)
    parts.start()


def create_app(
    settings: Settings | None = None, clock: Callable[[], float] | Timing = time.time
) -> FastAPI:
    """The service. ``clock`` is the SP's clock (seconds since the epoch; the background
    parts then run on the system's time), or a ``Timing`` that is the SP's clock and the
    background parts' time together (a test's virtual time, ``tests/virtual_time.py``)."""
    settings = settings or get_settings()
    timing = clock if isinstance(clock, Timing) else SYSTEM
    sp_clock = clock.now if isinstance(clock, Timing) else clock
    check_single_worker()
    scenario = load_scenario(settings.scenario_path)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        log.log(*startup_line(settings, scenario.meta.name, PLACEHOLDER))
        if settings.migrate_on_start:
            upgrade_to_head(settings.database_url)
        engine = make_engine(
            settings.database_url,
            pool_size=settings.db_pool_size,
            pool_timeout_s=settings.db_pool_timeout_s,
            lock_timeout_ms=settings.db_lock_timeout_ms,
            statement_timeout_ms=settings.db_statement_timeout_ms,
            sqlite_synchronous=settings.sqlite_synchronous.upper(),
        )
        try:
            await _start(app, settings, scenario, engine, sp_clock, timing)
            yield
        finally:  # also when the start fails half way (a bad signing key)
            await app.state.supervisor.stop()
            engine.dispose()

    app = ServiceApp(
        title="Social Planner",
        version="0.1.0",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        description=DESCRIPTION,
    )
    metrics = _add_state(app, settings, timing)
    for router in ROUTERS:
        app.include_router(router)
    if settings.fast_reports:  # in front of everything (app.api.fast_reports)
        app.fast_reports = FastReports(_inner(app), app, settings.max_body_bytes)
    _add_middleware(app, metrics)
    app.add_middleware(RequestGuard, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(RequestIdMiddleware)  # outermost: the id is set before anything logs
    protect_uvicorn_loggers()
    _add_error_handlers(app)
    _add_pages(app, metrics)
    return app


def _add_pages(app: FastAPI, metrics: Metrics) -> None:
    """Health, metrics, the API's documents and the live view (``/live``)."""
    _add_health(app, metrics)
    add_docs(app)
    live.add_page(app)


def _live_feed(
    app: FastAPI, settings: Settings, scenario: Scenario, registry: Registry, timing: Timing
) -> LiveFeed:
    """The live view's feed (``app.live``): the scenario's road, one frame a Delta."""
    road = RoadFrame.two_lanes(scenario.road.lane_width_m, [v.x_m for v in scenario.vehicles])
    delta_s = scenario.maneuver.sampling_period_s
    app.state.live = feed = LiveFeed(
        registry,
        app.state.metrics,
        road,
        delta_s,
        clock=timing.monotonic,
        sleep=timing.sleep,
        grace_s=settings.report_grace_s,
    )
    return feed


def _inner(app: FastAPI) -> Any:
    """The application's own entry, past ``ServiceApp``'s fast path."""
    return functools.partial(FastAPI.__call__, app)


class ServiceApp(FastAPI):
    """The application, with the REST state reports that are nothing unusual answered in
    front of it (``app.api.fast_reports``) when ``fast_reports`` is set."""

    fast_reports: FastReports | None = None

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if self.fast_reports is not None:
            await self.fast_reports(scope, receive, send)
        else:
            await super().__call__(scope, receive, send)


def _add_middleware(app: FastAPI, metrics: Metrics) -> None:
    app.add_middleware(MeasureMiddleware, metrics=metrics)


class MeasureMiddleware:
    """Each request's id (``request.state.request_id``, answered as ``X-Request-ID``) and
    its latency by route and status. Plain ASGI: ``@app.middleware("http")`` would run
    every request through a second task and a stream of its body."""

    def __init__(self, app: Any, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = request_id_of(scope["headers"])
        scope.setdefault("state", {})["request_id"] = request_id
        started = time.perf_counter()
        status = 500

        async def answered(message: dict[str, Any]) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = with_request_id(message.get("headers", []), request_id)
            await send(message)

        await self.app(scope, receive, answered)
        path = getattr(scope.get("route"), "path", "unmatched")
        self.metrics.requests.labels(scope["method"], path, str(status)).observe(
            time.perf_counter() - started
        )


def allowed_methods(app: FastAPI, scope: dict[str, Any]) -> list[str]:
    """Every method some route serves at this path (a path served by several routers)."""
    methods: set[str] = set()
    routes = [*app.router.routes, *(route for router in ROUTERS for route in router.routes)]
    for route in routes:
        if not hasattr(route, "path_regex"):
            continue
        match, _ = route.matches({**scope, "method": "GET"})
        if match is not Match.NONE:
            methods |= getattr(route, "methods", None) or set()
    return sorted(methods)


NOT_JSON = "body: not JSON (malformed, not UTF-8, or nested too deeply)"
"""A body the JSON parser rejects is invalid input (422), as on the stream."""


async def _known_caller(request: Request) -> bool:
    """The request's bearer credential is the operator's, an auditor's or a vehicle's."""
    try:
        token = bearer(request.headers.get("authorization"))
    except Unauthorized:
        return False
    if staff_role(token, request.app.state.settings) is not None:
        return True
    sp: SocialPlanner | None = getattr(request.app.state, "planner", None)
    return sp is not None and await authenticate(sp, token) is not None


def _add_error_handlers(app: FastAPI) -> None:
    async def domain_error(request: Request, exc: Exception) -> JSONResponse:
        return error_response(exc, getattr(request.state, "request_id", None))

    for kind in {*EXPECTED, Exception}:
        app.add_exception_handler(kind, domain_error)

    async def not_json(request: Request, detail: str) -> JSONResponse:
        """The body was refused before the route's dependencies ran: a stranger learns
        nothing of it (401), a known caller why (422)."""
        try:
            known = await _known_caller(request)
        except Exception as exc:  # noqa: BLE001 - answered like the route's own failures
            return await domain_error(request, exc)
        if not known:
            return await domain_error(
                request, Unauthorized("a valid bearer credential is required")
            )
        return JSONResponse({"detail": detail}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        if any(e["type"] == "json_invalid" for e in exc.errors()):
            return await not_json(request, problems)
        return JSONResponse({"detail": problems}, status_code=422)

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        if exc.status_code == 400:  # FastAPI's "error parsing the body" (not UTF-8, too deep)
            return await not_json(request, NOT_JSON)
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = ", ".join(allowed_methods(app, dict(request.scope)))
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)


def _add_health(app: FastAPI, metrics: Metrics) -> None:
    @app.get("/metrics", response_class=PlainTextResponse, include_in_schema=False)
    def prometheus() -> PlainTextResponse:
        return PlainTextResponse(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/healthz", tags=["health"], operation_id="health")
    def healthz() -> HealthRead:
        """The process answers."""
        return HealthRead(status="ok")

    @app.get(
        "/readyz",
        tags=["health"],
        operation_id="readiness",
        response_model=ReadyRead,
        responses={503: {"model": ReadyRead, "description": "not ready"}},
    )
    def readyz(request: Request) -> Response:
        """Ready when the solvers are warm, the database answers and its schema is at the
        newest migration. A failure says what is not ready, never why in detail (that is
        in the log)."""
        sp: SocialPlanner | None = getattr(request.app.state, "planner", None)
        chores: Housekeeping | None = getattr(request.app.state, "housekeeping", None)
        if sp is None or chores is None:
            return JSONResponse({"status": "starting"}, status_code=503)
        if not chores.warm:
            return JSONResponse({"status": "warming up"}, status_code=503)
        wall: WallClock | None = getattr(request.app.state, "wall_clock", None)
        if wall is not None and wall.agreed.measured_skewed:  # it holds no lease
            return JSONResponse({"status": "clock skewed"}, status_code=503)
        relay: Relay | None = getattr(request.app.state, "relay", None)
        if relay is not None and not relay.listening:  # its streams would miss pushes
            return JSONResponse({"status": "push relay down"}, status_code=503)
        failed = request.app.state.supervisor.failed()
        if failed:  # a background part's loop ended with an error (in the log)
            return JSONResponse(
                {"status": "background part failed", "parts": sorted(failed)}, status_code=503
            )
        try:
            revision = current_revision(sp.registry.engine)
        except Exception:  # noqa: BLE001 - any database failure means not ready
            log.warning("readiness: the database does not answer", exc_info=True)
            return JSONResponse({"status": "database unreachable"}, status_code=503)
        head = request.app.state.head_revision
        if revision != head:
            return JSONResponse(
                {"status": "migrations behind", "revision": revision, "head": head},
                status_code=503,
            )
        return JSONResponse({"status": "ready", "revision": revision})
