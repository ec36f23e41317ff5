"""A small client of the Social Planner's HTTP API.

>>> client = SPClient("http://127.0.0.1:8000", operator_token="...", auditor_token="...")
>>> credential = client.register("hdv-4", "HDV", proclivity=0.3)          # doctest: +SKIP

Pass ``transport=httpx.ASGITransport(app)`` (or a ``MockTransport``) to run it against an
application in the same process.
"""

from __future__ import annotations

from typing import Any

import httpx


class ServiceError(Exception):
    """The service answered with an error status."""

    def __init__(self, status: int, detail: str, what: str) -> None:
        super().__init__(f"{what}: {status} {detail}")
        self.status, self.detail = status, detail


class ServiceUnreachable(Exception):
    """No answer from the service."""


class SPClient:
    def __init__(
        self,
        base_url: str,
        operator_token: str,
        auditor_token: str,
        transport: httpx.BaseTransport | None = None,
        timeout_s: float = 30.0,
    ) -> None:
        self.http = httpx.Client(base_url=base_url, transport=transport, timeout=timeout_s)
        self._operator = {"Authorization": f"Bearer {operator_token}"}
        self._auditor = {"Authorization": f"Bearer {auditor_token}"}

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> SPClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _call(
        self,
        method: str,
        path: str,
        headers: dict[str, str],
        what: str,
        json: Any = None,
        expect: tuple[int, ...] = (200, 201),
    ) -> Any:
        try:
            response = self.http.request(method, path, json=json, headers=headers)
        except httpx.TransportError as exc:
            raise ServiceUnreachable(f"{what}: cannot reach {self.http.base_url} ({exc})") from exc
        if response.status_code not in expect:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise ServiceError(response.status_code, str(detail), what)
        return response.json()

    @staticmethod
    def bearer(token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}

    # -- operator ------------------------------------------------------------------------

    def register(
        self,
        station_id: str,
        station_type: str,
        proclivity: float = 1.0,
        desired_speed_mps: float | None = None,
    ) -> str:
        body: dict[str, Any] = {
            "station_id": station_id,
            "station_type": station_type,
            "proclivity": proclivity,
        }
        if desired_speed_mps is not None:
            body["desired_speed_mps"] = desired_speed_mps
        return str(
            self._call("POST", "/v1/vehicles", self._operator, f"registering {station_id}", body)[
                "credential"
            ]
        )

    def update_vehicle(
        self, station_id: str, proclivity: float, desired_speed_mps: float | None = None
    ) -> Any:
        return self._call(
            "PUT",
            f"/v1/vehicles/{station_id}",
            self._operator,
            f"updating {station_id}",
            {"proclivity": proclivity, "desired_speed_mps": desired_speed_mps},
        )

    def rotate(self, station_id: str) -> str:
        return str(
            self._call(
                "POST",
                f"/v1/vehicles/{station_id}/credentials",
                self._operator,
                f"new credential for {station_id}",
            )["credential"]
        )

    def top_up(self, station_id: str, amount_tokens: int, transfer_id: str) -> Any:
        return self._call(
            "POST",
            f"/v1/wallets/{station_id}/top-ups",
            self._operator,
            f"topping up {station_id}",
            {"transfer_id": transfer_id, "amount_tokens": amount_tokens},
        )

    def open_period(self, period_id: str, tolls_tokens: dict[str, int], cav_id: str) -> Any:
        return self._call(
            "POST",
            "/v1/periods",
            self._operator,
            f"opening {period_id}",
            {"period_id": period_id, "cav_id": cav_id, "tolls_tokens": tolls_tokens},
        )

    def close_period(self, period_id: str) -> Any:
        return self._call(
            "POST", f"/v1/periods/{period_id}/close", self._operator, f"closing {period_id}"
        )

    def set_config(self, config: dict[str, Any]) -> Any:
        return self._call("PUT", "/v1/config", self._operator, "configuring", config)

    # -- auditor -------------------------------------------------------------------------

    def wallet(self, station_id: str) -> Any:
        return self._call(
            "GET", f"/v1/wallets/{station_id}", self._auditor, f"reading the wallet of {station_id}"
        )

    def period(self, period_id: str) -> Any:
        return self._call("GET", f"/v1/periods/{period_id}", self._auditor, f"reading {period_id}")

    def verify(self) -> Any:
        return self._call("GET", "/v1/ledger/verify", self._auditor, "verifying the ledger")

    def ticks(self, maneuver_id: str) -> list[Any]:
        """Every tick of the maneuver, page after page."""
        ticks: list[Any] = []
        after: int | None = -1
        while after is not None:
            page = self._call(
                "GET",
                f"/v1/maneuvers/{maneuver_id}/ticks?after_k={after}&limit=500",
                self._auditor,
                f"reading the ticks of {maneuver_id}",
            )
            ticks += page["items"]
            after = page["next_after"]
        return ticks

    # -- vehicles ------------------------------------------------------------------------

    def report(
        self,
        station_id: str,
        token: str,
        time_s: float,
        x_m: float,
        y_m: float,
        heading_rad: float,
        speed_mps: float,
    ) -> Any:
        body = {
            "generation_time_s": time_s,
            "position": {"x_m": x_m, "y_m": y_m},
            "heading_rad": heading_rad,
            "speed_mps": speed_mps,
        }
        return self._call(
            "POST",
            f"/v1/vehicles/{station_id}/reports",
            self.bearer(token),
            f"report of {station_id}",
            body,
        )

    def request_lane_change(
        self,
        token: str,
        maneuver_id: str,
        obstacle_id: str,
        period_id: str | None,
        continue_from_period: str | None = None,
    ) -> Any:
        body: dict[str, Any] = {
            "maneuver_id": maneuver_id,
            "obstacle_id": obstacle_id,
            "period_id": period_id,
        }
        if continue_from_period is not None:
            body["continue_from_period"] = continue_from_period
        return self._call(
            "POST", "/v1/maneuvers", self.bearer(token), f"lane change {maneuver_id}", body
        )

    def tick(self, token: str, maneuver_id: str, time_s: float) -> Any:
        return self._call(
            "POST",
            f"/v1/maneuvers/{maneuver_id}/ticks",
            self.bearer(token),
            f"tick of {maneuver_id} at {time_s}",
            {"time_s": time_s},
        )

    def advice(self, station_id: str, token: str, maneuver_id: str) -> Any:
        return self._call(
            "GET",
            f"/v1/vehicles/{station_id}/advice/{maneuver_id}",
            self.bearer(token),
            f"advice for {station_id}",
        )
