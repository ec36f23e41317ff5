"""An SP service of its own for one run: uvicorn in a subprocess on a temporary SQLite file."""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import httpx


class EmbeddedServiceError(RuntimeError):
    """The embedded service did not start."""


@dataclass(frozen=True)
class Server:
    url: str
    operator_token: str
    auditor_token: str
    pid: int = 0
    """The service process (its resident memory can be read in /proc)."""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def embedded_server(
    ready_timeout_s: float = 120.0,
    database_url: str | None = None,
    environment: dict[str, str] | None = None,
) -> Iterator[Server]:
    """Start the service, wait for /readyz, yield where it listens; stop it afterwards.

    ``database_url`` defaults to a temporary SQLite file; ``environment`` adds settings.
    """
    with tempfile.TemporaryDirectory(prefix="social-planner-") as directory:
        port = _free_port()
        server = Server(
            f"http://127.0.0.1:{port}", secrets.token_urlsafe(24), secrets.token_urlsafe(24)
        )
        env = {
            **os.environ,
            "CCC_ENVIRONMENT": "production",
            "DATABASE_URL": database_url
            or f"sqlite:///{Path(directory) / 'social-planner.sqlite3'}",
            "CCC_OPERATOR_TOKEN": server.operator_token,
            "CCC_AUDITOR_TOKEN": server.auditor_token,
            **(environment or {}),
        }
        log = (Path(directory) / "server.log").open("wb")
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "--factory",
                "app.main:create_app",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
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
            ],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            # not in the terminal's process group: a Ctrl-C reaches the client, which
            # closes its run's period on the service before it stops the service
            start_new_session=True,
        )
        try:
            _wait_ready(server.url, process, Path(directory) / "server.log", ready_timeout_s)
            yield replace(server, pid=process.pid)
        finally:
            process.terminate()
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
            log.close()


def _wait_ready(url: str, process: subprocess.Popen[bytes], log: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            lines = [line for line in log.read_text(errors="replace").splitlines() if line]
            last = lines[-1] if lines else "no output"
            raise EmbeddedServiceError(f"the embedded service exited at start: {last}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise EmbeddedServiceError(f"the embedded service was not ready within {timeout_s:.0f} s")
