"""The SDK's live view: the vehicles, the maneuvers by state and the trips' money, typed
and paged; the live stream's frames typed, a wrong token refused."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from sim_client.sdk import AuditorClient, LiveStream, OperatorClient, Unauthorized, VehicleClient
from sim_client.sdk import state_report as state
from tests.sim_client.test_sdk import AUDITOR, OPERATOR, URL, settings
from wire.live import ManeuverState, RoadFrame, TickFrame


def _road(op: OperatorClient, http: Any) -> dict[str, VehicleClient]:
    """C behind U in the slow lane, h1 and h2 in the fast lane, each reporting at t = 0."""
    placed = {"C": (30.0, 0.0, 23.0), "U": (80.0, 0.0, 22.0), "h1": (20.0, 4.0, 26.0)}
    placed["h2"] = (60.0, 4.0, 26.0)
    kinds = {"C": "CAV", "U": "obstacle", "h1": "HDV", "h2": "HDV"}
    clients = {}
    for vid, (x, y, v) in placed.items():
        credential = op.register(vid, kinds[vid], proclivity=0.5).credential  # type: ignore[arg-type]
        clients[vid] = VehicleClient(URL if http else op.base_url, vid, credential, http=http)
        clients[vid].report(state(0.0, x, y, 0.0, v))
    return clients


def test_vehicles_maneuvers_and_money_are_typed_and_paged(tmp_path: Path) -> None:
    with TestClient(create_app(settings(tmp_path))) as http:
        op = OperatorClient(URL, OPERATOR, http=http)
        auditor = AuditorClient(URL, AUDITOR, http=http)
        vehicles = _road(op, http)
        listed = list(auditor.all_live_vehicles())
        assert [v.station_id for v in listed] == ["C", "U", "h1", "h2"]
        assert all(v.state is not None and v.state.time_s == 0.0 for v in listed)
        first = auditor.live_vehicles(limit=2)
        assert [v.station_id for v in first.items] == ["C", "U"] and first.next_after == "U"
        assert list(auditor.all_live_maneuvers()) == []
        vehicles["C"].request_lane_change("m1", "U")
        vehicles["C"].tick("m1", 0.0)
        [m1] = list(auditor.all_live_maneuvers(ManeuverState.UNDER_WAY))
        assert (m1.maneuver_id, m1.k, m1.time_s, m1.cav_id) == ("m1", 0, 0.0, "C")
        assert list(auditor.all_live_maneuvers(ManeuverState.ENDED)) == []
        assert auditor.live_money().trips == []  # no trip: nothing committed


@pytest.mark.slow
def test_the_live_stream_frames_are_typed_and_a_wrong_token_refused() -> None:
    from sim_client.embedded import embedded_server

    with embedded_server() as server, OperatorClient(server.url, server.operator_token) as op:
        vehicles = _road(op, None)

        async def watch() -> tuple[RoadFrame, TickFrame]:
            async with LiveStream(server.url, server.auditor_token) as live:
                frames = aiter(live)
                road = await anext(frames)
                await asyncio.to_thread(vehicles["C"].request_lane_change, "m1", "U")
                await asyncio.to_thread(vehicles["C"].tick, "m1", 0.0)
                while not isinstance(tick := await anext(frames), TickFrame):
                    pass
                return road, tick

        road, tick = asyncio.run(watch())
        for client in vehicles.values():
            client.close()
        assert isinstance(road, RoadFrame) and road.lanes == 2
        assert tick.maneuver_id == "m1" and tick.record.k == 0
        assert tick.states["h1"].x_m == 20.0 and tick.states["C"].speed_mps == 23.0

        async def refused() -> None:
            async with LiveStream(server.url, "not-the-token") as live:
                async for _ in live:
                    pass

        with pytest.raises(Unauthorized):
            asyncio.run(refused())
