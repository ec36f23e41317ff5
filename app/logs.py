"""Logging: one JSON object per line with the request id, credentials never written.

* ``RequestIdMiddleware`` (pure ASGI, the outermost layer) gives every HTTP request and
  WebSocket its id, the caller's ``X-Request-ID`` when it looks like one, else a new one,
  passes it on in the request's headers (the measuring middleware of ``app.main`` keeps
  it and answers it as ``X-Request-ID``) and in a context variable that every log record
  of the request reads, uvicorn's access line included.
* ``Redact`` (a filter on every handler) replaces the value of ``credential=``, ``token=``
  and any ``Bearer`` value by ``***``: the stream's ``?credential=...`` never reaches a log.
* ``serve(host, port, workers)``: uvicorn with these, in JSON or as text lines.

The service runs one worker per process (``serve`` refuses more; so does ``create_app``
when ``WEB_CONCURRENCY`` asks uvicorn for more): its Prometheus metrics live in the
process, so scale out by replicas, each scraped at its own ``/metrics`` (docs/service.md).
"""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
import time
from collections.abc import Iterable
from contextvars import ContextVar
from pathlib import Path
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send

REQUEST_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")
"""A caller's own X-Request-ID is kept when it looks like an id; else a new one is made."""
request_id_var: ContextVar[str | None] = ContextVar("request_id", default=None)
SECRETS = re.compile(r"(?i)((?:credential|token|access_token)=)[^&\s\"']+|(bearer\s+)[^\s\"',]+")
"""Query parameters and header values that hold a secret."""


def redact(text: str) -> str:
    """``text`` with every credential value replaced by ``***``."""
    return SECRETS.sub(lambda m: f"{m.group(1) or m.group(2)}***", text)


class Redact(logging.Filter):
    """Credentials out of a record's message and arguments, before any formatter."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {
                k: redact(v) if isinstance(v, str) else v for k, v in record.args.items()
            }
        return True


class RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time, level, logger, message, request id, and for
    uvicorn's access line the method, path (redacted), status and client."""

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
            "request_id": getattr(record, "request_id", None),
        }
        if (
            record.name == "uvicorn.access"
            and isinstance(record.args, tuple)
            and len(record.args) == 5
        ):
            client, method, path, _, status = record.args
            entry |= {
                "client": client,
                "method": method,
                "path": redact(str(path)),
                "status": status,
            }
        if record.exc_info:
            entry["exception"] = redact(self.formatException(record.exc_info))
        return json.dumps(entry, default=str)


class TextFormatter(logging.Formatter):
    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        record.request_id = getattr(record, "request_id", None) or "-"
        return redact(super().format(record))


def log_config(fmt: str = "json", level: str = "INFO") -> dict[str, Any]:
    """The ``logging.config`` dictionary of the service (uvicorn's ``log_config``)."""
    formatter = {"()": JsonFormatter} if fmt == "json" else {"()": TextFormatter}
    handler = {
        "class": "logging.StreamHandler",
        "formatter": "service",
        "filters": ["redact", "request_id"],
        "stream": "ext://sys.stderr",
    }
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "filters": {"redact": {"()": Redact}, "request_id": {"()": RequestIdFilter}},
        "formatters": {"service": formatter},
        "handlers": {"service": handler},
        "loggers": {
            name: {"handlers": ["service"], "level": level, "propagate": False}
            for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "app")
        },
    }


def protect_uvicorn_loggers() -> None:
    """Redaction and request ids on uvicorn's and the app's handlers however the service
    was started (``uvicorn --factory app.main:create_app`` keeps uvicorn's own format)."""
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "app"):
        for handler in logging.getLogger(name).handlers:
            if not any(isinstance(f, Redact) for f in handler.filters):
                handler.addFilter(Redact())
                handler.addFilter(RequestIdFilter())


def request_id_of(headers: Iterable[tuple[bytes, bytes]]) -> str:
    """The request's id: the caller's ``X-Request-ID`` when it looks like an id, else a
    new one."""
    given = next((v for k, v in headers if k == b"x-request-id"), b"").decode("latin-1")
    return given if REQUEST_ID.fullmatch(given) else secrets.token_hex(8)


def with_request_id(
    headers: Iterable[tuple[bytes, bytes]], request_id: str
) -> list[tuple[bytes, bytes]]:
    """An answer's headers with ``X-Request-ID`` set to ``request_id`` (and only once)."""
    return [
        *((k, v) for k, v in headers if k != b"x-request-id"),
        (b"x-request-id", request_id.encode()),
    ]


class RequestIdMiddleware:
    """The request's id: the caller's ``X-Request-ID`` when it looks like an id, else a new
    one; set in the headers the app reads and in ``request_id_var`` for the logs."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        request_id = request_id_of(scope["headers"])
        headers = [(k, v) for k, v in scope["headers"] if k != b"x-request-id"]
        scope = {**scope, "headers": [*headers, (b"x-request-id", request_id.encode())]}
        token = request_id_var.set(request_id)
        try:
            await self.app(scope, receive, send)
        finally:
            request_id_var.reset(token)


def check_single_worker(workers: int | None = None) -> None:
    """One worker per process (see the module's docstring)."""
    count = workers if workers is not None else int(os.environ.get("WEB_CONCURRENCY", "1") or 1)
    if count != 1:
        raise SystemExit(
            f"error: {count} workers asked; the service runs one worker per process (its "
            "metrics live in the process): run replicas instead, each on its own port and "
            "/metrics, behind the load balancer (docs/service.md)"
        )


def serve(
    host: str, port: int, workers: int = 1, fmt: str = "json", replicas: int = 1, **limits: int
) -> None:
    """uvicorn on ``app.main:create_app`` with the service's logging and ``limits``
    (``limit_concurrency``, ``timeout_keep_alive``, ``ws_max_size``) and a deadline on
    request heads (``app.serving.HeadTimeoutProtocol``); ``replicas`` above 1: that many
    processes behind a balancer on ``port`` (``app.cluster``, their logs in
    ``CCC_REPLICA_LOG_DIR``)."""
    import uvicorn

    check_single_worker(workers)
    if replicas > 1:
        from app.cluster import serve_replicas

        serve_replicas(replicas, host, port, Path(os.environ.get("CCC_REPLICA_LOG_DIR", ".")))
        return
    uvicorn.run(
        "app.main:create_app",
        factory=True,
        host=host,
        port=port,
        log_config=log_config(fmt),
        http="app.serving:HeadTimeoutProtocol",
        **limits,  # type: ignore[arg-type]
    )


def database_for_log(url: str) -> str:
    """A database URL without its password."""
    return re.sub(r"(//[^:/@]+):[^@]*@", r"\1:***@", url)


def startup_line(settings: Any, scenario_name: str, placeholder: str) -> tuple[int, str]:
    """(level, text) of the line the service logs when it starts: the database, the
    scenario, and a warning when the operator or auditor token is a placeholder (the
    development defaults, docs/service.md)."""
    text = (
        f"Social Planner starting: environment {settings.environment}, database "
        f"{database_for_log(settings.database_url)}, scenario {scenario_name} "
        f"({settings.scenario_path}), one worker"
    )
    placeholders = [
        name
        for name in ("operator_token", "auditor_token")
        if getattr(settings, name).get_secret_value().startswith(placeholder)
    ]
    if placeholders:
        names = ", ".join(f"CCC_{n.upper()}" for n in placeholders)
        return logging.WARNING, (
            f"{text}; WARNING: development placeholder tokens in use ({names}): anyone who "
            "reads the docs can act as operator or auditor; set real tokens before the "
            "service is reachable by others"
        )
    return logging.INFO, text
