"""An in-process service for the runs through it: the SDK's clients share the TestClient
(an ``httpx.Client``) with it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from sim_client.runner import Service

OPERATOR_TOKEN = "operator-token-of-the-in-process-service"
AUDITOR_TOKEN = "auditor-token-of-the-in-process-service-"


@contextmanager
def in_process_service(directory: Path) -> Iterator[Service]:
    """A service on a fresh SQLite file in ``directory``, for the ``with`` block."""
    settings = Settings(
        environment="test",
        database_url=f"sqlite:///{directory / 'sp.sqlite3'}",
        operator_token=OPERATOR_TOKEN,
        auditor_token=AUDITOR_TOKEN,
        warm_up_on_start=False,
    )
    with TestClient(create_app(settings)) as test_client:
        yield Service.connect("http://testserver", OPERATOR_TOKEN, AUDITOR_TOKEN, http=test_client)
