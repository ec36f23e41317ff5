"""The drivers' learned responses through the API: learned at a maneuver's end when the
configuration says so, read by the operator and the auditors, each driver its own only,
kept across a restart, never settable."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from sim.scenario import Scenario
from tests.app.conftest import make_settings, register
from tests.app.paper_api import AUDITOR, OPERATOR, drive, report_all, setup_paper, world_of


def _play_paper(client: TestClient, paper: Scenario, mode: str | None) -> dict[str, dict[str, str]]:
    if mode is not None:
        r = client.put("/v1/config", json={"learning": {"mode": mode}}, headers=OPERATOR)
        assert r.status_code == 200, r.text
    tokens = setup_paper(client, paper)
    world = world_of(paper)
    report_all(client, tokens, world)
    r = client.post(
        "/v1/maneuvers",
        json={"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"},
        headers=tokens["C"],
    )
    assert r.status_code == 201, r.text
    last = drive(client, tokens, world, paper.maneuver.sampling_period_s)
    assert last is not None and last["phase"] == "completed"
    return tokens


@pytest.mark.slow  # the paper's maneuver through the API
def test_a_maneuver_teaches_the_sp_its_drivers_and_who_reads_what(
    tmp_path: Path, paper: Scenario
) -> None:
    db = tmp_path / "sp.sqlite3"
    with TestClient(create_app(make_settings(db))) as client:
        tokens = _play_paper(client, paper, "learn")
        page = client.get("/v1/drivers/models", headers=AUDITOR)
        assert page.status_code == 200, page.text
        models = {m["vehicle_id"]: m for m in page.json()["items"]}
        assert sorted(models) == ["1", "4"]  # the human drivers, not the CAVs
        four = models["4"]
        assert four["maneuvers"] == 1 and four["ticks"] > 10 and four["version"] == 1
        assert four["prior"]["proclivity"] == 0.3 and four["prior"]["w_c"] == 0.5
        assert not four["stubborn"]  # one maneuver: no verdict
        evidence = client.get("/v1/drivers/4/evidence", headers=OPERATOR).json()["items"]
        assert [e["maneuver_id"] for e in evidence] == ["m1"]
        assert evidence[0]["ticks"] == four["ticks"] == len(evidence[0]["compliance"])
        # a driver reads its own, and only its own
        own = client.get("/v1/vehicles/4/model", headers=tokens["4"])
        assert own.status_code == 200 and own.json() == four
        assert client.get("/v1/vehicles/4/model/evidence", headers=tokens["4"]).status_code == 200
        other = client.get("/v1/vehicles/4/model", headers=tokens["1"])
        assert other.status_code == 403
        for path in ("/v1/drivers/models", "/v1/drivers/4/model", "/v1/drivers/4/evidence"):
            refused = client.get(path, headers=tokens["4"])
            assert refused.status_code == 403, path
            assert "scope" in refused.json()["detail"]
            assert client.get(path).status_code == 401
        # nobody sets a model
        assert client.put("/v1/drivers/4/model", json=four, headers=OPERATOR).status_code == 405
        assert client.post("/v1/drivers/4/model", json=four, headers=OPERATOR).status_code == 405
    with TestClient(create_app(make_settings(db))) as client:  # a restart keeps it
        again = client.get("/v1/drivers/4/model", headers=AUDITOR)
        assert again.status_code == 200 and again.json() == four


@pytest.mark.slow
def test_nothing_is_learned_with_learning_off(tmp_path: Path, paper: Scenario) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        _play_paper(client, paper, None)  # the default: off, the paper
        assert client.get("/v1/drivers/models", headers=AUDITOR).json()["items"] == []
        missing = client.get("/v1/drivers/4/model", headers=AUDITOR)
        assert missing.status_code == 404
        assert "ended no maneuver" in missing.json()["detail"]


@pytest.mark.parametrize(
    ("path", "status", "reason"),
    [
        ("/v1/drivers/nobody/model", 404, "no vehicle"),
        ("/v1/drivers/cav-1/model", 404, "only human drivers"),
        ("/v1/drivers/hdv-1/model", 404, "ended no maneuver"),
        ("/v1/drivers/hdv-1/evidence", 404, "ended no maneuver"),
        ("/v1/drivers/models?limit=0", 422, "limit"),
        ("/v1/drivers/models?after=bad%20id", 422, "after"),
        ("/v1/drivers/hdv-1/evidence?after=-1", 422, "after"),
    ],
)
def test_bad_reads_get_a_reason(client: TestClient, path: str, status: int, reason: str) -> None:
    register(client, "hdv-1")
    register(client, "cav-1", "CAV")
    r = client.get(path, headers=AUDITOR)
    assert r.status_code == status, r.text
    assert reason in r.text


@pytest.mark.parametrize(
    "learning",
    [{"mode": "always"}, {"stubborn_toll": "refund"}, {"min_success": 1.5}, {"weights": 1}],
)
def test_a_learning_configuration_out_of_range_is_refused(
    client: TestClient, learning: dict[str, object]
) -> None:
    r = client.put("/v1/config", json={"learning": learning}, headers=OPERATOR)
    assert r.status_code == 422, r.text


def _database_down(*args: object, **kwargs: object) -> None:
    from db.errors import Unavailable

    raise Unavailable("database unavailable: connection refused")


@pytest.mark.slow
def test_a_maneuver_whose_learning_failed_is_learned_at_the_next_round(
    tmp_path: Path, paper: Scenario, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The database gone when the maneuver ends: the tick is answered, nothing is learned;
    the next housekeeping round learns from the stored ticks."""
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        store = client.app.state.planner.registry.responses  # type: ignore[attr-defined]
        real = store.learn
        monkeypatch.setattr(store, "learn", _database_down)
        _play_paper(client, paper, "learn")
        assert client.get("/v1/drivers/models", headers=AUDITOR).json()["items"] == []
        monkeypatch.setattr(store, "learn", real)
        client.app.state.housekeeping.run_once()  # type: ignore[attr-defined]
        models = client.get("/v1/drivers/models", headers=AUDITOR).json()["items"]
        assert sorted(m["vehicle_id"] for m in models) == ["1", "4"]
        client.app.state.housekeeping.run_once()  # type: ignore[attr-defined]
        again = client.get("/v1/drivers/4/model", headers=AUDITOR).json()
        assert again["version"] == 1  # learned once
