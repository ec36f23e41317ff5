"""A fault campaign: SP replicas SIGKILLed at random moments while wall maneuvers run.

    python bench/failover.py [--quick] [--maneuvers N] [--kills K] [--pauses P]
                             [--overlapping] [--no-ladder] [--logs DIR] --json FILE

Three replicas (``app.cluster.Replicas``: uvicorn processes on one fresh PostgreSQL schema
behind a round-robin TCP balancer, each one killed started again) and N copies of the
paper's road (``bench/realtime.py``'s: 7 vehicles each, 2 tolled human drivers, every C
on the wall clock). This process plays every vehicle over its stream (reconnecting
through the balancer when its replica dies) and kills K times a replica that holds
leases, at a random moment once every replica is ready (the one killed before has started
again; ``--overlapping``: once another is ready, so that restarts overlap the next kills).
Then it reads the database:

- ``takeover_ms_p50`` / ``_max``: from a kill to the first tick stored after it of each
  maneuver the dead replica held (its /metrics, read just before the kill), and
  ``tick_gap_ms_max``: from the last tick before the kill to that one (the aim: the next
  t_k within 3 Delta of the last tick);
- ``ticks_lost``: ticks due by the end that are not stored, over the maneuvers under way;
  ``maneuvers_ended_early`` and why (a vehicle lost: a whole 3 Delta without its report);
- ``early_ticks``: ticks whose notification (``sp_ticks``, heard here on the machine's
  clock, the database's) came before their t_k: stored before t_k, so started before it;
  ``backward_pushes``: frames a vehicle's stream was pushed with a k below one it had
  been pushed for the same maneuver (across its reconnections); ``--pauses P``: P times,
  a replica that holds leases is stopped (SIGSTOP) past the lease's deposition and then
  resumed, between the kills;
- ``ticks_assessed_twice``: ledger rows for one (period, maneuver, driver, k) past the
  first;
  ``ticks_unassessed``: a human driver a stored tick measured with no ledger row;
- ``ledger_verified``, ``tokens_created_or_lost`` (every period closed; the drivers' and
  the pool's tokens against the top-ups);
- ``postgres``: its commit and row-write rates during the campaign (pg_stat_database) and
  the ceiling of tick-shaped writes (a snapshot update and a tick insert per transaction,
  4 writers) measured on its own;
- ``ladder``: ``bench/realtime.py``'s measure with 1, 2 and 3 replicas (ticks per second,
  lateness, overruns, lost vehicles; summed over the replicas' /metrics).

Everything shares the machine's two cores: the replicas, this load generator, and
PostgreSQL. Those figures say what two cores allow, not what N machines would.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import random
import re
import secrets
import sys
import tempfile
import threading
import time
import uuid
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import httpx
import psycopg
import websockets
from sqlalchemy import create_engine, text

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.append(str(Path(__file__).resolve().parent))

from paper_roads import (  # noqa: E402
    DELTA_S,
    GRACE_S,
    TOLL,
    TOP_UP,
    Player,
    Reported,
    Road,
    setup_road,
)
from readings import histogram, percentile, quantile  # noqa: E402
from realtime import fresh_schema  # noqa: E402

from app.cluster import Replicas  # noqa: E402
from db.replicas import libpq_url  # noqa: E402
from db.schema import upgrade_to_head  # noqa: E402
from wire.clock import ITS_EPOCH_UNIX_S, road_time_s  # noqa: E402

SETTLE_S = 1.5
"""After the last kill, how long the survivors run before the end is read."""
PAUSE_S = 3.5
"""How long a paused replica stays stopped: past the deposition (2 s) and a take-over."""


def environment(operator: str, auditor: str) -> dict[str, str]:
    return {
        "CCC_ENVIRONMENT": "production",
        "CCC_OPERATOR_TOKEN": operator,
        "CCC_AUDITOR_TOKEN": auditor,
        "CCC_MIGRATE_ON_START": "false",
        "CCC_DB_POOL_SIZE": "20",
        "CCC_WS_MESSAGES_PER_S": "100",
        "CCC_FIRST_REPORT_WINDOW_S": "600",
        "CCC_MANEUVER_IDLE_TIMEOUT_S": "600",
    }


class Reconnecting(Player):
    """Every vehicle's stream, opened again (through the balancer) when it drops."""

    reconnects = 0

    def __init__(self, url: str, roads: list[Road]) -> None:
        super().__init__(url, roads)
        self.backward = 0
        self.newest: dict[tuple[str, str], int] = {}

    async def vehicle(self, road: Road, vid: str, reported: Reported) -> None:
        headers = {"Authorization": f"Bearer {road.credentials[vid]}"}
        t = math.floor(road_time_s() / DELTA_S) * DELTA_S
        while self.running:
            try:
                async with websockets.connect(
                    f"{self.url}/v1/vehicles/{vid}/stream",
                    additional_headers=headers,
                    open_timeout=10,
                    max_queue=None,
                ) as ws:
                    reader = asyncio.get_running_loop().create_task(self.quietly(ws, vid))
                    while self.running:
                        t = max(t + DELTA_S, math.floor(road_time_s() / DELTA_S) * DELTA_S)
                        await asyncio.sleep(max(0.0, t - road_time_s()))
                        await ws.send(road.report(vid, t))
                        reported.add(vid)
                    reader.cancel()
            except Exception as exc:  # noqa: BLE001 - its replica died: open it again
                if self.running:
                    self.reconnects += 1
                    self.errors.append(f"{vid}: {exc!r}"[:120])
                    await asyncio.sleep(random.uniform(0.0, 0.05))

    async def quietly(self, ws: Any, vid: str = "") -> None:
        try:
            async for raw in ws:
                if '"pushed":true' in raw and '"k":' in raw:
                    self.pushed(vid, json.loads(raw))
        except websockets.ConnectionClosed:
            pass  # the sending side sees it too and opens the stream again

    def pushed(self, vid: str, frame: dict[str, Any]) -> None:
        """A pushed frame: its k may not fall below one this vehicle was pushed."""
        key = (vid, str(frame.get("maneuver_id")))
        k = int(frame["k"])
        if k < self.newest.get(key, -1):
            self.backward += 1
            self.errors.append(f"{vid}: pushed k={k} after k={self.newest[key]}")
        self.newest[key] = max(k, self.newest.get(key, -1))


