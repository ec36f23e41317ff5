"""The operator's and the auditors' live view: the page ``/live`` (its files shipped in
``wire.live_page``), the vehicles, the maneuvers and the money of their trips, and the
stream of every tick (``/v1/live/stream``, a WebSocket: ``app.live``).

The stream takes the operator's or an auditor's token in the ``Authorization`` header or
in the ``bearer, <token>`` subprotocol (a browser's way), never in the URL. Close codes:
4401 no or unknown token, 4403 a vehicle's credential, 4429 too many viewers, 4408 a
viewer too slow for the road (its frames went unread: dropped).
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Annotated

from fastapi import APIRouter, FastAPI, Query, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from app.api.deps import ERRORS, Auditor, PlannerDep, SettingsDep, credential_of, staff_role
from app.api.stream import bearer_of
from app.errors import Overloaded, Unauthorized
from app.live import LiveFeed, Viewer
from app.settings import Settings
from app.sp.overview import Overview
from registry import ID_REGEX
from wire import live_page
from wire.live import LiveManeuverPage, LiveVehiclePage, ManeuverState, MoneyRead

router = APIRouter(prefix="/v1/live", responses=ERRORS, tags=["auditor"])
page_router = APIRouter(include_in_schema=False)

After = Annotated[
    str | None, Query(pattern=ID_REGEX, description="continue after this id (next_after)")
]
Limit = Annotated[int, Query(ge=1, le=1000)]


def overview(sp: PlannerDep) -> Overview:
    return Overview(sp.ledger, sp.registry)


@router.get("/vehicles", operation_id="list_live_vehicles")
def live_vehicles(
    sp: PlannerDep, settings: SettingsDep, _: Auditor, after: After = None, limit: Limit = 100
) -> LiveVehiclePage:
    """The stations the SP knows, by id, with their kind and latest state."""
    return overview(sp).vehicles(after, min(limit, settings.max_page_size))


@router.get("/maneuvers", operation_id="list_live_maneuvers")
def live_maneuvers(
    sp: PlannerDep,
    settings: SettingsDep,
    _: Auditor,
    state: ManeuverState | None = None,
    after: After = None,
    limit: Limit = 100,
) -> LiveManeuverPage:
    """The maneuvers by id (under way, ended, or all), each with its phase, C, U, the
    pair in force, and its latest tick's k, t_k and C(k)."""
    return overview(sp).maneuvers(state, after, min(limit, settings.max_page_size))


@router.get("/money", operation_id="get_live_money")
def live_money(
    sp: PlannerDep, settings: SettingsDep, _: Auditor, after: After = None, limit: Limit = 100
) -> MoneyRead:
    """Tokens committed, forfeited (charged so far while a trip is open) and refunded: per
    trip for the trips of a page of maneuvers (by id), and in all over every trip."""
    return overview(sp).money(after, min(limit, settings.max_page_size))


def _refusal(raw: str | None, settings: Settings) -> tuple[int, str] | None:
    try:
        token = credential_of(raw or "")
    except Unauthorized:
        return 4401, "the operator's or an auditor's token is required"
    if staff_role(token, settings) is None:
        return 4401, "not the operator's or an auditor's token"
    return None


@router.websocket("/stream")
async def live_stream(websocket: WebSocket) -> None:
    """Every tick of every maneuver (all replicas), the vehicles and the service's health:
    frames of ``wire.live``. Read-only: what the viewer sends is ignored."""
    settings: Settings = websocket.app.state.settings
    feed: LiveFeed = websocket.app.state.live
    offered = websocket.headers.get("sec-websocket-protocol", "")
    await websocket.accept(subprotocol="bearer" if offered.startswith("bearer") else None)
    refusal = _refusal(bearer_of(websocket), settings)
    viewer = None
    if refusal is None:
        try:
            viewer = feed.join()
        except Overloaded as exc:
            refusal = 4429, str(exc)
    if refusal is not None or viewer is None:
        code, reason = refusal or (4401, "refused")
        await websocket.close(code=code, reason=reason)
        return
    try:
        await _serve(websocket, viewer)
    finally:
        feed.leave(viewer)


async def _serve(websocket: WebSocket, viewer: Viewer) -> None:
    loop = asyncio.get_running_loop()
    sending = loop.create_task(_send(websocket, viewer))
    reading = loop.create_task(_drain_incoming(websocket))
    dropped = loop.create_task(viewer.dropped.wait())
    try:
        await asyncio.wait({sending, reading, dropped}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (sending, reading, dropped):
            task.cancel()
        await asyncio.gather(sending, reading, dropped, return_exceptions=True)
    if viewer.dropped.is_set():
        with contextlib.suppress(Exception):  # it may be gone already
            await websocket.close(code=4408, reason="too slow for the road: frames went unread")


async def _send(websocket: WebSocket, viewer: Viewer) -> None:
    while True:
        text = await viewer.next()
        await websocket.send_text(text)


async def _drain_incoming(websocket: WebSocket) -> None:
    """Read and ignore what the viewer sends, until it goes away."""
    with contextlib.suppress(WebSocketDisconnect):
        while (await websocket.receive())["type"] != "websocket.disconnect":
            pass


# -- the page -----------------------------------------------------------------------------

ASSETS_URL = "/live/assets"


@page_router.get("/live")
async def live_page_html() -> HTMLResponse:
    """The live view (it asks for the token itself, and keeps it in the tab's memory)."""
    text = await run_in_threadpool(live_page.index_html, "live")
    return HTMLResponse(text, headers=live_page.HEADERS)


def add_page(app: FastAPI) -> None:
    """``/live`` and its files."""
    app.include_router(page_router)
    app.mount(ASSETS_URL, StaticFiles(directory=live_page.folder()), name="live-assets")
