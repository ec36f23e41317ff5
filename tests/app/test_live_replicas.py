"""The live stream shows every replica's ticks: a viewer on replica 1 sees the tick that
replica 0 made (in C's request, t_0) and the maneuver's end, crossed by NOTIFY."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.cluster import Replicas
from db.schema import upgrade_to_head
from sim_client.sdk import LiveStream
from tests.app.conftest import OPERATOR, register, report
from tests.databases import postgres_schema
from wire.clock import road_time_s
from wire.live import EndedFrame, TickFrame

pytestmark = pytest.mark.slow
AUDITOR_TOKEN = "auditor-secret-for-the-tests-01234567890"


def _request_on(zero: httpx.Client, one: httpx.Client) -> None:
    """C, U and h1 report to replica 1; C asks replica 0 for a wall maneuver."""
    tokens = {
        "C": register(zero, "C", "CAV", desired_speed_mps=30.0),  # type: ignore[arg-type]
        "U": register(zero, "U", "obstacle"),  # type: ignore[arg-type]
        "h1": register(zero, "h1", "HDV", proclivity=0.5),  # type: ignore[arg-type]
    }
    t0 = math.floor(road_time_s() / 0.1) * 0.1
    for vid, state in (
        ("C", report(t0, 30.0, 0.0, 23.0)),
        ("U", report(t0, 80.0, 0.0, 22.0)),
        ("h1", report(t0, 20.0, 4.0, 26.0)),
    ):
        r = one.post(f"/v1/vehicles/{vid}/reports", json=state, headers=tokens[vid])
        assert r.status_code == 200, r.text
    r = zero.post(
        "/v1/maneuvers",
        json={"maneuver_id": "m1", "obstacle_id": "U", "clock": "wall"},
        headers=tokens["C"],
    )
    assert r.status_code == 201, r.text


def test_a_viewer_on_one_replica_sees_the_ticks_of_another(tmp_path: Path) -> None:
    with postgres_schema() as url:
        upgrade_to_head(url)
        env = {
            "CCC_ENVIRONMENT": "production",
            "CCC_OPERATOR_TOKEN": OPERATOR["Authorization"].removeprefix("Bearer "),
            "CCC_AUDITOR_TOKEN": AUDITOR_TOKEN,
            "CCC_MIGRATE_ON_START": "false",
        }
        with Replicas(2, url, env, tmp_path, restart=False) as cluster:
            zero, one = (httpx.Client(base_url=r.url) for r in cluster.replicas)

            async def watch() -> list[Any]:
                seen: list[Any] = []
                async with LiveStream(cluster.replicas[1].url, AUDITOR_TOKEN) as live:
                    frames = aiter(live)
                    seen.append(await anext(frames))  # the road: the viewer is in
                    await asyncio.to_thread(_request_on, zero, one)
                    while not isinstance(seen[-1], EndedFrame) and len(seen) < 500:
                        seen.append(await asyncio.wait_for(anext(frames), 30.0))
                return seen

            seen = asyncio.run(watch())
            zero.close()
            one.close()
    ticks = [f for f in seen if isinstance(f, TickFrame)]
    assert ticks and ticks[0].maneuver_id == "m1" and ticks[0].record.k == 0
    assert ticks[0].states["h1"].x_m == 20.0  # h1 where it was at t_0
    ended = [f for f in seen if isinstance(f, EndedFrame)]
    assert ended and ended[0].maneuver_id == "m1" and ended[0].reason.startswith("lost")
