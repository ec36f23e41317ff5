"""The stack's own limit: a bare ASGI endpoint served exactly as the SP is (same uvicorn,
same protocols and flags), that answers every state report with a constant ack and does
nothing else (no JSON parsing, no validation, no authentication, no database).

    WebSocket /v1/vehicles/{id}/stream  every text frame -> {"type":"ack","stored":1,"ignored":0}
    POST      /v1/vehicles/{id}/reports the body is read whole -> 200 and the same ack
    GET       /readyz                   200

It is bench code, not part of the product: ``bench/service.py`` runs the same load
against it and against the SP in the same run, and reports the SP's held load over this
one's (``ratio_vs_echo``).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

ACK = '{"type":"ack","stored":1,"ignored":0}'
ACK_BYTES = ACK.encode()
HEADERS = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(ACK_BYTES))]
UVICORN_FLAGS = (
    "--host",
    "127.0.0.1",
    "--log-level",
    "warning",
    "--no-access-log",
    "--limit-concurrency",
    "1000",
    "--timeout-keep-alive",
    "5",
    "--ws-max-size",
    "65536",
    "--http",
    "app.serving:HeadTimeoutProtocol",
)
"""The flags ``sim_client.embedded`` serves the SP with."""


async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
    if scope["type"] == "websocket":
        await _websocket(receive, send)
    elif scope["type"] == "http":
        await _http(scope, receive, send)
    elif scope["type"] == "lifespan":
        while (await receive())["type"] != "lifespan.shutdown":
            await send({"type": "lifespan.startup.complete"})
        await send({"type": "lifespan.shutdown.complete"})


async def _websocket(receive: Any, send: Any) -> None:
    answer = {"type": "websocket.send", "text": ACK}
    while True:
        message = await receive()
        kind = message["type"]
        if kind == "websocket.receive":
            await send(answer)
        elif kind == "websocket.connect":
            await send({"type": "websocket.accept"})
        else:
            return


async def _http(scope: dict[str, Any], receive: Any, send: Any) -> None:
    more = True
    while more:  # the body, read whole as the SP reads it
        message = await receive()
        more = message.get("more_body", False)
    await send({"type": "http.response.start", "status": 200, "headers": HEADERS})
    await send({"type": "http.response.body", "body": ACK_BYTES})


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def echo_server(ready_timeout_s: float = 30.0) -> Iterator[tuple[str, int]]:
    """Serve ``app`` in a uvicorn subprocess; yield (its URL, its pid)."""
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    bench = Path(__file__).resolve().parent
    with tempfile.TemporaryFile() as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--app-dir", str(bench), "echo:app"]
            + [*UVICORN_FLAGS, "--port", str(port)],
            env={**os.environ, "PYTHONPATH": str(bench.parent)},
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            deadline = time.monotonic() + ready_timeout_s
            while True:
                if process.poll() is not None or time.monotonic() > deadline:
                    log.seek(0)
                    raise RuntimeError(f"echo server did not start: {log.read()[-500:]!r}")
                try:
                    if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            yield url, process.pid
        finally:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
