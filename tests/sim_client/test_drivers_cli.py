"""`ccc drivers` and the SDK's reads of the drivers' learned responses, through a service."""

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from app.main import create_app
from sim_client import drivers_cli
from sim_client.cli import cli
from sim_client.sdk import AuditorClient, NotFound, OperatorClient, VehicleClient
from tests.app.conftest import make_settings
from tests.learning_models import learn

OPERATOR = "operator-secret-for-the-tests-0123456789"
AUDITOR = "auditor-secret-for-the-tests-01234567890"


@pytest.fixture
def service(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as http:
        monkeypatch.setattr(
            drivers_cli,
            "auditor_client",
            lambda server, token: AuditorClient(server, token or "", http=http),
        )
        yield http


def _seeded(service: TestClient) -> dict[str, Any]:
    operator = OperatorClient("http://testserver", OPERATOR, http=service)
    issued = {v: operator.register(v, "HDV", proclivity=0.3) for v in ("hdv-1", "hdv-2")}
    registry = service.app.state.planner.registry  # type: ignore[attr-defined]
    learn(registry, "hdv-1", complied=0.9)
    learn(registry, "hdv-2", complied=0.0)  # never, under any cost: stubborn
    return issued


def test_the_sdk_reads_every_model_and_a_driver_its_own(service: TestClient) -> None:
    issued = _seeded(service)
    auditor = AuditorClient("http://testserver", AUDITOR, http=service)
    models = {m.vehicle_id: m for m in auditor.all_driver_models()}
    assert sorted(models) == ["hdv-1", "hdv-2"]
    assert models["hdv-2"].stubborn and not models["hdv-1"].stubborn
    assert [m.vehicle_id for m in auditor.all_driver_models(stubborn=True)] == ["hdv-2"]
    page = auditor.driver_evidence("hdv-1", limit=3)
    assert [e.seq for e in page.items] == [1, 2, 3] and page.next_after == 3
    assert [e.seq for e in auditor.driver_evidence("hdv-1", after=3).items] == [4]
    credential = issued["hdv-1"].credential
    own = VehicleClient("http://testserver", "hdv-1", credential, http=service)
    assert own.model() == models["hdv-1"]
    assert len(own.model_evidence().items) == 4
    with pytest.raises(NotFound, match="no vehicle"):
        auditor.driver_model("nobody")


def test_ccc_drivers_lists_and_shows(service: TestClient) -> None:
    _seeded(service)
    env = {"CCC_AUDITOR_TOKEN": AUDITOR}
    listed = CliRunner().invoke(cli, ["drivers", "list", "--server", "http://testserver"], env=env)
    assert listed.exit_code == 0, listed.output
    lines = listed.output.splitlines()
    assert lines[0].startswith("driver") and len(lines) == 3
    assert "STUBBORN" in lines[2] and "STUBBORN" not in lines[1]
    only = CliRunner().invoke(
        cli, ["drivers", "list", "--server", "http://testserver", "--stubborn"], env=env
    )
    assert only.exit_code == 0 and "hdv-1" not in only.output and "hdv-2" in only.output
    shown = CliRunner().invoke(
        cli, ["drivers", "show", "hdv-2", "--server", "http://testserver", "--evidence"], env=env
    )
    assert shown.exit_code == 0, shown.output
    assert "seed-0: 40 ticks, complied 0.00" in shown.output
    as_json = CliRunner().invoke(
        cli, ["drivers", "show", "hdv-2", "--server", "http://testserver", "--json"], env=env
    )
    assert as_json.exit_code == 0 and '"stubborn": true' in as_json.output


def test_ccc_drivers_refuses_with_one_line(service: TestClient) -> None:
    _seeded(service)
    env = {"CCC_AUDITOR_TOKEN": AUDITOR}
    unknown = CliRunner().invoke(
        cli, ["drivers", "show", "nobody", "--server", "http://testserver"], env=env
    )
    assert unknown.exit_code == 1 and "no vehicle 'nobody'" in unknown.output
    tokenless = CliRunner().invoke(
        cli, ["drivers", "list", "--server", "http://testserver"], env={"CCC_AUDITOR_TOKEN": "x"}
    )
    assert tokenless.exit_code == 1 and "401" in tokenless.output


def test_ccc_drivers_asks_for_a_token_before_it_calls() -> None:
    result = CliRunner().invoke(
        cli, ["drivers", "list", "--server", "http://127.0.0.1:9"], env={"CCC_AUDITOR_TOKEN": ""}
    )
    assert result.exit_code == 1 and "needs the auditor token" in result.output
