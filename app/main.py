"""The FastAPI application: ``create_app(settings)``; domain errors map to statuses here.

uvicorn --factory app.main:create_app
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response

from app.migrate import current_revision, head_revision, upgrade_to_head
from app.routes import Unauthorized, router
from app.service import Conflict, Forbidden, SocialPlanner
from app.settings import Settings, get_settings
from ledger import errors as ledger_errors
from ledger.registry import Registry
from ledger.service import create_ledger
from planner.scenario import ScenarioError, load_scenario

log = logging.getLogger("app")

# One place maps every expected failure to a status: no request ends in a 500.
STATUS = [
    (Unauthorized, 401),
    (Forbidden, 403),
    (ledger_errors.NotFound, 404),
    (ledger_errors.AlreadyExists, 409),
    (ledger_errors.IdempotencyConflict, 409),
    (ledger_errors.AlreadyResolved, 409),
    (ledger_errors.PeriodClosed, 409),
    (ledger_errors.OutOfOrder, 409),
    (ledger_errors.ConflictingUpdate, 409),
    (ledger_errors.InsufficientFunds, 409),
    (Conflict, 409),
    (ledger_errors.InvalidInput, 422),
    (ScenarioError, 422),
    (ValueError, 422),
    (ledger_errors.Unavailable, 503),
    (ledger_errors.LedgerError, 409),
]


def _status_of(exc: Exception) -> int:
    for kind, status in STATUS:
        if isinstance(exc, kind):
            return status
    return 500


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    scenario = load_scenario(settings.scenario_path)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.migrate_on_start:
            upgrade_to_head(settings.database_url)
        ledger = create_ledger(settings.database_url, create_schema=False)
        app.state.planner = SocialPlanner(ledger, Registry(ledger.engine), scenario)
        app.state.head_revision = head_revision(settings.database_url)
        yield
        ledger.engine.dispose()

    app = FastAPI(title="Social Planner", version="0.1.0", lifespan=lifespan)
    app.state.settings = settings
    app.include_router(router)

    @app.exception_handler(Exception)
    async def domain_error(_: Request, exc: Exception) -> JSONResponse:
        status = _status_of(exc)
        if status == 500:
            log.exception("unexpected error")
            return JSONResponse({"detail": "internal error"}, status_code=500)
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        return JSONResponse({"detail": str(exc)}, status_code=status, headers=headers)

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