def leases_of(metrics: str) -> set[str]:
    return set(re.findall(r'^sp_lease\{maneuver_id="([^"]+)"\} 1', metrics, re.M))


def ready(cluster: Replicas, index: int) -> bool:
    try:
        return httpx.get(f"{cluster.replicas[index].url}/readyz", timeout=1.0).status_code == 200
    except httpx.HTTPError:
        return False


def killer(
    cluster: Replicas,
    kills: int,
    stop: threading.Event,
    log: list[dict[str, Any]],
    overlapping: bool = False,
) -> None:
    """Kill a replica that holds leases, at a random moment once every replica is ready
    (the one killed before has started again: each kill is one death in a cluster at
    work); ``overlapping``: once any other is ready (one may still be starting again, its
    start-up taking a core from the survivors on two shared cores)."""
    rng = random.Random()
    while len(log) < kills and not stop.is_set():
        time.sleep(rng.uniform(0.3, 1.5))
        victims = [r.index for r in cluster.replicas if ready(cluster, r.index)]
        if len(victims) < (2 if overlapping else len(cluster.replicas)):
            continue  # a kill now could leave none (or one still starting)
        rng.shuffle(victims)
        for index in victims:
            try:
                held = leases_of(cluster.metrics(index))
            except httpx.HTTPError:
                continue
            if not held:
                continue
            killed_at = time.time()
            cluster.kill(index)
            log.append({"replica": index, "at_s": killed_at, "leases": sorted(held)})
            print(f"  kill {len(log)}: replica {index} with {len(held)} leases", flush=True)
            break


