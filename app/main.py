"""The FastAPI application: ``create_app(settings)``; domain errors map to statuses here.

uvicorn --factory app.main:create_app
"""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.errors import STATUS, status_of
from app.metrics import Metrics
from app.migrate import current_revision, head_revision, upgrade_to_head
from app.reports import ReportWriter
from app.routes import router
from app.service import SocialPlanner
from app.settings import Settings, get_settings
from ledger.service import create_ledger
from planner.scenario import load_scenario
from registry import Registry

log = logging.getLogger("app")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    scenario = load_scenario(settings.scenario_path)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.migrate_on_start:
            upgrade_to_head(settings.database_url)
        ledger = create_ledger(settings.database_url, create_schema=False)
        registry = Registry(ledger.engine)
        app.state.planner = SocialPlanner(ledger, registry, scenario)
        app.state.head_revision = head_revision(settings.database_url)
        app.state.report_writer = writer = ReportWriter(registry.reports.record)
        writer.start()
        yield
        await writer.stop()
        ledger.engine.dispose()

    app = FastAPI(title="Social Planner", version="0.1.0", lifespan=lifespan)
    app.state.settings = settings
    app.state.metrics = metrics = Metrics()
    app.include_router(router)

    @app.middleware("http")
    async def measure_and_bound(request: Request, call_next: Any) -> Response:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > settings.max_body_bytes):
            return JSONResponse(
                {"detail": f"request body over {settings.max_body_bytes} bytes"},
                status_code=413,
            )
        started = time.perf_counter()
        response: Response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        metrics.requests.labels(request.method, path, str(response.status_code)).observe(
            time.perf_counter() - started
        )
        return response

    @app.get("/metrics", tags=["health"], response_class=PlainTextResponse)
    def prometheus() -> PlainTextResponse:
        return PlainTextResponse(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    async def domain_error(_: Request, exc: Exception) -> JSONResponse:
        status = status_of(exc)
        if status == 500:
            log.exception("unexpected error")
            return JSONResponse({"detail": "internal error"}, status_code=500)
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        return JSONResponse({"detail": str(exc)}, status_code=status, headers=headers)

    for kind in {kind for kind, _ in STATUS} | {Exception}:
        app.add_exception_handler(kind, domain_error)

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        return JSONResponse({"detail": problems}, status_code=422)

    @app.get("/healthz", tags=["health"])
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    def readyz(request: Request) -> Response:
        """Ready when the database answers and its schema is at the newest migration."""
        sp: SocialPlanner | None = getattr(request.app.state, "planner", None)
        if sp is None:
            return JSONResponse({"status": "starting"}, status_code=503)
        try:
            revision = current_revision(sp.ledger.engine)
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

    return app
