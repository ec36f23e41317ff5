"""Many maneuvers on the SP's own clock: a ladder of concurrent wall-mode maneuvers on one
service process.

    python bench/realtime.py [--quick] [--levels 10,30,100] [--database-url URL]
        [--regions N[,N...]] [--repeat R] --json FILE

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

``--regions N`` declares N regions of road over each level's roads, in blocks
(``road_regions``: road i of R in region i*N//R; N = 1: one region holding every road) and
opens every period for no CAV, so that each maneuver reads and moves its region's C
(docs/service.md, "Regions of road"); each level then also reports ``region_rows`` (the
rows each region appended in the window: one a Delta when its instants all close),
``region_mismatches`` (maneuvers whose advice named another region than their road's, or
none: what they named and why they ended), ``region_maneuvers_moving`` (how many
maneuvers moved each region's rows) and ``region_strays`` (movers of a region's rows
that are not its maneuvers). ``--regions 1,4`` runs each level once per N, alternating
(``--repeat`` R times), and adds ``comparison``: each (level, N)'s medians over its runs.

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
import os
import sys
import time
import uuid
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import create_engine, text

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.append(str(Path(__file__).resolve().parent))

from paper_roads import (  # noqa: E402
    DELTA_S,
    SPACING_M,
    TOP_UP,
    Player,
    Reported,
    Road,
    setup_road,
)
from readings import (  # noqa: E402
    cores,
    counter,
    cpu_s,
    histogram,
    percentile,
    postgres_pids,
    quantile,
)
from road_regions import (  # noqa: E402
    closed_instants,
    compare,
    declared_regions,
    describe_group,
    movers_by_region,
    parse_regions,
    region_figures,
    region_id,
    region_of_road,
)

from sim_client.embedded import embedded_server  # noqa: E402
from wire.clock import road_time_s  # noqa: E402

START_ATTEMPTS = 5
"""How often C asks for its lane change while the SP has not heard a vehicle at t_0 yet."""
POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
UNCORROBORATED = {"CCC_CORROBORATE_REQUESTS": "false"}
"""With regions: a maneuver in a period opened for no CAV starts only where another
observer corroborates C at t_0 (docs/security.md, "Who may charge"); this process's
vehicles send no observations, so the check, made at the request alone, is off."""


async def level(
    url: str,
    tokens: tuple[str, str],
    count: int,
    duration_s: float,
    settle_s: float = 0.0,
    maneuver_time_s: float | None = None,
    server_pid: int = 0,
    advance_s: float = 0.0,
    regions: int | None = None,
) -> dict[str, Any]:
    """One level: ``count`` roads, their maneuvers measured for ``duration_s``; with
    ``regions``, that many regions declared over the roads (``road_regions``) and every
    period opened for no CAV, so that each maneuver reads its region's C."""
    operator = {"Authorization": f"Bearer {tokens[0]}"}
    auditor = {"Authorization": f"Bearer {tokens[1]}"}
    tag = uuid.uuid4().hex[:4]
    roads = [Road(i, tag, advance_s) for i in range(count)]
    limits = httpx.Limits(max_connections=16)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as http:
        gate = asyncio.Semaphore(8)

        async def one(road: Road) -> None:
            async with gate:
                await setup_road(http, road, operator, own_period=regions is None)

        await asyncio.gather(*(one(r) for r in roads))
        config: dict[str, Any] = {}
        if maneuver_time_s is not None:
            config["maneuver"] = {"maneuver_time_max_s": maneuver_time_s}
        if regions is not None:
            config["regions"] = declared_regions(count, regions, SPACING_M)
        if config:
            r = await http.put("/v1/config", json=config, headers=operator)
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
        rows_before = await closed_instants(http, auditor)
        before = (await http.get("/metrics")).text
        cpu_before, wall_before = os.times(), time.monotonic()
        load_before = os.getloadavg()[0]
        server_before, pg_pids = cpu_s([server_pid]), postgres_pids()
        pg_before = cpu_s(pg_pids)
        player.measuring = True
        await asyncio.sleep(duration_s)
        player.measuring = False
        after = (await http.get("/metrics")).text
        cpu_after, wall_after = os.times(), time.monotonic()
        load_after = os.getloadavg()[0]
        server_after, pg_after = cpu_s([server_pid]), cpu_s(pg_pids)
        rows_after = await closed_instants(http, auditor)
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
        movers = await movers_by_region(http, auditor, rows_before)
    expected = {
        road.maneuver: None
        if regions is None
        else region_id(region_of_road(road.index, count, regions))
        for road in roads
    }
    by_region = region_figures(
        expected, player.regions_seen, player.ended, rows_before, rows_after, movers
    )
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
        "service_cpu_cores": cores(server_before, server_after, elapsed),
        "postgres_cpu_cores": cores(pg_before, pg_after, elapsed),
        "service_cores_per_maneuver": _per_maneuver(
            cores(server_before, server_after, elapsed), count
        ),
        "load_generator_cpu_share": round(
            (cpu_after.user + cpu_after.system - cpu_before.user - cpu_before.system)
            / (elapsed * (os.cpu_count() or 1)),
            3,
        ),
        "duration_s": round(elapsed, 1),
        "load_average_1m": [round(load_before, 2), round(load_after, 2)],
        "regions": regions,
        **by_region,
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