def pauser(
    cluster: Replicas, pauses: int, stop: threading.Event, log: list[dict[str, Any]]
) -> None:
    """Stop a replica that holds leases for ``PAUSE_S`` (its sessions live on: its
    leases are deposed), resume it, and wait until every replica is ready again."""
    rng = random.Random()
    while len(log) < pauses and not stop.is_set():
        time.sleep(rng.uniform(0.3, 1.5))
        if not all(ready(cluster, r.index) for r in cluster.replicas):
            continue
        for index in rng.sample(range(len(cluster.replicas)), len(cluster.replicas)):
            try:
                held = leases_of(cluster.metrics(index))
            except httpx.HTTPError:
                continue
            if held:
                cluster.pause(index)
                time.sleep(PAUSE_S)
                cluster.resume(index)
                log.append({"replica": index, "leases": len(held)})
                print(f"  pause {len(log)}: replica {index} with {len(held)} leases", flush=True)
                break


class TickListener:
    """Every tick notification (``sp_ticks``) as it arrives, on this machine's clock."""

    def __init__(self, url: str) -> None:
        self.conn = psycopg.connect(libpq_url(url), autocommit=True)
        self.conn.execute("LISTEN sp_ticks")
        self.heard: list[tuple[str, int, float]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._listen, daemon=True)
        self.thread.start()

    def _listen(self) -> None:
        while not self.stop.is_set():
            for notify in self.conn.notifies(timeout=0.5):
                note = json.loads(notify.payload)
                if note.get("e") is None:
                    self.heard.append((str(note["m"]), int(note["k"]), time.time()))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.conn.close()

    def early(self, starts: dict[str, float]) -> list[dict[str, Any]]:
        """The ticks heard of before their t_k (``starts``: each maneuver's t_0)."""
        found = []
        for m, k, at in self.heard:
            if m in starts:
                before_ms = 1000 * (starts[m] + k * DELTA_S - (at - ITS_EPOCH_UNIX_S))
                if before_ms > 0:
                    found.append(
                        {"maneuver": m, "k": k, "heard_before_t_k_ms": round(before_ms, 1)}
                    )
        return found


async def request(http: httpx.AsyncClient, road: Road, maneuver_id: str) -> httpx.Response:
    return await http.post(
        "/v1/maneuvers",
        json={
            "maneuver_id": maneuver_id,
            "obstacle_id": road.obstacle,
            "period_id": maneuver_id,
            "clock": "wall",
        },
        headers={"Authorization": f"Bearer {road.credentials[road.cav]}"},
    )


