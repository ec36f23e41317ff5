"""An application on a fresh SQLite file, with an operator, an auditor and a few vehicles."""

import functools
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from db.schema import upgrade_to_head

OPERATOR = {"Authorization": "Bearer operator-secret-for-the-tests-0123456789"}
AUDITOR = {"Authorization": "Bearer auditor-secret-for-the-tests-01234567890"}


@functools.cache
def migrated_template() -> Path:
    """An SQLite file at the newest migration, made once per test process."""
    folder = Path(tempfile.mkdtemp(prefix="sp-template-"))
    path = folder / "template.sqlite3"
    upgrade_to_head(f"sqlite:///{path}")
    return path


def make_settings(db: Path, **changes: object) -> Settings:
    """Settings for a service on the SQLite file ``db`` (a copy of a migrated template
    when it does not exist yet, so that a test does not pay for every migration, nor for
    Alembic's look at the head on each start), or on the ``database_url`` given (migrated
    on start)."""
    if not db.exists():
        db.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(migrated_template(), db)
    values: dict[str, object] = dict(
        environment="test",
        database_url=f"sqlite:///{db}",
        operator_token="operator-secret-for-the-tests-0123456789",
        auditor_token="auditor-secret-for-the-tests-01234567890",
        warm_up_on_start=False,
        migrate_on_start="database_url" in changes,  # the template is at head already
    )
    values.update(changes)
    return Settings(**values)  # type: ignore[arg-type]


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as test_client:
        yield test_client


def register(
    client: TestClient, station_id: str, station_type: str = "HDV", **fields: object
) -> dict[str, str]:
    """The station's authorization header."""
    issued = register_station(client, station_id, station_type, **fields)
    return {"Authorization": f"Bearer {issued['credential']}"}


def register_station(
    client: TestClient, station_id: str, station_type: str = "HDV", **fields: object
) -> dict[str, Any]:
    """The registration's answer: the credential and the report key."""
    r = client.post(
        "/v1/vehicles",
        json={"station_id": station_id, "station_type": station_type, **fields},
        headers=OPERATOR,
    )
    assert r.status_code == 201, r.text
    answer: dict[str, Any] = r.json()
    return answer


def register_rsu(client: TestClient, station_id: str = "rsu-1", **fields: object) -> dict[str, str]:
    """A roadside unit at x = 500 m beside the road, seeing 1 km around it."""
    place = {"position": {"x_m": 500.0, "y_m": -6.0}, "sensor_range_m": 1000.0}
    return register(client, station_id, "RSU", **(place | fields))


def report(t: float = 0.0, x: float = 0.0, y: float = 4.0, v: float = 25.0) -> dict[str, object]:
    return {
        "generation_time_s": t,
        "position": {"x_m": x, "y_m": y},
        "heading_rad": 0.0,
        "speed_mps": v,
    }
