"""Every endpoint against every kind of caller: own vehicle, another vehicle, operator,
auditor, no credential, a wrong credential."""

import itertools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.api import auditor, operator, stream, vehicle
from app.main import create_app
from ledger.checkpoints import generate_signing_key
from registry import Verdicts
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report

CALLERS = ("own", "other", "operator", "auditor", "none", "bad")
fresh = itertools.count()


def new_id(prefix: str) -> str:
    """An id no fixture uses ("p1" is the world's period; under xdist the count starts
    again in every worker, in another order)."""
    return f"new-{prefix}{next(fresh)}"


# (method, path, body factory, owner, expected status per caller)
VEHICLE_ONLY = dict(own=200, other=403, operator=403, auditor=403, none=401, bad=401)
OPERATOR_ONLY = dict(own=403, other=403, operator=201, auditor=403, none=401, bad=401)
AUDIT = dict(own=403, other=403, operator=200, auditor=200, none=401, bad=401)
Body = Callable[[], Any] | None
UNSIGNED = {
    "block": 1,
    "block_hash": "0" * 64,
    "last_seq": 0,
    "sealed_at_us": 0,
    "signed_at_us": 0,
    "public_key": "0" * 64,
    "signature": "0" * 128,
    "version": 1,
}
"""A checkpoint whose signature does not verify: verification answers 200, not clean."""

ENDPOINTS: list[tuple[str, str, Body, str, dict[str, int]]] = [
    (
        "POST",
        "/v1/vehicles",
        lambda: {"station_id": new_id("v"), "station_type": "HDV"},
        "h1",
        OPERATOR_ONLY,
    ),
    ("POST", "/v1/vehicles/x1/credentials", None, "h1", OPERATOR_ONLY),
    (
        "PUT",
        "/v1/vehicles/x1",
        lambda: {"proclivity": 0.4},
        "h1",
        {**OPERATOR_ONLY, "operator": 200},
    ),
    (
        "POST",
        "/v1/wallets/h1/top-ups",
        lambda: {"transfer_id": new_id("t"), "amount_tokens": 5},
        "h1",
        OPERATOR_ONLY,
    ),
    (
        "POST",
        "/v1/periods",
        lambda: {"period_id": new_id("p"), "cav_id": "c1", "tolls_tokens": {"h1": 1}},
        "h1",
        OPERATOR_ONLY,
    ),
    (
        "PUT",
        "/v1/config",
        lambda: {"compliance": {"e_max": 0.3}},
        "h1",
        {**OPERATOR_ONLY, "operator": 200},
    ),
    ("POST", "/v1/vehicles/h1/reports", lambda: report(0.5), "h1", VEHICLE_ONLY),
    ("GET", "/v1/vehicles/h1/advice/m1", None, "h1", VEHICLE_ONLY),
    ("GET", "/v1/vehicles/h1/advice/m1/events", None, "h1", VEHICLE_ONLY),
    ("GET", "/v1/vehicles/h1/wallet", None, "h1", VEHICLE_ONLY),
    ("GET", "/v1/vehicles/h1/maneuvers", None, "h1", VEHICLE_ONLY),
    ("DELETE", "/v1/vehicles/x1/reports", None, "h1", {**OPERATOR_ONLY, "operator": 200}),
    ("POST", "/v1/maneuvers/m1/abort", None, "c1", {**OPERATOR_ONLY, "operator": 200}),
    (
        "POST",
        "/v1/maneuvers",
        lambda: {"maneuver_id": new_id("m"), "obstacle_id": "u1"},
        "c1",
        {**VEHICLE_ONLY, "own": 201},
    ),
    ("POST", "/v1/maneuvers/m1/ticks", lambda: {"time_s": 0.0}, "c1", VEHICLE_ONLY),
    ("GET", "/v1/config", None, "h1", AUDIT),
    ("GET", "/v1/regions", None, "h1", AUDIT),
    ("GET", "/v1/regions/default/costs", None, "h1", AUDIT),
    ("GET", "/v1/vehicles/h1", None, "h1", AUDIT),
    ("GET", "/v1/wallets/h1", None, "h1", AUDIT),
    ("GET", "/v1/periods/p1", None, "h1", AUDIT),
    ("GET", "/v1/wallets/h1/entries", None, "h1", AUDIT),
    ("GET", "/v1/periods/p1/assessments", None, "h1", AUDIT),
    ("GET", "/v1/periods/p1/transfers", None, "h1", AUDIT),
    ("GET", "/v1/periods/p1/controller", None, "h1", AUDIT),
    ("GET", "/v1/maneuvers/m1", None, "c1", AUDIT),
    ("GET", "/v1/maneuvers/m1/ticks", None, "c1", AUDIT),
    ("GET", "/v1/ledger/verify", None, "h1", AUDIT),
    (
        "POST",
        "/v1/ledger/verify",
        lambda: {"checkpoints": [UNSIGNED], "trusted_keys": ["0" * 64]},
        "h1",
        AUDIT,
    ),
    ("GET", "/v1/ledger/checkpoint", None, "h1", AUDIT),
    ("GET", "/v1/ledger/public-key", None, "h1", AUDIT),
    ("GET", "/v1/wallets/h1/history", None, "h1", AUDIT),
    (
        "POST",
        "/v1/transfers/batch",
        lambda: {
            "transfers": [
                {
                    "id": new_id("t"),
                    "kind": "single",
                    "debit_account": "issuance",
                    "credit_account": "wallet:h1",
                    "amount_tokens": 1,
                }
            ]
        },
        "h1",
        OPERATOR_ONLY,
    ),
    ("POST", "/v1/periods/p2/close", None, "h1", {**OPERATOR_ONLY, "operator": 200}),
    ("GET", "/v1/observers", None, "h1", AUDIT),
    ("GET", "/v1/observers/c1", None, "c1", AUDIT),
    ("POST", "/v1/observers/c1/restore", None, "c1", {**OPERATOR_ONLY, "operator": 200}),
]


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    """The service, with room for a second maneuver of the same CAV."""
    settings = make_settings(
        tmp_path / "sp.sqlite3",
        max_active_maneuvers_per_cav=5,
        ledger_signing_key=generate_signing_key(),
    )
    with TestClient(create_app(settings)) as test_client:
        yield test_client