class Waves:
    """Each road's maneuvers one after another: a maneuver of vehicles that do not follow
    the advice fails at t_0 + T (41 ticks); its period is closed and the next opened."""

    def __init__(self, url: str, operator: dict[str, str], player: Player) -> None:
        self.url, self.operator, self.player = url, operator, player
        self.running = True
        self.maneuvers: dict[str, list[str]] = {}
        """Per road, its maneuvers (= periods), the oldest first."""
        self.kept_tokens: dict[str, int] = {}
        """Per road, what its closed periods left in the pool."""
        self.open_periods: dict[str, set[str]] = {}
        """Per road, its periods not closed yet."""

    async def drive(self, road: Road) -> None:
        async with httpx.AsyncClient(base_url=self.url, timeout=30) as http:
            wave = 0
            current = road.maneuver  # setup_road opened its period
            self.open_periods.setdefault(road.maneuver, set()).add(current)
            while self.running:
                if not await self.start(http, road, current):
                    return
                self.maneuvers.setdefault(road.maneuver, []).append(current)
                while self.running:
                    await asyncio.sleep(0.5)
                    m = await self._retry(
                        lambda c=current: http.get(f"/v1/maneuvers/{c}", headers=self.operator)
                    )
                    if m.status_code == 200 and m.json()["phase"] in ("completed", "failed"):
                        break
                if not self.running:
                    return
                await self.close(http, road, current)
                wave += 1
                current = f"{road.maneuver}w{wave}"
                self.open_periods[road.maneuver].add(current)
                await self._retry(
                    lambda c=current: http.post(
                        "/v1/periods",
                        json={
                            "period_id": c,
                            "cav_id": road.cav,
                            "tolls_tokens": {h: TOLL for h in road.humans},
                        },
                        headers=self.operator,
                    )
                )

    async def start(self, http: httpx.AsyncClient, road: Road, maneuver_id: str) -> bool:
        """Request the lane change; again while the road is not ready for it (a vehicle
        not heard from around t_0: its stream reconnecting)."""
        for _ in range(20):
            r = await self._retry(lambda: request(http, road, maneuver_id))
            if r.status_code == 201 or (r.status_code == 409 and "exists" in r.text):
                return True  # (409: created by a request whose answer was lost)
            self.player.errors.append(f"{maneuver_id}: {r.status_code} {r.text[:120]}")
            await asyncio.sleep(0.5)
        return False

    async def close(self, http: httpx.AsyncClient, road: Road, period_id: str) -> None:
        r = await self._retry(
            lambda: http.post(f"/v1/periods/{period_id}/close", headers=self.operator)
        )
        if r.status_code != 200:
            self.player.errors.append(f"close {period_id}: {r.status_code} {r.text[:100]}")
            return
        self.open_periods.get(road.maneuver, set()).discard(period_id)
        settled = r.json()
        kept = sum(settled["charged_tokens"].values()) - sum(
            settled["redistributed_tokens"].values()
        )
        self.kept_tokens[road.maneuver] = self.kept_tokens.get(road.maneuver, 0) + kept

    async def _retry(self, call: Any) -> httpx.Response:
        """A call through the balancer, again when its replica died under it."""
        for attempt in range(20):
            try:
                return await call()
            except httpx.TransportError:
                await asyncio.sleep(min(1.0, 0.05 * 2**attempt))
        return await call()


async def start_roads(
    url: str, roads: list[Road], operator: dict[str, str], player: Player
) -> list[asyncio.Task[None]]:
    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        for road in roads:
            await setup_road(http, road, operator)
        now = road_time_s()
        for road in roads:
            road.t0 = now
        firsts = {road.maneuver: Reported(len(road.kinds)) for road in roads}
        tasks = [
            asyncio.get_running_loop().create_task(player.vehicle(road, vid, firsts[road.maneuver]))
            for road in roads
            for vid in road.kinds
        ]
        for road in roads:
            await firsts[road.maneuver].event.wait()
        await asyncio.sleep(2 * DELTA_S)
    return tasks


def pg_counters(url: str) -> dict[str, float]:
    engine = create_engine(url)
    with engine.connect() as conn:
        row = conn.execute(
            text(
                "SELECT xact_commit, tup_inserted + tup_updated + tup_deleted "
                "FROM pg_stat_database WHERE datname = current_database()"
            )
        ).one()
    engine.dispose()
    return {"commits": float(row[0]), "rows": float(row[1]), "at": time.monotonic()}


