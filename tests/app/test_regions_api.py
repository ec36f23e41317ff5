"""The regions as the operator declares them (``PUT /v1/config``, checked: 422 naming what
cannot be) and as auditors read them (``GET /v1/regions``, ``GET /v1/regions/{id}/costs``,
paged; 404 for a region unknown, 422 for a bad page)."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from registry import Mover, RegionCost
from tests.app.conftest import AUDITOR, OPERATOR

REGIONS = {
    "regions": [
        {"region_id": "west", "road": "A1", "x_start_m": 0.0, "x_end_m": 1000.0},
        {"region_id": "east", "road": "A1", "x_start_m": 1000.0},
    ],
    "contiguous": ["A1"],
    "road": "A1",
}


def _put(client: TestClient, regions: dict[str, Any]) -> Any:
    return client.put("/v1/config", json={"regions": regions}, headers=OPERATOR)


@pytest.mark.parametrize(
    ("regions", "message"),
    [
        (
            {
                "regions": [
                    {"region_id": "a", "x_start_m": 0.0, "x_end_m": 150.0},
                    {"region_id": "b", "x_start_m": 100.0},
                ]
            },
            "regions 'a' and 'b' overlap on road 'main'",
        ),
        (
            {
                "regions": [
                    {"region_id": "a", "x_start_m": 0.0, "x_end_m": 100.0},
                    {"region_id": "b", "x_start_m": 120.0},
                ],
                "contiguous": ["main"],
            },
            "no region holds [100, 120)",
        ),
        ({"regions": [{"region_id": "default", "x_start_m": 0.0}]}, "the id is taken"),
        ({"regions": [{"region_id": "a", "x_start_m": 5.0, "x_end_m": 5.0}]}, "below x_end_m"),
        ({"regions": [{"region_id": "a b", "x_start_m": 0.0}]}, "region_id"),
        ({"regions": [{"region_id": "a", "x_start_m": "0"}]}, "x_start_m"),
    ],
)
def test_regions_that_cannot_be_are_refused_with_a_reason(
    client: TestClient, regions: dict[str, Any], message: str
) -> None:
    r = _put(client, regions)
    assert r.status_code == 422, r.text
    assert message in r.text
    assert client.get("/v1/regions", headers=AUDITOR).json()["items"] == [
        {
            "region_id": "default",
            "road": None,
            "x_start_m": None,
            "x_end_m": None,
            "global_cost": None,
            "closed_instants": 0,
        }
    ]


def test_the_regions_declared_are_listed_with_where_their_c_stands(client: TestClient) -> None:
    assert _put(client, REGIONS).status_code == 200
    assert client.get("/v1/config", headers=AUDITOR).json()["values"]["regions"] == REGIONS
    planner = client.app.state.planner  # type: ignore[attr-defined]
    rows = [
        RegionCost("west", n, 0.1 * n, 0.01 * (n - 1), 0.01 * n, [Mover("h1", "m1", 0.5)], "m1")
        for n in range(1, 6)
    ]
    with planner.registry.engine.begin() as conn:
        planner.registry.regions.appending(rows, []).run(conn)
    found = client.get("/v1/regions", headers=AUDITOR).json()
    assert found["next_after"] is None
    listed = {r["region_id"]: r for r in found["items"]}
    assert list(listed) == ["default", "west", "east"]
    assert listed["west"] == {
        "region_id": "west",
        "road": "A1",
        "x_start_m": 0.0,
        "x_end_m": 1000.0,
        "global_cost": 0.05,
        "closed_instants": 5,
    }
    assert listed["east"]["x_end_m"] is None and listed["east"]["closed_instants"] == 0
    seen, after = [], 0
    while True:
        page = client.get(f"/v1/regions/west/costs?after={after}&limit=2", headers=AUDITOR)
        assert page.status_code == 200, page.text
        seen += page.json()["items"]
        after = page.json()["next_after"]
        if after is None:
            break
    assert [r["seq"] for r in seen] == [1, 2, 3, 4, 5]
    assert seen[0]["movers"] == [{"agent_id": "h1", "maneuver_id": "m1", "compliance": 0.5}]
    assert seen[4]["cost_before"] == 0.04 and seen[4]["cost_after"] == 0.05
    empty = client.get("/v1/regions/east/costs", headers=AUDITOR)
    assert empty.status_code == 200 and empty.json() == {"items": [], "next_after": None}


@pytest.mark.parametrize(
    ("path", "status"),
    [
        ("/v1/regions/nowhere/costs", 404),
        ("/v1/regions/default/costs?limit=0", 422),
        ("/v1/regions/default/costs?after=-1", 422),
        ("/v1/regions/default/costs?limit=many", 422),
        ("/v1/regions/bad%20id/costs", 422),
    ],
)
def test_an_unknown_region_or_a_bad_page_is_refused(
    client: TestClient, path: str, status: int
) -> None:
    r = client.get(path, headers=AUDITOR)
    assert r.status_code == status, r.text
    assert "detail" in r.json()


def test_the_regions_are_the_auditors_and_the_operators_to_read(client: TestClient) -> None:
    assert client.get("/v1/regions").status_code == 401
    assert client.get("/v1/regions", headers=OPERATOR).status_code == 200