@pytest.fixture
def world(client: TestClient) -> dict[str, dict[str, str]]:
    return build_world(client)


def build_world(client: TestClient) -> dict[str, dict[str, str]]:
    """c1 ticking maneuver m1 in period p1 with h1 behind it; p2 open; c1 an observer."""
    tokens = {
        "c1": register(client, "c1", "CAV", desired_speed_mps=30.0),
        "h1": register(client, "h1", "HDV", proclivity=0.5),
        "u1": register(client, "u1", "obstacle"),
    }
    register(client, "x1", "CAV")
    for vid, state in (
        ("c1", report(0.0, 30.0, 0.0, 23.0)),
        ("u1", report(0.0, 80.0, 0.0, 22.0)),
        ("h1", report(0.0, 20.0, 4.0, 26.0)),
    ):
        assert (
            client.post(f"/v1/vehicles/{vid}/reports", json=state, headers=tokens[vid]).status_code
            == 200
        )
    client.post(
        "/v1/wallets/h1/top-ups",
        json={"transfer_id": "seed", "amount_tokens": 100},
        headers=OPERATOR,
    )
    for period in ("p1", "p2"):
        client.post(
            "/v1/periods",
            json={"period_id": period, "cav_id": "c1", "tolls_tokens": {"h1": 10}},
            headers=OPERATOR,
        )
    client.app.state.planner.registry.observers.add({"c1": Verdicts(agreed=1)})  # type: ignore[attr-defined]
    r = client.post(
        "/v1/maneuvers",
        json={"maneuver_id": "m1", "obstacle_id": "u1", "period_id": "p1"},
        headers=tokens["c1"],
    )
    assert r.status_code == 201, r.text
    assert (
        client.post(
            "/v1/maneuvers/m1/ticks", json={"time_s": 0.0}, headers=tokens["c1"]
        ).status_code
        == 200
    )
    return tokens


def headers_for(caller: str, owner: str, tokens: dict[str, dict[str, str]]) -> dict[str, str]:
    if caller == "own":
        return tokens[owner]
    if caller == "other":
        return tokens["c1" if owner == "h1" else "h1"]
    return {
        "operator": OPERATOR,
        "auditor": AUDITOR,
        "none": {},
        "bad": {"Authorization": "Bearer not-a-credential"},
    }[caller]


@pytest.mark.parametrize(
    ("method", "path", "body", "owner", "expected"),
    ENDPOINTS,
    ids=[f"{m} {p}" for m, p, *_ in ENDPOINTS],
)
def test_authorization_matrix(
    client: TestClient,
    world: dict[str, dict[str, str]],
    method: str,
    path: str,
    body: Body,
    owner: str,
    expected: dict[str, int],
) -> None:
    got = {}
    if path.endswith("/events"):  # an event stream closes once its maneuver has ended
        assert client.post("/v1/maneuvers/m1/abort", headers=OPERATOR).status_code == 200
    for caller in CALLERS:
        response = client.request(
            method,
            path,
            json=None if body is None else body(),
            headers=headers_for(caller, owner, world),
        )
        got[caller] = response.status_code
    assert got == expected


def test_every_route_is_in_the_matrix() -> None:
    routes = {
        (m, r.path)
        for router in (operator.router, vehicle.router, auditor.router, stream.router)
        for r in router.routes
        for m in getattr(r, "methods", None) or ()
    }
    covered = {
        (
            m,
            p.replace("h1", "{station_id}")
            .replace("x1", "{station_id}")
            .replace("m1", "{maneuver_id}")
            .replace("p1", "{period_id}")
            .replace("p2", "{period_id}")
            .replace("regions/default", "regions/{region_id}"),
        )
        for m, p, *_ in ENDPOINTS
    }
    assert routes and routes - covered == set()
