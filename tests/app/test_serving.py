"""The service process as uvicorn runs it: a request head that never ends is cut off."""

import socket
from urllib.parse import urlparse

import httpx
import pytest

from sim_client.embedded import embedded_server

pytestmark = pytest.mark.slow  # a server in a subprocess


def test_a_request_head_that_never_ends_is_cut_off() -> None:
    with embedded_server(environment={"CCC_HEAD_TIMEOUT_S": "0.5"}) as server:
        address = urlparse(server.url)
        stalled = [socket.create_connection((address.hostname, address.port)) for _ in range(20)]
        for sock in stalled:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # the head goes on ...
        for sock in stalled:  # the server's deadline passes (its own clock, 0.5 s) ...
            sock.settimeout(5.0)
            assert sock.recv(100) == b""  # ... and it has closed the connection
            sock.close()
        assert httpx.get(f"{server.url}/healthz", timeout=5.0).json() == {"status": "ok"}
