"""The paper's road, copied many times for the service benchmarks (``bench/realtime.py``,
``bench/failover.py``): its vehicles and their credentials (``Road``, ``setup_road``), and
this process playing every vehicle over its own stream (``Player``: a report at each grid
instant at constant speed, the pushed advice read and timed)."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

import httpx
import websockets

from sim.scenario import load_scenario
from wire.clock import road_time_s

DELTA_S = 0.1
SPACING_M = 5000.0
TOLL = 20
TOP_UP = 100
GRACE_S = 0.05


class Road:
    """One copy of the paper's road: its vehicles, their credentials and states."""

    def __init__(self, index: int, tag: str, advance_s: float = 0.0) -> None:
        self.index, self.tag = index, tag
        paper = load_scenario()
        self.kinds = {self.vid(v.id): v.kind for v in paper.vehicles}
        self.states = {
            self.vid(v.id): [
                v.x_m + v.speed_mps * advance_s + index * SPACING_M,
                v.y_m,
                v.speed_mps,
            ]
            for v in paper.vehicles
        }
        self.cav = self.vid(paper.merging.id)
        self.obstacle = self.vid(paper.obstacle.id)
        self.humans = [self.vid(v.id) for v in paper.fast_lane if v.kind == "HDV"]
        self.priors = {
            self.vid(v.id): (v.proclivity, v.desired_speed_mps or v.speed_mps)
            for v in paper.vehicles
        }
        self.credentials: dict[str, str] = {}

    def vid(self, name: str) -> str:
        return f"{self.tag}r{self.index}-{name}"

    @property
    def maneuver(self) -> str:
        return f"{self.tag}m{self.index}"

    def report(self, vid: str, t: float) -> str:
        x0, y, v = self.states[vid]
        return json.dumps(
            {
                "type": "report",
                "report": {
                    "generation_time_s": t,
                    "position": {"x_m": x0 + v * (t - self.t0), "y_m": y},
                    "heading_rad": 0.0,
                    "speed_mps": v,
                },
            }
        )

    t0 = 0.0


async def setup_road(
    http: httpx.AsyncClient, road: Road, operator: dict[str, str], own_period: bool = True
) -> None:
    """The road's vehicles, its drivers' top-ups and its period: opened for its C
    (``own_period``: the maneuver keeps a C of its own, the paper's setting) or for no CAV
    (a wall maneuver in it reads its region's C)."""
    for vid, kind in road.kinds.items():
        q, desired = road.priors[vid]
        body = {"station_id": vid, "station_type": kind}
        if kind != "obstacle":
            body |= {"proclivity": q, "desired_speed_mps": desired}
        r = await http.post("/v1/vehicles", json=body, headers=operator)
        r.raise_for_status()
        road.credentials[vid] = r.json()["credential"]
    for h in road.humans:
        r = await http.post(
            f"/v1/wallets/{h}/top-ups",
            json={"transfer_id": f"{h}-topup", "amount_tokens": TOP_UP},
            headers=operator,
        )
        r.raise_for_status()
    r = await http.post(
        "/v1/periods",
        json={
            "period_id": road.maneuver,
            "tolls_tokens": {h: TOLL for h in road.humans},
        }
        | ({"cav_id": road.cav} if own_period else {}),
        headers=operator,
    )
    r.raise_for_status()


class Reported:
    """Set once every vehicle of a road has sent a report."""

    def __init__(self, count: int) -> None:
        self.count, self.seen, self.event = count, set[str](), asyncio.Event()

    def add(self, vid: str) -> None:
        self.seen.add(vid)
        if len(self.seen) == self.count:
            self.event.set()


class Player:
    """Every vehicle's stream: a report at each grid instant, pushed frames read."""

    def __init__(self, url: str, roads: list[Road]) -> None:
        self.url, self.roads = url.replace("http://", "ws://"), roads
        self.receipts_ms: list[float] = []
        self.lateral_after_period_ms: list[float] = []
        """Per lateral_go advice C read in the window: its receipt after t_k + Delta + grace."""
        self.cav_after_period_ms: dict[tuple[str, int], float] = {}
        """The same for every advice C read in the window, by (maneuver, k)."""
        self.lateral_ticks: list[tuple[str, int]] = []
        self.regions_seen: dict[str, set[str | None]] = {}
        """Per maneuver, the regions its advice read in the window named."""
        self.ended: dict[str, str] = {}
        """The maneuvers an ``ended`` frame said ended early, with its reason."""
        self.errors: list[str] = []
        self.acks = 0
        self.running = True
        self.measuring = False

    async def vehicle(self, road: Road, vid: str, reported: Reported) -> None:
        headers = {"Authorization": f"Bearer {road.credentials[vid]}"}
        try:
            async with websockets.connect(
                f"{self.url}/v1/vehicles/{vid}/stream",
                additional_headers=headers,
                open_timeout=60,
                max_queue=None,
            ) as ws:
                reader = asyncio.get_running_loop().create_task(self.read(ws, vid == road.cav))
                t = math.floor(road_time_s() / DELTA_S) * DELTA_S
                while self.running:
                    t += DELTA_S
                    await asyncio.sleep(max(0.0, t - road_time_s()))
                    await ws.send(road.report(vid, t))
                    reported.add(vid)
                reader.cancel()
        except Exception as exc:  # noqa: BLE001 - counted, the level goes on
            if self.running:
                self.errors.append(f"{vid}: {exc!r}"[:200])

    async def read(self, ws: Any, cav: bool) -> None:
        async for raw in ws:
            now = road_time_s()
            if '"pushed":true' not in raw:
                self.acks += 1
                continue
            if '"type":"ended"' in raw:
                frame = json.loads(raw)
                self.ended[frame["maneuver_id"]] = frame.get("reason", "")
            if self.measuring and raw.startswith('{"maneuver_id"') and '"type":"advice"' in raw:
                frame = json.loads(raw)
                self.receipts_ms.append(1000 * (now - frame["time_s"]))
                seen = self.regions_seen.setdefault(frame["maneuver_id"], set())
                seen.add(frame.get("region_id"))
                if cav:
                    key = (frame["maneuver_id"], frame["k"])
                    after_ms = 1000 * (now - frame["time_s"] - DELTA_S - GRACE_S)
                    self.cav_after_period_ms[key] = after_ms
                    if frame.get("lateral_go"):
                        self.lateral_after_period_ms.append(after_ms)
                        self.lateral_ticks.append(key)

    def lateral_late_alone(self) -> int:
        """The lateral ticks C read late although it read the tick before on time: the
        only ones a lateral tick's own work can have made late (a late tick before it
        starts the chain, which the next tick follows at once)."""
        late = self.cav_after_period_ms
        return sum(
            late[(m, k)] > 0 and late.get((m, k - 1), math.inf) <= 0 for m, k in self.lateral_ticks
        )