async def campaign(
    cluster: Replicas,
    url: str,
    tokens: tuple[str, str],
    count: int,
    kills: int,
    overlapping: bool = False,
    pauses: int = 0,
) -> dict[str, Any]:
    operator = {"Authorization": f"Bearer {tokens[0]}"}
    listener = TickListener(url)
    roads = [Road(i, uuid.uuid4().hex[:4]) for i in range(count)]
    player = Reconnecting(cluster.url, roads)
    tasks = await start_roads(cluster.url, roads, operator, player)
    waves = Waves(cluster.url, operator, player)
    drivers = [asyncio.get_running_loop().create_task(waves.drive(r)) for r in roads]
    await asyncio.sleep(1.0)
    log: list[dict[str, Any]] = []
    stop = threading.Event()
    pg_before = pg_counters(url)
    started = time.monotonic()
    await asyncio.to_thread(killer, cluster, kills, stop, log, overlapping)
    paused: list[dict[str, Any]] = []
    await asyncio.to_thread(pauser, cluster, pauses, stop, paused)
    await asyncio.sleep(SETTLE_S)
    pg_after = pg_counters(url)
    measured_at_s = road_time_s()
    window_s = time.monotonic() - started
    state = await asyncio.to_thread(read_ticks, url)
    await asyncio.sleep(2.0)  # a tick due at the end but late is stored by now
    later = await asyncio.to_thread(read_ticks, url)
    waves.running = False
    await asyncio.gather(*drivers, return_exceptions=True)
    player.running = False
    await asyncio.gather(*tasks, return_exceptions=True)
    await asyncio.sleep(1.0)  # the maneuvers end (their vehicles silent), assessed first
    ledger = await settle(cluster.url, tokens, roads, waves)
    ledger |= await asyncio.to_thread(assessments, url)
    starts = {m[0]: float(m[2]) for m in state["maneuvers"]}
    result = takeovers(log, state["ticks"], starts)
    result |= lost_ticks(state["maneuvers"], later["maneuvers"], measured_at_s)
    listener.close()
    early = listener.early(starts)
    result |= {
        "early_ticks": len(early),
        "early_tick_detail": early[:10],
        "ticks_heard": len(listener.heard),
        "backward_pushes": player.backward,
        "pauses": len(paused),
    }
    result["maneuvers_run"] = sum(len(v) for v in waves.maneuvers.values())
    result["errors"] = player.errors[:5]
    seconds = pg_after["at"] - pg_before["at"]
    result |= ledger | {
        "maneuvers": count,
        "campaign_s": round(window_s, 1),
        "stream_reconnects": player.reconnects,
        "postgres_commits_per_s": round((pg_after["commits"] - pg_before["commits"]) / seconds),
        "postgres_rows_written_per_s": round((pg_after["rows"] - pg_before["rows"]) / seconds),
        "replica_starts": [r.starts for r in cluster.replicas],
    }
    return result


def read_ticks(url: str) -> dict[str, Any]:
    engine = create_engine(url)
    with engine.connect() as conn:
        ticks = conn.execute(
            text("SELECT maneuver_id, k, created_at_us FROM sp_maneuver_ticks ORDER BY 1, 2")
        ).all()
        maneuvers = conn.execute(
            text("SELECT maneuver_id, next_k, start_s, phase, ended_reason FROM sp_maneuvers")
        ).all()
    engine.dispose()
    by: dict[str, list[tuple[int, int]]] = {}
    for m, k, at in ticks:
        by.setdefault(m, []).append((int(k), int(at)))
    return {"ticks": by, "maneuvers": [tuple(r) for r in maneuvers]}


def takeovers(
    log: list[dict[str, Any]],
    ticks: dict[str, list[tuple[int, int]]],
    starts: dict[str, float] | None = None,
) -> dict[str, Any]:
    """The takeovers' figures, and each one's detail: the k stored first after the kill,
    and how far past its due instant (t_k plus the report grace) it was stored
    (``starts``: each maneuver's t_0 on the road's clock)."""
    takeover_ms, gap_ms, missing, detail = [], [], 0, []
    for kill in log:
        at_us = kill["at_s"] * 1e6
        for m in kill["leases"]:
            stored = ticks.get(m, [])
            after = [(at, k) for k, at in stored if at > at_us]
            before = [at for _, at in stored if at <= at_us]
            if not after:
                missing += 1
                continue
            first_us, k = min(after)
            takeover_ms.append((first_us - at_us) / 1000)
            if before:
                gap_ms.append((first_us - max(before)) / 1000)
            row = {"maneuver": m, "k": k, "takeover_ms": _round(takeover_ms[-1])}
            if starts and m in starts:
                due_unix_s = starts[m] + k * DELTA_S + GRACE_S + ITS_EPOCH_UNIX_S
                row["due_after_kill_ms"] = _round((due_unix_s * 1e6 - at_us) / 1000)
                row["stored_past_due_ms"] = _round((first_us - due_unix_s * 1e6) / 1000)
            detail.append(row)
    for m, stored in ticks.items():  # stored once each, 0..n-1
        assert [k for k, _ in stored] == list(range(len(stored))), m
    return {
        "kills": len(log),
        "leases_taken_over": len(takeover_ms),
        "takeovers_missing": missing,
        "takeover_ms_p50": _round(percentile(takeover_ms, 0.5)),
        "takeover_ms_p99": _round(percentile(takeover_ms, 0.99)),
        "takeover_ms_max": _round(max(takeover_ms, default=None)),
        "tick_gap_ms_p50": _round(percentile(gap_ms, 0.5)),
        "tick_gap_ms_max": _round(max(gap_ms, default=None)),
        "takeovers_within_3_delta": sum(1 for g in gap_ms if g <= 3000 * DELTA_S),
        "takeover_detail": detail,
    }


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 1)


