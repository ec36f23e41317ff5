"""A small road for the service tests: C behind the slow vehicle U, and vehicle B."""

from typing import Any

from fastapi.testclient import TestClient

from tests.app.conftest import OPERATOR, register, report


class Road:
    """C behind the slow vehicle U, human driver B in the fast lane, each with its
    credential; ``send`` posts one report and insists that it is stored."""

    def __init__(self, api: TestClient, b_type: str = "HDV", **b_fields: Any) -> None:
        self.api = api
        self.auth = {
            "C": register(api, "C", "CAV", desired_speed_mps=30.0),
            "U": register(api, "U", "obstacle"),
            "B": register(api, "B", b_type, **b_fields),
        }

    def send(self, vid: str, t: float, x: float, y: float, v: float, a: float = 0.0) -> None:
        body = report(t, x, y, v) | {"acceleration_mps2": a}
        r = self.api.post(f"/v1/vehicles/{vid}/reports", json=body, headers=self.auth[vid])
        assert r.status_code == 200 and r.json()["stored"] == 1, r.text

    def start(self, period_id: str | None = None) -> Any:
        body: dict[str, Any] = {"maneuver_id": "m1", "obstacle_id": "U"}
        if period_id is not None:
            body["period_id"] = period_id
        return self.api.post("/v1/maneuvers", json=body, headers=self.auth["C"])

    def tick(self, t: float) -> Any:
        return self.api.post("/v1/maneuvers/m1/ticks", json={"time_s": t}, headers=self.auth["C"])

    def fund_and_open(self, tolls: dict[str, int]) -> None:
        for vid in tolls:
            r = self.api.post(
                f"/v1/wallets/{vid}/top-ups",
                json={"transfer_id": f"t-{vid}", "amount_tokens": 100},
                headers=OPERATOR,
            )
            assert r.status_code in (200, 201), r.text
        r = self.api.post(
            "/v1/periods",
            json={"period_id": "p1", "cav_id": "C", "tolls_tokens": tolls},
            headers=OPERATOR,
        )
        assert r.status_code in (200, 201), r.text
