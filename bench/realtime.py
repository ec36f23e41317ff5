"""Many maneuvers on the SP's own clock: a ladder of concurrent wall-mode maneuvers on one
service process.

    python bench/realtime.py [--quick] [--levels 10,30,100] [--database-url URL] --json FILE

For each level N, a fresh service (uvicorn, one process, in a subprocess; PostgreSQL in a
fresh schema by default, or SQLite with ``--database-url sqlite``) gets N copies of the
paper's road, 5 km apart (C, the slow vehicle U and the five fast-lane vehicles: 7
vehicles, 2 of them human drivers with a toll in a period of their own), and every C asks
for a wall-clock lane change. This process then plays every vehicle: each reports its
state over its own WebSocket stream at every grid instant of the road's clock (constant
speed: the vehicles do not follow the advice, so no maneuver completes and the load stays
steady), and reads what the SP pushes. The measured window starts when every maneuver
has started.

It reports per level: ``maneuvers``, ``vehicles``, ``tick_lateness_ms_p50`` / ``_p99``
(from the service's histogram: a tick's start after t_k plus the report grace),
``delivery_ms_p99`` (from the tick's start to the last participant's stream sending its
frame, the service's histogram; and ``receipt_ms_p99``, from t_k to this process reading
the pushed advice), ``overruns``, ``lost_vehicles``, ``ticks``, ``ledger_verified``,
``tokens_created_or_lost``, the load generator's CPU share of the machine, the cores
the service process and the local PostgreSQL server used (``service_cpu_cores``,
``postgres_cpu_cores``, from /proc) and the service's cores per maneuver
(``service_cores_per_maneuver``); and the highest level held: tick lateness p99
under Delta/2 and no overrun. The load generator shares the two cores with the service
(said in the output). ``--maneuver-time-s`` sets T for every maneuver; by default it lies
past the measured window, so every maneuver ticks through all of it (a steady load; with
the paper's T = 4 s they would fail mid-window, their vehicles ignoring the advice).

At constant speeds C's lateral move would start about 23 s after t_0; ``--advance-s 20``
starts every road 20 s further along, so that every C solves its lateral OCP (eq. 21) in
the window, all within a tick or two of each other. Each level then also reports
``lateral_starts`` (the lateral_go advice C read in the window), ``lateral_ticks_late``
(those read after their period ended: an upper bound on the lateral ticks that overran),
``lateral_ticks_late_after_an_on_time_tick`` (of those, the ones whose tick before was read
on time: an upper bound on the overruns a lateral tick caused)
and ``lateral_solve_ms_p99`` (the service's histogram of eq. 21's solves).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import sys
import time
import uuid
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import httpx
import websockets
from sqlalchemy import create_engine, text

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.scenario import load_scenario  # noqa: E402
from sim_client.embedded import embedded_server  # noqa: E402
from wire.clock import road_time_s  # noqa: E402

DELTA_S = 0.1
SPACING_M = 5000.0
TOLL = 20
TOP_UP = 100
GRACE_S = 0.05
START_ATTEMPTS = 5
"""How often C asks for its lane change while the SP has not heard a vehicle at t_0 yet."""
POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def histogram(metrics: str, name: str, labels: str = "") -> dict[float, float]:
    """Cumulative bucket counts of a Prometheus histogram (``labels``: 'clock="wall",')."""
    found: dict[float, float] = {}
    pattern = rf'^{name}_bucket\{{{labels}le="([^"]+)"\}} ([0-9.e+-]+)$'
    for match in re.finditer(pattern, metrics, re.M):
        bound = math.inf if match.group(1) == "+Inf" else float(match.group(1))
        found[bound] = float(match.group(2))
    return found


def counter(metrics: str, name: str) -> float:
    match = re.search(rf"^{name} ([0-9.e+-]+)$", metrics, re.M)
    return float(match.group(1)) if match else 0.0


def quantile(before: dict[float, float], after: dict[float, float], q: float) -> float | None:
    """The q-quantile of what the histogram counted between two readings, interpolated
    linearly within its bucket (bucket resolution: 1, 2.5, 5, 10, 25, 50, 100 ms ...)."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    total = counts[-1] if counts else 0.0
    if total <= 0:
        return None
    rank, lower, below = q * total, 0.0, 0.0
    for bound, cumulative in zip(bounds, counts, strict=True):
        if cumulative >= rank:
            if math.isinf(bound):
                return lower
            inside = cumulative - below
            return lower + (bound - lower) * ((rank - below) / inside if inside else 1.0)
        lower, below = bound, cumulative
    return lower


