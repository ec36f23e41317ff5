"""Logs: JSON lines with the request id, no credential ever written, the startup line."""

import json
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import PlainTextResponse
from starlette.routing import Route
from starlette.testclient import TestClient

from app.logs import (
    JsonFormatter,
    Redact,
    RequestIdFilter,
    RequestIdMiddleware,
    check_single_worker,
    redact,
    request_id_var,
    startup_line,
)
from app.settings import PLACEHOLDER, Settings


def test_credentials_are_redacted() -> None:
    assert redact("GET /v1/vehicles/C/stream?credential=s3cr3t&x=1 HTTP/1.1") == (
        "GET /v1/vehicles/C/stream?credential=***&x=1 HTTP/1.1"
    )
    assert redact("Authorization: Bearer abc.def-123") == "Authorization: Bearer ***"
    assert redact("token=abc") == "token=***" and redact("plain text") == "plain text"


def record(name: str, msg: str, args: tuple[object, ...]) -> logging.LogRecord:
    return logging.LogRecord(name, logging.INFO, __file__, 1, msg, args, None)


def test_an_access_line_is_json_with_the_request_id_and_no_credential() -> None:
    access = record(
        "uvicorn.access",
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", "GET", "/v1/vehicles/C/stream?credential=s3cr3t", "1.1", 101),
    )
    token = request_id_var.set("req-7")
    try:
        for f in (Redact(), RequestIdFilter()):
            f.filter(access)
    finally:
        request_id_var.reset(token)
    line = json.loads(JsonFormatter().format(access))
    assert "s3cr3t" not in json.dumps(line)
    assert line["request_id"] == "req-7" and line["status"] == 101
    assert line["path"] == "/v1/vehicles/C/stream?credential=***"


def test_the_middleware_gives_every_request_an_id() -> None:
    async def echo(request: Request) -> PlainTextResponse:
        return PlainTextResponse(f"{request_id_var.get()} {request.headers['x-request-id']}")

    app = RequestIdMiddleware(Starlette(routes=[Route("/", echo)]))
    with TestClient(app) as client:
        kept = client.get("/", headers={"X-Request-ID": "mine-1"}).text
        made = client.get("/", headers={"X-Request-ID": "not an id!"}).text
    assert kept == "mine-1 mine-1"
    var, header = made.split()
    assert var == header and len(var) == 16


def test_the_startup_line_warns_of_placeholder_tokens(tmp_path: Path) -> None:
    url = "postgresql+psycopg://sp:hunter2@db/sp"
    level, text = startup_line(Settings(database_url=url), "paper", PLACEHOLDER)
    assert level == logging.WARNING and "placeholder tokens" in text
    assert "hunter2" not in text and "sp:***@db/sp" in text and "scenario paper" in text
    level, _ = startup_line(
        Settings(operator_token="o" * 32, auditor_token="a" * 32), "paper", PLACEHOLDER
    )
    assert level == logging.INFO


def test_more_than_one_worker_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(SystemExit, match="one worker per process"):
        check_single_worker(2)
    monkeypatch.setenv("WEB_CONCURRENCY", "3")
    with pytest.raises(SystemExit, match="3 workers"):
        check_single_worker()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.mark.slow
def test_ccc_serve_logs_json_lines_without_credentials(tmp_path: Path) -> None:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CCC_")}
    env["DATABASE_URL"] = f"sqlite:///{tmp_path / 'sp.sqlite3'}"
    log = (tmp_path / "serve.log").open("w")
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from sim_client.cli import main; main()",
            "serve",
            "--port",
            str(port),
        ],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        for _ in range(300):
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        answer = httpx.get(
            f"{base}/v1/vehicles/C/wallet?credential=s3cr3t",
            headers={"Authorization": "Bearer t0psecret"},
        )
        assert answer.status_code == 401
    finally:
        process.terminate()
        process.wait(timeout=15)
        log.close()
    text = (tmp_path / "serve.log").read_text()
    assert "s3cr3t" not in text and "t0psecret" not in text
    lines = [json.loads(line) for line in text.splitlines() if line.strip()]
    assert any("placeholder tokens" in line["message"] for line in lines)
    access = [line for line in lines if line["logger"] == "uvicorn.access"]
    wallet = next(line for line in access if "/wallet" in line["path"])
    assert wallet["request_id"] == answer.headers["x-request-id"]
    assert wallet["path"].endswith("credential=***") and wallet["status"] == 401