def lost_ticks(
    maneuvers: list[tuple[Any, ...]], later: list[tuple[Any, ...]], at_s: float
) -> dict[str, Any]:
    """Ticks due by ``at_s`` not stored 2 s later in maneuvers still under way (a tick
    cannot be skipped: k counts up one by one and t_k = t_0 + k Delta, checked above);
    and the maneuvers that ended, by why."""
    lost, late, past_t = 0, 0, 0
    behind: list[dict[str, Any]] = []
    ended: dict[str, int] = {}
    after = {row[0]: row for row in later}
    for m, next_k, start_s, phase, reason in maneuvers:
        if phase in ("completed", "failed") and reason is None:
            past_t += 1  # the planner's own end: infeasible past t_0 + T, every tick in
            continue
        if phase in ("completed", "failed"):
            key = reason.split(":")[0]
            ended[key] = ended.get(key, 0) + 1
            continue
        due = math.floor((at_s - GRACE_S - start_s) / DELTA_S) + 1
        late += max(0, due - int(next_k))
        _, next_k_later, _, phase_later, _ = after[m]
        if phase_later not in ("completed", "failed"):
            lost += max(0, due - int(next_k_later))
        if due > int(next_k):
            behind.append({"maneuver": m, "next_k": int(next_k), "due_k": due, "phase": phase})
    return {
        "ticks_lost": lost,
        "ticks_late_at_the_end": late,
        "maneuvers_ended_early": ended,
        "maneuvers_ended_past_T": past_t,
        "maneuvers_behind": behind,
    }


async def settle(
    url: str, tokens: tuple[str, str], roads: list[Road], waves: Waves
) -> dict[str, Any]:
    """Close every road's last period; its drivers' tokens and what the pool kept of
    its periods against what was topped up."""
    auditor = {"Authorization": f"Bearer {tokens[1]}"}
    created_or_lost = 0
    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        for road in roads:
            for period_id in sorted(waves.open_periods.get(road.maneuver, ())):
                await waves.close(http, road, period_id)
            held = waves.kept_tokens.get(road.maneuver, 0)
            for h in road.humans:
                wallet = (await http.get(f"/v1/wallets/{h}", headers=auditor)).json()
                held += wallet["available_tokens"]
            created_or_lost += abs(TOP_UP * len(road.humans) - held)
        verified = (await http.get("/v1/ledger/verify", headers=auditor)).json()
    return {
        "ledger_verified": bool(verified.get("clean")),
        "tokens_created_or_lost": created_or_lost,
        "toll_tokens": TOLL,
    }


