"""Replay the attacks of the adversarial probe against a running service on PostgreSQL.

    python bench/abuse.py [--quick] [--database-url URL] --json FILE

Starts the service (uvicorn, one worker, in a subprocess) on a fresh PostgreSQL schema
(the machine's server by default), plays each attack against it over HTTP and WebSocket,
and reports per attack whether the defence held and the figure that shows it (tokens
charged against the honest run, resident memory, status codes, latencies). At the end:
the ledger's verdict and the tokens created or lost (every token issued is in a wallet or
in the pool). Prints a table; writes JSON.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import socket
import statistics
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any
from urllib.parse import quote, urlparse

# Run as `python bench/abuse.py`, this file's folder comes first on sys.path; nothing in it
# shadows a package, but keep the import path the project's own.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import httpx  # noqa: E402
import websockets.sync.client as ws_client  # noqa: E402
from sqlalchemy import create_engine, text  # noqa: E402

from planner.record import TickRecord  # noqa: E402
from planner.vehicles import FAST_LANE, lane_index  # noqa: E402
from sim.closed_loop import build_world  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim_client.embedded import Server, embedded_server  # noqa: E402

POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
SERVICE_SETTINGS = {
    "CCC_MANEUVER_IDLE_TIMEOUT_S": "2",
    "CCC_PERIOD_EXPIRY_SCAN_S": "0.5",
    "CCC_CREDENTIAL_RECHECK_S": "0.5",
    "CCC_HEAD_TIMEOUT_S": "1",
    "CCC_DB_LOCK_TIMEOUT_MS": "200",
}
HUMAN = "4"  # the paper's non-complier

Also = Callable[
    [float, dict[str, tuple[float, float, float]], dict[str, tuple[float, float, float]]], None
]
"""More reports of a paper run's Delta: given t, the road's true (x, y, v) by station id
and what each reported (shifted as the run's road is)."""


@contextmanager
def schema(url: str) -> Iterator[str]:
    """A fresh PostgreSQL schema (dropped at the end), as the search path of a URL."""
    name = f"abuse_{uuid.uuid4().hex[:10]}"
    admin = create_engine(url)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{name}"'))
    try:
        separator = "&" if "?" in url else "?"
        yield f"{url}{separator}options={quote(f'-csearch_path={name}')}"
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{name}" CASCADE'))
        admin.dispose()


class Api:
    """The service as its operator, its auditor and its vehicles call it."""

    def __init__(self, server: Server) -> None:
        self.server = server
        self.http = httpx.Client(base_url=server.url, timeout=60.0)
        self.operator = {"Authorization": f"Bearer {server.operator_token}"}
        self.auditor = {"Authorization": f"Bearer {server.auditor_token}"}
        self.issued = 0
        self.charged = 0
        self.registered: list[str] = []
        self.runs = 0

    def register(self, vid: str, kind: str, **fields: Any) -> dict[str, str]:
        body = {"station_id": vid, "station_type": kind, **fields}
        r = self.http.post("/v1/vehicles", json=body, headers=self.operator)
        r.raise_for_status()
        self.registered.append(vid)
        return {"Authorization": f"Bearer {r.json()['credential']}"}

    def top_up(self, vid: str, tokens: int) -> None:
        body = {"transfer_id": f"top-{vid}", "amount_tokens": tokens}
        self.http.post(f"/v1/wallets/{vid}/top-ups", json=body, headers=self.operator)
        self.issued += tokens

    def close(self, period_id: str) -> dict[str, Any]:
        settled: dict[str, Any] = self.http.post(
            f"/v1/periods/{period_id}/close", headers=self.operator
        ).json()
        self.charged += sum(settled["charged_tokens"].values())
        return settled

    def rss_kib(self) -> int:
        for line in Path(f"/proc/{self.server.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return 0


# -- the paper's scenario through HTTP ----------------------------------------------------


def paper_run(
    api: Api,
    prefix: str,
    *,
    lying: bool = False,
    observing: bool = False,
    far_future_at_k: int | None = None,
    flood_reports: int = 0,
    also: Also | None = None,
    untolled: tuple[str, ...] = (),
    ticks: int = 200,
) -> dict[str, Any]:
    """One lane change of the paper's scenario, its vehicles prefixed and the whole road
    shifted 100 km on from the previous run's (so runs never see each other); what HDV 4
    forfeited, the tick latencies and the notes of t_0. ``also`` reports more after the
    road's own reports of each Delta; the drivers ``untolled`` have no toll in the period;
    a run cut short after ``ticks`` ticks is aborted."""
    paper = load_scenario()
    api.runs += 1
    shift = 100_000.0 * api.runs
    sid = {v.id: f"{prefix}-{v.id}" for v in paper.vehicles}
    auth = {
        v.id: api.register(sid[v.id], v.kind, proclivity=v.proclivity, desired_speed_mps=v.desired)
        for v in paper.vehicles
    }
    humans = [v.id for v in paper.fast_lane if v.kind == "HDV"]
    for h in humans:
        api.top_up(sid[h], 100)
    period = f"{prefix}-p"
    tolls = {sid[h]: 20 for h in humans if h not in untolled}
    body = {"period_id": period, "cav_id": sid["C"], "tolls_tokens": tolls}
    api.http.post("/v1/periods", json=body, headers=api.operator).raise_for_status()
    world = build_world(paper)
    kinds = {v.id: v.kind for v in paper.vehicles}
    advice: TickRecord | None = None

    def report_all() -> None:
        truth: dict[str, tuple[float, float, float]] = {}
        said: dict[str, tuple[float, float, float]] = {}
        for vid, state in world.states().items():
            x, v = state.x_m, state.speed_mps
            if vid == HUMAN and lying and advice is not None:
                x, v, _ = advice.references[HUMAN].trajectory().at(world.time_s)
            body: dict[str, Any] = {
                "generation_time_s": world.time_s,
                "position": {"x_m": x + shift, "y_m": state.y_m},
                "heading_rad": state.heading_rad,
                "speed_mps": v,
            }
            if observing and kinds[vid] == "CAV":
                body["observations"] = [
                    {
                        "station_id": sid[o],
                        "position": {"x_m": s.x_m + shift, "y_m": s.y_m},
                        "speed_mps": s.speed_mps,
                        "position_sigma_m": 0.02,
                        "speed_sigma_mps": 0.02,
                    }
                    for o, s in world.states().items()
                    if o not in (vid, "U")
                    and lane_index(s.y_m, 4.0) == FAST_LANE
                    and abs(s.x_m - state.x_m) <= 60.0
                ]
            api.http.post(f"/v1/vehicles/{sid[vid]}/reports", json=body, headers=auth[vid])
            truth[vid] = (state.x_m + shift, state.y_m, state.speed_mps)
            said[vid] = (x + shift, state.y_m, v)
        if also is not None:
            also(
                world.time_s,
                {sid[v]: s for v, s in truth.items()},
                {sid[v]: s for v, s in said.items()},
            )

    report_all()
    if flood_reports:
        flood_history(api, sid[HUMAN], auth[HUMAN], flood_reports, shift)
    body = {"maneuver_id": f"{prefix}-m", "obstacle_id": sid["U"], "period_id": period}
    api.http.post("/v1/maneuvers", json=body, headers=auth["C"]).raise_for_status()
    latencies, notes = [], []
    for k in range(ticks):
        if far_future_at_k == k:
            far = {
                "generation_time_s": 1e9,
                "position": {"x_m": shift, "y_m": 4.0},
                "heading_rad": 0.0,
                "speed_mps": 25.0,
            }
            api.http.post(f"/v1/vehicles/{sid[HUMAN]}/reports", json=far, headers=auth[HUMAN])
        started = time.perf_counter()
        r = api.http.post(
            f"/v1/maneuvers/{prefix}-m/ticks", json={"time_s": world.time_s}, headers=auth["C"]
        )
        latencies.append(1000 * (time.perf_counter() - started))
        if r.status_code != 200:
            why = api.http.get(f"/v1/maneuvers/{prefix}-m", headers=api.auditor).json()
            raise RuntimeError(f"tick {k} of {prefix}: {r.status_code} {r.text}: {why}")
        record = TickRecord.from_dict(r.json()["record"])
        notes = notes or list(record.notes)
        if record.phase.ended:
            break
        advice = _local(record, prefix, shift)
        world.advance(advice, paper.maneuver.sampling_period_s)
        report_all()
    if not record.phase.ended:
        api.http.post(f"/v1/maneuvers/{prefix}-m/abort", headers=api.operator)
    settled = api.close(period)
    return {
        "forfeited": settled["charged_tokens"].get(sid[HUMAN], 0),
        "tick_ms_p50": statistics.median(latencies),
        "phase": record.phase.value,
        "notes_t0": notes,
    }


def _local(record: TickRecord, prefix: str, shift: float) -> TickRecord:
    """The record with the scenario's own ids and positions, as the world knows them."""
    strip = len(prefix) + 1
    data = record.to_dict()
    for key in ("references", "numbering"):
        data[key] = {v[strip:]: value for v, value in data[key].items()}
    for reference in data["references"].values():
        reference["x0_m"] -= shift
    if data["lateral"] is not None:
        data["lateral"]["states"] = [[x - shift, y, h] for x, y, h in data["lateral"]["states"]]
    costs = data["costs_in_force"]
    costs["individual_cost"] = {v[strip:]: c for v, c in costs["individual_cost"].items()}
    return TickRecord.from_dict(data)


def flood_history(api: Api, vid: str, auth: dict[str, str], count: int, shift: float) -> None:
    """``count`` reports 1 ms apart of the vehicle's clock, in batches."""
    for start in range(0, count, 2000):
        reports = [
            {
                "generation_time_s": 0.0005 + (start + i) * 1e-6,
                "position": {"x_m": shift + 20.0, "y_m": 4.0},
                "heading_rad": 0.0,
                "speed_mps": 26.0,
            }
            for i in range(min(2000, count - start))
        ]
        api.http.post(f"/v1/vehicles/{vid}/reports", json={"reports": reports}, headers=auth)


# -- the attacks --------------------------------------------------------------------------


def far_future(api: Api, honest: dict[str, Any]) -> dict[str, Any]:
    auth = api.register("ffx-1", "HDV")
    api.http.post("/v1/vehicles/ffx-1/reports", json=_report(1.0), headers=auth)
    refused = api.http.post("/v1/vehicles/ffx-1/reports", json=_report(1e9), headers=auth)
    later = api.http.post("/v1/vehicles/ffx-1/reports", json=_report(1.1), headers=auth)
    attacked = paper_run(api, "ff", far_future_at_k=10)
    held = (
        refused.status_code == 422
        and later.json().get("stored") == 1
        and attacked["forfeited"] >= honest["forfeited"]
    )
    return {
        "held": held,
        "status_far_future": refused.status_code,
        "later_report_stored": later.json().get("stored") == 1,
        "tokens_charged_honest": honest["forfeited"],
        "tokens_charged_attacked": attacked["forfeited"],
    }


def claim_period(api: Api) -> dict[str, Any]:
    rightful = api.register("cp-C", "CAV", desired_speed_mps=30.0)
    rogue = api.register("cp-R", "CAV", desired_speed_mps=30.0)
    obstacle = api.register("cp-U", "obstacle")
    api.register("cp-H", "HDV")
    api.top_up("cp-H", 100)
    body = {"period_id": "cp-p", "cav_id": "cp-C", "tolls_tokens": {"cp-H": 10}}
    api.http.post("/v1/periods", json=body, headers=api.operator)
    for vid, auth, x in (("cp-C", rightful, 0.0), ("cp-R", rogue, 1.0), ("cp-U", obstacle, 40.0)):
        api.http.post(f"/v1/vehicles/{vid}/reports", json=_report(0.0, x, 0.0), headers=auth)
    claim = {"maneuver_id": "cp-evil", "obstacle_id": "cp-U", "period_id": "cp-p"}
    stolen = api.http.post("/v1/maneuvers", json=claim, headers=rogue)
    own = {"maneuver_id": "cp-m", "obstacle_id": "cp-U", "period_id": "cp-p"}
    kept = api.http.post("/v1/maneuvers", json=own, headers=rightful)
    api.http.post("/v1/maneuvers/cp-m/abort", headers=api.operator)
    api.close("cp-p")
    return {
        "held": stolen.status_code == 403 and kept.status_code == 201,
        "status_rogue": stolen.status_code,
        "status_rightful": kept.status_code,
    }


def lying_driver(api: Api) -> dict[str, Any]:
    honest = paper_run(api, "lh", observing=True)
    liar = paper_run(api, "ll", lying=True, observing=True)
    unseen = paper_run(api, "lu", lying=True, observing=False)
    return {
        "held": liar["forfeited"] == honest["forfeited"] > 0,
        "tokens_charged_honest_observed": honest["forfeited"],
        "tokens_charged_liar_observed": liar["forfeited"],
        "tokens_charged_liar_unobserved": unseen["forfeited"],
        "note": "with nobody observing it, a liar is believed (docs/security.md)",
    }


def big_bodies(api: Api, megabytes: int) -> dict[str, Any]:
    before = api.rss_kib()

    def chunks() -> Iterator[bytes]:
        block = b"x" * (1 << 20)
        for _ in range(megabytes):
            yield block

    stranger = api.http.post("/v1/vehicles", content=chunks())
    auth = api.register("bb-1", "HDV")
    member = api.http.post("/v1/vehicles/bb-1/reports", content=chunks(), headers=auth)
    grown_mib = (api.rss_kib() - before) / 1024
    return {
        "held": stranger.status_code == 401 and member.status_code == 413 and grown_mib < 100,
        "status_unauthenticated": stranger.status_code,
        "status_authenticated": member.status_code,
        "body_mib": megabytes,
        "rss_growth_mib": round(grown_mib, 1),
    }


def stalled_writer(api: Api, url: str) -> dict[str, Any]:
    auth = api.register("sw-1", "HDV")
    blocker = create_engine(url)
    with blocker.connect() as conn:
        conn.execute(text("LOCK TABLE sp_reports IN ACCESS EXCLUSIVE MODE"))
        started = time.perf_counter()
        r = api.http.post("/v1/vehicles/sw-1/reports", json=_report(0.1), headers=auth)
        waited_s = time.perf_counter() - started
        conn.execute(text("LOCK TABLE alembic_version IN ACCESS EXCLUSIVE MODE"))
        ready = api.http.get("/readyz")
        conn.rollback()
    blocker.dispose()
    after = api.http.post("/v1/vehicles/sw-1/reports", json=_report(0.2), headers=auth)
    return {
        "held": r.status_code == 503
        and "retry-after" in r.headers
        and ready.json() == {"status": "database unreachable"}
        and after.status_code == 200,
        "status_while_locked": r.status_code,
        "answered_after_s": round(waited_s, 2),
        "readyz_while_locked": ready.json(),
        "status_after": after.status_code,
    }


def history_flood(api: Api, honest: dict[str, Any], count: int) -> dict[str, Any]:
    flooded = paper_run(api, "hf", flood_reports=count)
    ratio = flooded["tick_ms_p50"] / honest["tick_ms_p50"]
    return {
        "held": ratio < 2.0,
        "reports_flooded": count,
        "tick_ms_p50_honest": round(honest["tick_ms_p50"], 1),
        "tick_ms_p50_flooded": round(flooded["tick_ms_p50"], 1),
    }


def maneuver_flood(api: Api, requests: int) -> dict[str, Any]:
    cav = api.register("mf-C", "CAV", desired_speed_mps=30.0)
    obstacle = api.register("mf-U", "obstacle")
    api.http.post("/v1/vehicles/mf-C/reports", json=_report(0.0, 0.0, 0.0), headers=cav)
    api.http.post("/v1/vehicles/mf-U/reports", json=_report(0.0, 40.0, 0.0), headers=obstacle)
    codes: dict[int, int] = {}
    for i in range(requests):
        body = {"maneuver_id": f"mf-{i}", "obstacle_id": "mf-U"}
        status = api.http.post("/v1/maneuvers", json=body, headers=cav).status_code
        codes[status] = codes.get(status, 0) + 1
    time.sleep(3.0)  # the idle timeout (2 s) and a housekeeping round pass
    ended = api.http.get("/v1/maneuvers/mf-0", headers=api.auditor).json()
    return {
        "held": codes.get(201, 0) == 1 and ended["phase"] == "failed",
        "requests": requests,
        "statuses": codes,
        "idle_maneuver_ended": ended.get("ended_reason"),
    }


def stream_flood(api: Api, server: Server, streams: int) -> dict[str, Any]:
    auth = api.register("sf-1", "HDV")
    token = auth["Authorization"].removeprefix("Bearer ")
    url = server.url.replace("http", "ws") + "/v1/vehicles/sf-1/stream"
    opened, refused = [], 0
    for _ in range(streams):
        link = ws_client.connect(url, subprotocols=["bearer", token])  # type: ignore[list-item]
        try:
            link.send(json.dumps({"type": "report", "report": _report(0.001 * len(opened))}))
            json.loads(link.recv(timeout=5))
            opened.append(link)
        except Exception:  # noqa: BLE001 - closed with 4429
            refused += 1
            link.close()
    rotated = api.http.post("/v1/vehicles/sf-1/credentials", headers=api.operator)
    time.sleep(1.5)  # the re-check (every 0.5 s) closes the streams of the old credential
    closed = 0
    for link in opened:
        try:
            link.recv(timeout=2)
        except Exception:  # noqa: BLE001 - 4401
            closed += 1
        link.close()
    return {
        "held": len(opened) <= 2 and closed == len(opened) and rotated.status_code == 201,
        "streams_tried": streams,
        "streams_open": len(opened),
        "streams_closed_after_rotation": closed,
    }


def slow_clients(api: Api, server: Server, count: int) -> dict[str, Any]:
    address = urlparse(server.url)
    stalled = []
    for _ in range(count):
        sock = socket.create_connection((address.hostname, address.port))
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        stalled.append(sock)
    during = api.http.get("/healthz").status_code
    time.sleep(2.5)  # past the 1 s head deadline
    cut = 0
    for sock in stalled:
        sock.settimeout(2.0)
        try:
            cut += sock.recv(10) == b""
        except OSError:
            cut += 1
        sock.close()
    return {
        "held": during == 200 and cut == count,
        "half_open_connections": count,
        "healthz_while_held": during,
        "cut_off_by_the_server": cut,
    }


def odd_input(api: Api, server: Server) -> dict[str, Any]:
    api.register("oi-1", "HDV")
    nbsp = api.http.get("/v1/config", headers={"Authorization": "Bearer \u00a0".encode()})
    coerced = [
        api.http.post(
            "/v1/wallets/oi-1/top-ups",
            json={"transfer_id": "t", "amount_tokens": amount},
            headers=api.operator,
        ).status_code
        for amount in (True, "5", 2.5)
    ]
    allow = api.http.delete("/v1/vehicles/oi-1", headers=api.operator).headers.get("allow")
    auth = api.register("oi-2", "HDV")
    token = auth["Authorization"].removeprefix("Bearer ")
    url = server.url.replace("http", "ws") + "/v1/vehicles/oi-2/stream"
    with ws_client.connect(url, subprotocols=["bearer", token]) as link:  # type: ignore[list-item]
        link.send("[" * 5000 + "]" * 5000)
        nested = json.loads(link.recv(timeout=5))["status"]
        link.send(json.dumps({"type": "report", "report": _report(0.1)}))
        alive = json.loads(link.recv(timeout=5))["type"] == "ack"
    return {
        "held": nbsp.status_code == 401
        and coerced == [422, 422, 422]
        and allow == "GET, PUT"
        and nested == 422
        and alive,
        "status_nbsp_bearer": nbsp.status_code,
        "status_coerced_amounts": coerced,
        "allow_of_405": allow,
        "nested_frame_status": nested,
        "stream_alive_after": alive,
    }


FAR_AWAY_M = -5_000_000.0
"""Where the attacks' own vehicles drive: far from every paper run's road."""


def _report(t: float, x: float = 0.0, y: float = 0.0) -> dict[str, Any]:
    return {
        "generation_time_s": t,
        "position": {"x_m": FAR_AWAY_M + x, "y_m": y},
        "heading_rad": 0.0,
        "speed_mps": 25.0,
    }


def wallets_total(api: Api, vehicle_ids: list[str]) -> int:
    total = 0
    for vid in vehicle_ids:
        r = api.http.get(f"/v1/wallets/{vid}", headers=api.auditor)
        if r.status_code == 200:
            w = r.json()
            total += w["credits_posted_tokens"] - w["debits_posted_tokens"]
    return total


def _sibling(name: str) -> ModuleType:
    """A module beside this file (its folder is not on the import path: bench/ledger.py
    would shadow the package); it imports this module's helpers under its own name."""
    sys.modules.setdefault("abuse", sys.modules[__name__])
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def run(quick: bool, database_url: str, only: set[str] | None = None) -> dict[str, Any]:
    abuse_trust = _sibling("abuse_trust")

    results: dict[str, Any] = {}
    with (
        schema(database_url) as url,
        embedded_server(database_url=url, environment=SERVICE_SETTINGS) as server,
    ):
        api = Api(server)
        honest = paper_run(api, "h")
        steps: list[tuple[str, Callable[[], dict[str, Any]]]] = [
            ("far_future_report", lambda: far_future(api, honest)),
            ("claim_another_cavs_period", lambda: claim_period(api)),
            ("lying_driver", lambda: lying_driver(api)),
            ("unbounded_bodies", lambda: big_bodies(api, 50 if quick else 500)),
            ("stalled_writer", lambda: stalled_writer(api, url)),
            ("history_flood", lambda: history_flood(api, honest, 20_000 if quick else 100_000)),
            ("maneuver_flood", lambda: maneuver_flood(api, 50 if quick else 200)),
            ("stream_flood_and_rotation", lambda: stream_flood(api, server, 20)),
            ("slow_clients", lambda: slow_clients(api, server, 200 if quick else 2000)),
            ("odd_input", lambda: odd_input(api, server)),
            *abuse_trust.attacks(api, honest, database_url, quick),
            *_sibling("abuse_ledger").attacks(api, url),
        ]
        for name, step in steps:
            if only and name not in only:
                continue
            print(f"- {name}", flush=True)
            try:
                results[name] = step()
            except Exception as exc:  # noqa: BLE001 - an attack that could not be staged
                results[name] = {"held": False, "error": f"{type(exc).__name__}: {exc}"[:300]}
        in_wallets = wallets_total(api, api.registered)
        verify = api.http.get("/v1/ledger/verify", headers=api.auditor).json()
    return {
        "attacks": results,
        **abuse_trust.headline(results),
        "all_held": all(r["held"] for r in results.values()),
        "ledger_verified": bool(verify["clean"]),
        "tokens_created_or_lost": api.issued - (in_wallets + api.charged),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller floods")
    parser.add_argument("--database-url", default=POSTGRES, help="a PostgreSQL URL")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--only", help="run these attacks only (comma-separated names)")
    args = parser.parse_args()
    result = run(args.quick, args.database_url, set(args.only.split(",")) if args.only else None)
    width = max(len(name) for name in result["attacks"])
    for name, figures in result["attacks"].items():
        shown = {k: v for k, v in figures.items() if k not in ("held", "note")}
        print(f"{name.ljust(width)}  {'held' if figures['held'] else 'NOT HELD'}  {shown}")
    print(
        f"max tokens moved by one rogue CAV: {result['max_tokens_moved_by_one_rogue_cav']}; "
        f"liar's charge share with one rogue: {result['liar_charge_share_with_one_rogue']}"
    )
    print(
        f"ledger verified: {result['ledger_verified']}; tokens created or lost: "
        f"{result['tokens_created_or_lost']}; all held: {result['all_held']}"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