def arguments(argv: list[str] | None) -> argparse.Namespace:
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
    parser.add_argument(
        "--regions",
        default=None,
        help="N regions of road declared over each level's roads, in blocks (road i of R in"
        " region i*N//R; 1: one region holding every road), every period opened for no CAV so"
        " that each maneuver reads its region's C; a list (1,4) runs each level once per N,"
        " alternating, every level whatever it held. Default: none declared, each maneuver in"
        " a period opened for its C (its own C)",
    )
    parser.add_argument(
        "--repeat", type=int, default=1, help="run the levels (and regions) this many times"
    )
    parser.add_argument("--json", type=Path, required=True)
    return parser.parse_args(argv)


def serve_level(
    args: argparse.Namespace, count: int, regions: int | None, duration: float, t_max: float
) -> dict[str, Any]:
    """One level on a fresh service process (and a fresh schema on the local PostgreSQL)."""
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
                }
                | ({} if regions is None else UNCORROBORATED),
            )
        )
        row = asyncio.run(
            level(
                server.url,
                (server.operator_token, server.auditor_token),
                count,
                duration,
                args.settle,
                t_max,
                server.pid,
                args.advance_s,
                regions,
            )
        )
    row["held"] = held(row)
    return row


def describe(row: dict[str, Any]) -> str:
    regions = "" if row["regions"] is None else f"{row['regions']} region(s) "
    return (
        f"{row['maneuvers']:>4} maneuvers {regions}{row['vehicles']:>5} vehicles "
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
        f"load {row['load_average_1m']}  "
        f"region rows {row['region_rows']} (mismatched maneuvers "
        f"{len(row['region_mismatches'])}, strays {len(row['region_strays'])})  "
        f"{'held' if row['held'] else 'NOT held'}"
    )


def main(argv: list[str] | None = None) -> int:
    args = arguments(argv)
    try:
        levels = [
            int(x) for x in (args.levels or ("10,30" if args.quick else "10,30,100")).split(",")
        ]
        counts = parse_regions(args.regions, levels)
        if args.repeat < 1:
            raise ValueError(f"--repeat must be at least 1 (got {args.repeat})")
    except ValueError as exc:
        print(f"realtime: {exc}", file=sys.stderr)
        return 1
    duration = args.duration or (6.0 if args.quick else 10.0)
    maneuver_time_s = args.maneuver_time_s or args.settle + duration + 10.0
    ladder = counts == [None] and args.repeat == 1 and not args.every_level
    rows = []
    for _ in range(args.repeat):
        for count in levels:
            for regions in counts:
                row = serve_level(args, count, regions, duration, maneuver_time_s)
                rows.append(row)
                print(describe(row), flush=True)
            if ladder and not rows[-1]["held"] and count != levels[-1]:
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
        "regions": counts,
        "repeat": args.repeat,
        "note": "one service process; the load generator runs on the same two cores",
    }
    if counts != [None]:
        result["comparison"] = compare(rows)
        for group in result["comparison"]:
            print(describe_group(group))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"highest level held (lateness p99 < {1000 * DELTA_S / 2:.0f} ms, no overrun): {best}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