def assessments(url: str) -> dict[str, int]:
    engine = create_engine(url)
    with engine.connect() as conn:
        twice = conn.execute(
            text(
                "SELECT coalesce(sum(n - 1), 0) FROM (SELECT count(*) AS n FROM "
                "ledger_assessments GROUP BY period_id, maneuver_id, vehicle_id, k) AS t"
            )
        ).scalar_one()
        unassessed = conn.execute(  # a measured human driver of a tick with no ledger row
            text(
                "SELECT count(*) FROM sp_maneuver_ticks t JOIN sp_maneuvers m USING "
                "(maneuver_id) CROSS JOIN LATERAL jsonb_object_keys(CASE WHEN "
                "jsonb_typeof(t.record_json::jsonb -> 'assessment') = 'object' THEN "
                "t.record_json::jsonb -> 'assessment' -> 'agents' ELSE '{}'::jsonb END) AS v(vid) "
                "JOIN sp_vehicles s ON s.vehicle_id = v.vid AND s.station_type = 'HDV' "
                "WHERE m.period_id IS NOT NULL AND NOT EXISTS (SELECT 1 FROM "
                "ledger_assessments a WHERE a.period_id = m.period_id AND a.k = t.k "
                "AND a.maneuver_id = m.maneuver_id "
                "AND a.vehicle_id = v.vid)"
            )
        ).scalar_one()
    engine.dispose()
    return {"ticks_assessed_twice": int(twice), "ticks_unassessed": int(unassessed)}