def cpu_s(pids: list[int]) -> float | None:
    """CPU seconds (user + system) the processes have used (Linux's /proc; None elsewhere)."""
    if not Path("/proc/self/stat").exists():
        return None
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile (a backend that ended)
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _cores(before: float | None, after: float | None, elapsed_s: float) -> float | None:
    return None if before is None or after is None else round((after - before) / elapsed_s, 3)


def postgres_pids() -> list[int]:
    """The local PostgreSQL server's processes (its backends among them), by name."""
    found = []
    for comm in Path("/proc").glob("[0-9]*/comm"):
        try:
            if comm.read_text().strip() == "postgres":
                found.append(int(comm.parent.name))
        except OSError:
            continue
    return found


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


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


async def setup_road(http: httpx.AsyncClient, road: Road, operator: dict[str, str]) -> None:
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
            "cav_id": road.cav,
            "tolls_tokens": {h: TOLL for h in road.humans},
        },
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
            if self.measuring and raw.startswith('{"maneuver_id"') and '"type":"advice"' in raw:
                frame = json.loads(raw)
                self.receipts_ms.append(1000 * (now - frame["time_s"]))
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


async def level(
    url: str,
    tokens: tuple[str, str],
    count: int,
    duration_s: float,
    settle_s: float = 0.0,
    maneuver_time_s: float | None = None,
    server_pid: int = 0,
    advance_s: float = 0.0,
) -> dict[str, Any]:
    operator = {"Authorization": f"Bearer {tokens[0]}"}
    auditor = {"Authorization": f"Bearer {tokens[1]}"}
    tag = uuid.uuid4().hex[:4]
    roads = [Road(i, tag, advance_s) for i in range(count)]
    limits = httpx.Limits(max_connections=16)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as http:
        gate = asyncio.Semaphore(8)

        async def one(road: Road) -> None:
            async with gate:
                await setup_road(http, road, operator)

        await asyncio.gather(*(one(r) for r in roads))
        if maneuver_time_s is not None:
            r = await http.put(
                "/v1/config",
                json={"maneuver": {"maneuver_time_max_s": maneuver_time_s}},
                headers=operator,
            )
            r.raise_for_status()
        player = Player(url, roads)
        now = road_time_s()
        for road in roads:
            road.t0 = now
        firsts = {road.maneuver: Reported(len(road.kinds)) for road in roads}
        tasks = [
            asyncio.get_running_loop().create_task(player.vehicle(road, vid, firsts[road.maneuver]))
            for road in roads
            for vid in road.kinds
        ]

        async def start(road: Road) -> None:
            await firsts[road.maneuver].event.wait()
            await asyncio.sleep(2 * DELTA_S)  # every vehicle of the road has reported
            for _ in range(START_ATTEMPTS):
                async with gate:
                    r = await http.post(
                        "/v1/maneuvers",
                        json={
                            "maneuver_id": road.maneuver,
                            "obstacle_id": road.obstacle,
                            "period_id": road.maneuver,
                            "clock": "wall",
                        },
                        headers={"Authorization": f"Bearer {road.credentials[road.cav]}"},
                    )
                if r.status_code != 409 or "no state report" not in r.text:
                    break
                # C's report of this instant was stored before U's: C asks again at the next
                await asyncio.sleep(DELTA_S)
            if r.status_code != 201:
                player.errors.append(f"{road.maneuver}: {r.status_code} {r.text[:150]}")

        await asyncio.gather(*(start(r) for r in roads))
        await asyncio.sleep(settle_s)  # the first ticks' planning left out, when asked
        before = (await http.get("/metrics")).text
        cpu_before, wall_before = os.times(), time.monotonic()
        server_before, pg_pids = cpu_s([server_pid]), postgres_pids()
        pg_before = cpu_s(pg_pids)
        player.measuring = True
        await asyncio.sleep(duration_s)
        player.measuring = False
        after = (await http.get("/metrics")).text
        cpu_after, wall_after = os.times(), time.monotonic()
        server_after, pg_after = cpu_s([server_pid]), cpu_s(pg_pids)
        player.running = False
        await asyncio.gather(*tasks, return_exceptions=True)
        created_or_lost = 0
        for road in roads:
            r = await http.post(f"/v1/periods/{road.maneuver}/close", headers=operator)
            if r.status_code != 200:
                player.errors.append(f"close {road.maneuver}: {r.status_code} {r.text[:150]}")
                continue
            settled = r.json()
            held = sum(settled["charged_tokens"].values()) - sum(
                settled["redistributed_tokens"].values()
            )  # what the pool keeps
            for h in road.humans:
                wallet = (await http.get(f"/v1/wallets/{h}", headers=auditor)).json()
                held += wallet["available_tokens"]
            created_or_lost += abs(TOP_UP * len(road.humans) - held)
        verified = (await http.get("/v1/ledger/verify", headers=auditor)).json()
    lateness = (
        histogram(before, "sp_tick_lateness_seconds"),
        histogram(after, "sp_tick_lateness_seconds"),
    )
    delivery = (
        histogram(before, "sp_push_delivery_seconds"),
        histogram(after, "sp_push_delivery_seconds"),
    )
    duration = (
        histogram(before, "sp_tick_seconds", 'clock="wall",'),
        histogram(after, "sp_tick_seconds", 'clock="wall",'),
    )
    lateral = (
        histogram(before, "sp_ocp_solve_seconds", 'kind="lateral",'),
        histogram(after, "sp_ocp_solve_seconds", 'kind="lateral",'),
    )

    def ms(value: float | None) -> float | None:
        return None if value is None else round(1000 * value, 2)

    ticks = (after and counter(after, "sp_tick_lateness_seconds_count")) - counter(
        before, "sp_tick_lateness_seconds_count"
    )
    elapsed = wall_after - wall_before
    return {
        "maneuvers": count,
        "vehicles": sum(len(r.kinds) for r in roads),
        "ticks": int(ticks),
        "ticks_per_s": round(ticks / elapsed, 1),
        "tick_lateness_ms_p50": ms(quantile(*lateness, 0.5)),
        "tick_lateness_ms_p99": ms(quantile(*lateness, 0.99)),
        "delivery_ms_p99": ms(quantile(*delivery, 0.99)),
        "tick_ms_p50": ms(quantile(*duration, 0.5)),
        "tick_ms_p99": ms(quantile(*duration, 0.99)),
        "receipt_ms_p99": percentile(player.receipts_ms, 0.99),
        "lateral_starts": len(player.lateral_after_period_ms),
        "lateral_ticks_late": sum(ms > 0 for ms in player.lateral_after_period_ms),
        "lateral_ticks_late_after_an_on_time_tick": player.lateral_late_alone(),
        "lateral_solve_ms_p99": ms(quantile(*lateral, 0.99)),
        "overruns": int(
            counter(after, "sp_tick_overruns_total") - counter(before, "sp_tick_overruns_total")
        ),
        "lost_vehicles": int(counter(after, "sp_lost_vehicles_total")),
        "ledger_verified": bool(verified.get("clean")),
        "tokens_created_or_lost": created_or_lost,
        "errors": player.errors[:10],
        "error_count": len(player.errors),
        "service_cpu_cores": _cores(server_before, server_after, elapsed),
        "postgres_cpu_cores": _cores(pg_before, pg_after, elapsed),
        "service_cores_per_maneuver": _per_maneuver(
            _cores(server_before, server_after, elapsed), count
        ),
        "load_generator_cpu_share": round(
            (cpu_after.user + cpu_after.system - cpu_before.user - cpu_before.system)
            / (elapsed * (os.cpu_count() or 1)),
            3,
        ),
        "duration_s": round(elapsed, 1),
    }


