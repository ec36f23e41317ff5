"""The report route's fast path: ``POST /v1/vehicles/{station_id}/reports`` answered
without FastAPI's routing, dependency tree and body handling when nothing about the
request is unusual.

A vehicle on REST sends this request ten times a second, more than every other request
together, and FastAPI's machinery around it cost more of the event loop than the work
itself (docs/service.md, "State reports near the stack's limit"). The fast path takes a
request only when its credential is a vehicle's (the same cached lookup as the route's),
the path names that vehicle and the body validates as one report or a batch (the route's
own models, in one ``validate_json``); it then does what the route does
(``app.intake.store_reports``) and answers as the route would: the same acknowledgement, the same
422 and 503 bodies and headers. Anything else (no or a foreign credential, a staff token,
a body not declared JSON, not JSON or that does not validate, one too large) goes on to
the route itself with the body it sent, so every refusal keeps the route's exact answer.
The route stays the documented one (OpenAPI), and its latency is measured under the
route's path.

It sits in front of the whole application (``app.main.ServiceApp``), not among its
middleware: FastAPI's and Starlette's layers, the request id, the body guard and the
measure cost a report more of the event loop than the fast path itself. So it does their
part for what it answers: the body bound (anything over ``max_body_bytes`` or without a
bearer header goes to the application, whose guard answers 413 or 401), the request id
(the caller's ``X-Request-ID`` when it looks like one, else a new one, in the answer's
headers, and in the body of a 500) and the latency metric. An acknowledgement is sent as
bytes built once per (stored, ignored) pair.
"""

from __future__ import annotations

import email.message
import functools
import json
import re
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from pydantic import TypeAdapter, ValidationError

from app.api.deps import authenticate, bearer
from app.errors import Unauthorized, error_response
from app.intake import store_reports
from app.logs import request_id_of, with_request_id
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
    """ASGI: the fast path in front of the application (see the module); ``app`` is the
    application's own entry, ``service`` the application (its state and metrics)."""

    def __init__(self, app: ASGIApp, service: Any, max_body_bytes: int) -> None:
        self.app, self.service, self.max_body_bytes = app, service, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        found = (
            PATH.fullmatch(scope["path"])
            if scope["type"] == "http" and scope["method"] == "POST"
            else None
        )
        if found is None or not self._bounded(scope):
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        body, more = await _body(receive, self.max_body_bytes)
        replay = _replaying(body, more == "disconnected", receive)
        try:
            vehicle = await _vehicle(self.service, scope)
        except Exception:  # noqa: BLE001 - the application meets it again and answers it
            vehicle = None
        if vehicle is None or vehicle.vehicle_id != found.group(1) or more or not _json(scope):
            await self.app(scope, replay, send)
            return
        try:
            parsed = BODY.validate_json(body)
        except ValidationError:
            await self.app(scope, replay, send)  # the route words the refusal
            return
        reports = parsed.reports if isinstance(parsed, ReportBatch) else [parsed]
        state = self.service.state
        request_id = request_id_of(scope["headers"])
        try:
            ack = await store_reports(state.report_writer, state.metrics, vehicle, reports)
        except Exception as exc:  # noqa: BLE001 - answered as the route's failures are
            status = await _send_error(error_response(exc, request_id), scope, send, request_id)
        else:
            status, body = 200, _ack_bytes(ack.stored, ack.ignored)
            await send(_ack_start(body, request_id))
            await send({"type": "http.response.body", "body": body})
        state.metrics.requests.labels("POST", ROUTE_PATH, str(status)).observe(
            time.perf_counter() - started
        )

    def _bounded(self, scope: Scope) -> bool:
        """A declared length within the bound and a bearer header: else the application's
        guard answers (413, 401)."""
        length = authorization = None
        for key, value in scope["headers"]:
            if key == b"content-length":
                length = value
            elif key == b"authorization":
                authorization = value
        return (
            length is not None
            and length.isdigit()
            and int(length) <= self.max_body_bytes
            and authorization is not None
            and authorization.startswith(b"Bearer ")
        )


def _ack_start(body: bytes, request_id: str) -> Message:
    """The acknowledgement's head, as the route answers it (``ReportAck`` as JSON)."""
    return {
        "type": "http.response.start",
        "status": 200,
        "headers": [
            (b"content-length", str(len(body)).encode()),
            (b"content-type", b"application/json"),
            (b"x-request-id", request_id.encode()),
        ],
    }


@functools.lru_cache(maxsize=256)
def _ack_bytes(stored: int, ignored: int) -> bytes:
    return json.dumps({"stored": stored, "ignored": ignored}, separators=(",", ":")).encode()


async def _send_error(response: Any, scope: Scope, send: Send, request_id: str) -> int:
    """An error answer with the request id in its headers; its status."""
    status = response.status_code

    async def with_id(message: Message) -> None:
        if message["type"] == "http.response.start":
            message["headers"] = with_request_id(message.get("headers", []), request_id)
        await send(message)

    await response(scope, _never, with_id)
    return int(status)


async def _never() -> Message:
    return {"type": "http.disconnect"}


async def _body(receive: Receive, max_bytes: int) -> tuple[bytes, str]:
    """The request's body and ``""``, or what it read and why it stopped (``disconnected``,
    ``over`` ``max_bytes``): the application then answers as it does (its guard counts
    the body again)."""
    chunks: list[bytes] = []
    size = 0
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return b"".join(chunks), "disconnected"
        chunk = message.get("body", b"")
        chunks.append(chunk)
        size += len(chunk)
        if size > max_bytes:
            return b"".join(chunks), "over"
        if not message.get("more_body", False):
            return b"".join(chunks), ""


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


async def _vehicle(service: Any, scope: Scope) -> VehicleRecord | None:
    """The vehicle of the request's bearer credential, None for anything else."""
    sp = getattr(service.state, "planner", None)
    if sp is None:
        return None
    header = next((v for k, v in scope["headers"] if k == b"authorization"), None)
    try:
        token = bearer(None if header is None else header.decode("latin-1"))
    except Unauthorized:
        return None
    return await authenticate(sp, token)