def write_ceiling(url: str, seconds: float = 4.0, writers: int = 4) -> dict[str, Any]:
    """Tick-shaped transactions per second PostgreSQL stores here: a 3 KB snapshot
    updated and a 3 KB tick inserted per commit, ``writers`` at once."""
    engine = create_engine(url, pool_size=writers)
    blob = json.dumps({"x": [random.random() for _ in range(150)]})
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE bench_snap (id int PRIMARY KEY, v int, doc text)"))
        conn.execute(text("CREATE TABLE bench_tick (id int, k int, doc text, PRIMARY KEY (id, k))"))
        conn.execute(
            text("INSERT INTO bench_snap SELECT g, 0, '' FROM generate_series(0, :n) g"),
            {"n": writers},
        )
    counts = [0] * writers
    deadline = time.monotonic() + seconds

    def write(i: int) -> None:
        k = 0
        while time.monotonic() < deadline:
            with engine.begin() as conn:
                conn.execute(
                    text("UPDATE bench_snap SET v = v + 1, doc = :d WHERE id = :i"),
                    {"d": blob, "i": i},
                )
                conn.execute(
                    text("INSERT INTO bench_tick VALUES (:i, :k, :d)"), {"i": i, "k": k, "d": blob}
                )
            k += 1
        counts[i] = k

    threads = [threading.Thread(target=write, args=(i,)) for i in range(writers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    engine.dispose()
    return {"tick_writes_per_s": round(sum(counts) / seconds), "writers": writers}


async def ladder_level(cluster: Replicas, tokens: tuple[str, str], count: int, duration_s: float):
    operator = {"Authorization": f"Bearer {tokens[0]}"}
    roads = [Road(i, uuid.uuid4().hex[:4]) for i in range(count)]
    player = Player(cluster.url, roads)
    tasks = await start_roads(cluster.url, roads, operator, player)
    waves = Waves(cluster.url, operator, player)
    drivers = [asyncio.get_running_loop().create_task(waves.drive(r)) for r in roads]
    await asyncio.sleep(1.0)
    before = [cluster.metrics(r.index) for r in cluster.replicas]
    started = time.monotonic()
    await asyncio.sleep(duration_s)
    after = [cluster.metrics(r.index) for r in cluster.replicas]
    elapsed = time.monotonic() - started
    waves.running = False
    await asyncio.gather(*drivers, return_exceptions=True)
    player.running = False
    await asyncio.gather(*tasks, return_exceptions=True)

    def summed(texts: list[str], name: str) -> dict[float, float]:
        total: dict[float, float] = {}
        for t in texts:
            for bound, value in histogram(t, name).items():
                total[bound] = total.get(bound, 0.0) + value
        return total

    def count_of(texts: list[str], name: str) -> float:
        return sum(
            float(m.group(1))
            for t in texts
            for m in re.finditer(rf"^{name} ([0-9.e+-]+)$", t, re.M)
        )

    lateness = (
        summed(before, "sp_tick_lateness_seconds"),
        summed(after, "sp_tick_lateness_seconds"),
    )
    ticks = count_of(after, "sp_tick_lateness_seconds_count") - count_of(
        before, "sp_tick_lateness_seconds_count"
    )
    p50, p99 = quantile(*lateness, 0.5), quantile(*lateness, 0.99)
    return {
        "replicas": len(cluster.replicas),
        "maneuvers": count,
        "ticks_per_s": round(ticks / elapsed, 1),
        "ticks_due_per_s": round(count / DELTA_S, 1),
        "tick_lateness_ms_p50": None if p50 is None else round(1000 * p50, 1),
        "tick_lateness_ms_p99": None if p99 is None else round(1000 * p99, 1),
        "overruns": int(count_of(after, "sp_tick_overruns_total")),
        "lost_vehicles": int(count_of(after, "sp_lost_vehicles_total")),
        "leases_held": [len(leases_of(t)) for t in after],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="8 kills, 3 maneuvers, a short ladder")
    parser.add_argument("--maneuvers", type=int, default=None)
    parser.add_argument("--kills", type=int, default=None)
    parser.add_argument("--ladder", default=None, help="maneuvers per ladder level (default 6)")
    parser.add_argument(
        "--lost-after-periods",
        default=None,
        help="CCC_LOST_AFTER_PERIODS for the replicas (default the service's, 3)",
    )
    parser.add_argument("--logs", type=Path, default=None, help="keep the replicas' logs here")
    parser.add_argument("--no-ladder", action="store_true", help="the campaign only")
    parser.add_argument(
        "--overlapping",
        action="store_true",
        help="kill once any other replica is ready (restarts overlap the next kills)",
    )
    parser.add_argument(
        "--pauses", type=int, default=0, help="replicas stopped past the lease and resumed"
    )
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()
    count = args.maneuvers or 3
    kills = args.kills or (8 if args.quick else 30)
    ladder_count = int(args.ladder or (3 if args.quick else 6))
    tokens = (secrets.token_urlsafe(24), secrets.token_urlsafe(24))
    env = environment(*tokens)
    if args.lost_after_periods is not None:
        env["CCC_LOST_AFTER_PERIODS"] = str(args.lost_after_periods)
    result: dict[str, Any] = {
        "delta_s": DELTA_S,
        "replicas": 3,
        "lost_after_periods": float(args.lost_after_periods or 3),
    }
    with ExitStack() as stack, tempfile.TemporaryDirectory(prefix="failover-") as directory:
        url = fresh_schema(stack)
        upgrade_to_head(url)
        logs = args.logs or Path(directory)
        logs.mkdir(parents=True, exist_ok=True)
        with Replicas(3, url, env, logs) as cluster:
            print(f"campaign: {count} maneuvers, {kills} kills across 3 replicas", flush=True)
            result |= asyncio.run(
                campaign(cluster, url, tokens, count, kills, args.overlapping, args.pauses)
            )
            result["kills_overlapping_restarts"] = args.overlapping
        result["postgres_write_ceiling"] = write_ceiling(url)
    ladder = []
    for replicas in () if args.no_ladder else (1, 2, 3):
        with ExitStack() as stack, tempfile.TemporaryDirectory(prefix="ladder-") as directory:
            url = fresh_schema(stack)
            upgrade_to_head(url)
            with Replicas(replicas, url, env, Path(directory)) as cluster:
                row = asyncio.run(ladder_level(cluster, tokens, ladder_count, 6.0))
        print(f"  ladder: {row}", flush=True)
        ladder.append(row)
    result["ladder"] = ladder
    result["note"] = "the replicas, the load generator and PostgreSQL share the machine's two cores"
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "ladder"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