def _per_maneuver(cores: float | None, count: int) -> float | None:
    """The service's cores per steady maneuver (the whole process's cores over the level's
    maneuvers: its fixed costs too, so a level's figure falls as it grows)."""
    return None if cores is None or count == 0 else round(cores / count, 4)


def held(row: dict[str, Any]) -> bool:
    p99 = row["tick_lateness_ms_p99"]
    return (
        p99 is not None
        and p99 < 1000 * DELTA_S / 2
        and row["overruns"] == 0
        and row["lost_vehicles"] == 0
        and row["error_count"] == 0
    )


def fresh_schema(stack: ExitStack) -> str:
    admin = create_engine(POSTGRES)
    schema = f"bench_rt_{uuid.uuid4().hex[:10]}"
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))

    def drop() -> None:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()

    stack.callback(drop)
    return f"{POSTGRES}?options=-csearch_path%3D{schema}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="levels 10,30 for 6 s each")
    parser.add_argument("--levels", default=None, help="comma-separated maneuver counts")
    parser.add_argument("--duration", type=float, default=None, help="seconds measured per level")
    parser.add_argument(
        "--database-url",
        default="postgresql",
        help="postgresql (a fresh schema on the local server), sqlite, or a URL",
    )
    parser.add_argument(
        "--settle",
        type=float,
        default=0.0,
        help="seconds after the last maneuver starts before the measured window (default 0:"
        " every maneuver's first ticks, which plan its first pair, are measured, all at once)",
    )
    parser.add_argument(
        "--maneuver-time-s",
        type=float,
        default=None,
        help="T of eq. 13c for every maneuver (PUT /v1/config). Default: settle + duration +"
        " 10 s, so that every maneuver ticks through the whole measured window (its vehicles"
        " do not follow the advice: at T it fails); 4 is the paper's T",
    )
    parser.add_argument(
        "--advance-s",
        type=float,
        default=0.0,
        help="start every road this many seconds further along (the paper's road at constant"
        " speed): with 20, every C's lateral OCP (eq. 21) is solved about 2.7 s after its"
        " start, all within a tick or two of each other",
    )
    parser.add_argument(
        "--every-level",
        action="store_true",
        help="run every level even after one not held (to compare two builds level by level)",
    )
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()
    levels = [int(x) for x in (args.levels or ("10,30" if args.quick else "10,30,100")).split(",")]
    duration = args.duration or (6.0 if args.quick else 10.0)
    maneuver_time_s = args.maneuver_time_s or args.settle + duration + 10.0
    rows = []
    for count in levels:
        with ExitStack() as stack:
            url = None
            if args.database_url == "postgresql":
                url = fresh_schema(stack)
            elif args.database_url != "sqlite":
                url = args.database_url
            server = stack.enter_context(
                embedded_server(
                    database_url=url,
                    environment={
                        "CCC_DB_POOL_SIZE": "40",
                        "CCC_WS_MESSAGES_PER_S": "100",
                        "CCC_FIRST_REPORT_WINDOW_S": "600",
                    },
                )
            )
            row = asyncio.run(
                level(
                    server.url,
                    (server.operator_token, server.auditor_token),
                    count,
                    duration,
                    args.settle,
                    maneuver_time_s,
                    server.pid,
                    args.advance_s,
                )
            )
        row["held"] = held(row)
        rows.append(row)
        print(
            f"{row['maneuvers']:>4} maneuvers {row['vehicles']:>5} vehicles "
            f"{row['ticks_per_s']:>7.1f} ticks/s  tick p50 {row['tick_ms_p50']} ms  "
            f"lateness p50 {row['tick_lateness_ms_p50']} "
            f"p99 {row['tick_lateness_ms_p99']} ms  delivery p99 {row['delivery_ms_p99']} ms  "
            f"receipt p99 {row['receipt_ms_p99']} ms  overruns {row['overruns']}  "
            f"lateral starts {row['lateral_starts']} (late {row['lateral_ticks_late']}, "
            f"of them after an on-time tick {row['lateral_ticks_late_after_an_on_time_tick']}, "
            f"solve p99 {row['lateral_solve_ms_p99']} ms)  "
            f"lost {row['lost_vehicles']}  errors {row['error_count']}  "
            f"ledger {'verified' if row['ledger_verified'] else 'NOT verified'}  "
            f"tokens created/lost {row['tokens_created_or_lost']}  "
            f"load generator {100 * row['load_generator_cpu_share']:.0f}% of the CPU  "
            f"service {row['service_cpu_cores']} cores "
            f"({row['service_cores_per_maneuver']} a maneuver), "
            f"PostgreSQL {row['postgres_cpu_cores']}  "
            f"{'held' if row['held'] else 'NOT held'}",
            flush=True,
        )
        if not row["held"] and count != levels[-1] and not args.every_level:
            print("  (not held: the higher levels are not tried)")
            break
    best = max((r["maneuvers"] for r in rows if r["held"]), default=0)
    result = {
        "database": args.database_url if "://" not in args.database_url else "url",
        "delta_s": DELTA_S,
        "levels": rows,
        "maneuvers_held": best,
        "settle_s": args.settle,
        "advance_s": args.advance_s,
        "maneuver_time_s": maneuver_time_s,
        "note": "one service process; the load generator runs on the same two cores",
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"highest level held (lateness p99 < {1000 * DELTA_S / 2:.0f} ms, no overrun): {best}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
