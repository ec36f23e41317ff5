"""The report route's fast path: ``POST /v1/vehicles/{station_id}/reports`` answered
without FastAPI's routing, dependency tree and body handling when nothing about the
request is unusual.

A vehicle on REST sends this request ten times a second, more than every other request
together, and FastAPI's machinery around it cost more of the event loop than the work
itself (docs/service.md, "State reports near the stack's limit"). The fast path takes a
request only when its credential is a vehicle's (the same cached lookup as the route's),
the path names that vehicle and the body validates as one report or a batch (the route's
own models, in one ``validate_json``); it then does what the route does
(``store_reports``) and answers as the route would: the same acknowledgement, the same
422 and 503 bodies and headers. Anything else (no or a foreign credential, a staff token,
a body not declared JSON, not JSON or that does not validate, one too large) goes on to
the route itself with the body it sent, so every refusal keeps the route's exact answer.
The route stays the documented one (OpenAPI), and its latency is measured under the
route's path.
"""

from __future__ import annotations

import email.message
import re
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from pydantic import TypeAdapter, ValidationError
from starlette.responses import JSONResponse

from app.api.deps import authenticate, bearer
from app.api.vehicle import router, store_reports
from app.errors import Unauthorized, error_response
from registry import ID_REGEX, VehicleRecord
from wire.schemas import ReportBatch, ReportCreate

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

PATH = re.compile(rf"/v1/vehicles/({ID_REGEX.strip('^$')})/reports")
ROUTE_PATH = "/v1/vehicles/{station_id}/reports"
BODY: TypeAdapter[ReportCreate | ReportBatch] = TypeAdapter(ReportCreate | ReportBatch)


class FastReports:
    """ASGI: the fast path in front of the application's router (see the module)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self._route: Any = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        found = (
            PATH.fullmatch(scope["path"])
            if scope["type"] == "http" and scope["method"] == "POST"
            else None
        )
        if found is None:
            await self.app(scope, receive, send)
            return
        body, more = await _body(receive)
        replay = _replaying(body, more, receive)
        vehicle = await _vehicle(scope)
        if vehicle is None or vehicle.vehicle_id != found.group(1) or more or not _json(scope):
            await self.app(scope, replay, send)
            return
        try:
            parsed = BODY.validate_json(body)
        except ValidationError:
            await self.app(scope, replay, send)  # the route words the refusal
            return
        reports = parsed.reports if isinstance(parsed, ReportBatch) else [parsed]
        state = scope["app"].state
        scope["route"] = self._route_of()
        request_id = scope.get("state", {}).get("request_id")
        try:
            ack = await store_reports(state.report_writer, state.metrics, vehicle, reports)
            response = JSONResponse(ack.model_dump(mode="json"))
        except Exception as exc:  # noqa: BLE001 - answered as the route's failures are
            response = error_response(exc, request_id)
        await response(scope, replay, send)

    def _route_of(self) -> Any:
        """The route this path answers for (the latency metric's label)."""
        if self._route is None:
            self._route = next(r for r in router.routes if getattr(r, "path", None) == ROUTE_PATH)
        return self._route


async def _body(receive: Receive) -> tuple[bytes, bool]:
    """The request's body, and whether it did not arrive whole (a disconnect, or the
    guard's refusal): the route then answers as it does."""
    chunks: list[bytes] = []
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return b"".join(chunks), True
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks), False


def _replaying(body: bytes, cut: bool, receive: Receive) -> Receive:
    """A ``receive`` that gives the body read so far once, then what the client sends."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if cut:
            return {"type": "http.disconnect"}
        if sent:
            return await receive()
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return replay


def _json(scope: Scope) -> bool:
    """Whether the body is declared JSON, as FastAPI reads it (``application/json`` or
    ``application/*+json``; no content type: not JSON)."""
    value = next((v for k, v in scope["headers"] if k == b"content-type"), None)
    if not value:
        return False
    message = email.message.Message()
    message["content-type"] = value.decode("latin-1")
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (
        subtype == "json" or subtype.endswith("+json")
    )


async def _vehicle(scope: Scope) -> VehicleRecord | None:
    """The vehicle of the request's bearer credential, None for anything else."""
    sp = getattr(scope["app"].state, "planner", None)
    if sp is None:
        return None
    header = next((v for k, v in scope["headers"] if k == b"authorization"), None)
    try:
        token = bearer(None if header is None else header.decode("latin-1"))
    except Unauthorized:
        return None
    return await authenticate(sp, token)
