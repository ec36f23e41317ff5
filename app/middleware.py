"""An ASGI guard in front of the application: bounded bodies, counted as they stream in,
and no body read for a caller who shows no credential.

A request without ``Content-Length`` (chunked) is bounded the same way: its ``http.request``
chunks are counted, and once they pass ``max_body_bytes`` the guard answers 413 itself and
tells the application the client is gone (whatever the application does then is dropped).
A write to the API (POST, PUT, PATCH, DELETE under ``/v1/``) without a bearer header is
answered 401 before a byte of its body is read.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

WRITES = (b"POST", b"PUT", b"PATCH", b"DELETE")


class RequestGuard:
    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        if scope["method"].encode() in WRITES and scope["path"].startswith("/v1/"):
            authorization = headers.get(b"authorization", b"")
            if not authorization.startswith(b"Bearer ") or not authorization[7:].strip(b" \t"):
                await _answer(send, 401, "a bearer credential is required", bearer=True)
                return
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body_bytes):
            await _answer(send, 413, f"request body over {self.max_body_bytes} bytes")
            return
        received = 0
        refused = False

        async def counted() -> Message:
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    refused = True
                    await _answer(send, 413, f"request body over {self.max_body_bytes} bytes")
                    return {"type": "http.disconnect"}
            return message

        async def guarded(message: Message) -> None:
            if not refused:
                await send(message)

        try:
            await self.app(scope, counted, guarded)
        except Exception:
            if not refused:
                raise  # the application's own failure (once refused, the client is gone)


async def _answer(send: Send, status: int, detail: str, bearer: bool = False) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if bearer:
        headers.append((b"www-authenticate", b"Bearer"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
