"""The FastAPI application: ``create_app(settings)`` assembles the routers by audience,
maps domain errors to statuses in one place and wires the stores.

uvicorn --factory app.main:create_app
"""

from __future__ import annotations

import logging
import re
import secrets
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.api import auditor, operator, stream, vehicle
from app.errors import STATUS, Overloaded, status_of
from app.metrics import Metrics
from app.reports import ReportWriter
from app.schemas import HealthRead, ReadyRead
from app.settings import Settings, get_settings
from app.sp import SocialPlanner
from db.schema import current_revision, head_revision, upgrade_to_head
from ledger.service import create_ledger
from registry import Registry
from sim.scenario import load_scenario

log = logging.getLogger("app")
REQUEST_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")
"""A caller's own X-Request-ID is kept when it looks like an id; else a new one is made."""


def create_app(settings: Settings | None = None, clock: Callable[[], float] = time.time) -> FastAPI:
    settings = settings or get_settings()
    scenario = load_scenario(settings.scenario_path)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.migrate_on_start:
            upgrade_to_head(settings.database_url)
        ledger = create_ledger(settings.database_url, create_schema=False, clock=clock)
        registry = Registry(ledger.engine, clock)
        app.state.planner = SocialPlanner(ledger, registry, scenario, clock)
        app.state.head_revision = head_revision(settings.database_url)
        app.state.report_writer = writer = ReportWriter(registry.reports.record)
        writer.start()
        yield
        await writer.stop()
        ledger.engine.dispose()

    app = FastAPI(title="Social Planner", version="0.1.0", lifespan=lifespan)
    app.state.settings = settings
    app.state.metrics = metrics = Metrics()
    for router in (operator.router, vehicle.router, auditor.router, stream.router):
        app.include_router(router)
    _add_middleware(app, settings, metrics)
    _add_error_handlers(app)
    _add_health(app, metrics)
    return app


def _add_middleware(app: FastAPI, settings: Settings, metrics: Metrics) -> None:
    @app.middleware("http")
    async def measure_and_bound(request: Request, call_next: Any) -> Response:
        given = request.headers.get("x-request-id", "")
        request_id = given if REQUEST_ID.fullmatch(given) else secrets.token_hex(8)
        request.state.request_id = request_id
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > settings.max_body_bytes):
            return JSONResponse(
                {"detail": f"request body over {settings.max_body_bytes} bytes"},
                status_code=413,
                headers={"X-Request-ID": request_id},
            )
        started = time.perf_counter()
        response: Response = await call_next(request)
        response.headers["X-Request-ID"] = request_id
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        metrics.requests.labels(request.method, path, str(response.status_code)).observe(
            time.perf_counter() - started
        )
        return response


def _add_error_handlers(app: FastAPI) -> None:
    async def domain_error(request: Request, exc: Exception) -> JSONResponse:
        status = status_of(exc)
        request_id = getattr(request.state, "request_id", None)
        if status == 500:
            log.exception("unexpected error (request %s)", request_id)
            return JSONResponse(
                {"detail": "internal error", "request_id": request_id}, status_code=500
            )
        headers: dict[str, str] = {}
        if status == 401:
            headers["WWW-Authenticate"] = "Bearer"
        if status == 503:
            retry = exc.retry_after_s if isinstance(exc, Overloaded) else 1.0
            headers["Retry-After"] = str(max(1, round(retry)))
        return JSONResponse({"detail": str(exc)}, status_code=status, headers=headers)

    for kind in {kind for kind, _ in STATUS} | {Exception}:
        app.add_exception_handler(kind, domain_error)

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        return JSONResponse({"detail": problems}, status_code=422)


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
        """Ready when the database answers and its schema is at the newest migration."""
        sp: SocialPlanner | None = getattr(request.app.state, "planner", None)
        if sp is None:
            return JSONResponse({"status": "starting"}, status_code=503)
        try:
            revision = current_revision(sp.registry.engine)
        except Exception as exc:  # noqa: BLE001 - any database failure means not ready
            return JSONResponse(
                {"status": "database unreachable", "detail": str(exc)}, status_code=503
            )
        head = request.app.state.head_revision
        if revision != head:
            return JSONResponse(
                {"status": "migrations behind", "revision": revision, "head": head},
                status_code=503,
            )
        return JSONResponse({"status": "ready", "revision": revision})
