"""Load on the Social Planner service against the stack's own limit, in the same run.

    python bench/service.py [--quick] [--database-url URL] [--generators N] [--replicas N]
                            --json FILE

Starts the SP (uvicorn, one worker) in a subprocess on 127.0.0.1 on a fresh SQLite file
(or on --database-url) and, beside it, the bare echo endpoint of ``bench/echo.py`` (the
same uvicorn, protocols and flags; no parsing beyond the frame, no validation, no
database). Registers the vehicles, then plays them from a load generator of its own
(``bench/loadgen.py``: separate process(es), uvloop, prebuilt frames): each vehicle sends
one report every 100 ms over its WebSocket stream or over REST (one keep-alive connection
per vehicle) and waits for the answer. Every load level is played against the echo
endpoint and then against the SP, with the same vehicles, rate and bytes.

A level is *held* when at least 95 % of the offered reports are answered, none fails, and
p99 is under 50 ms; a refusal (REST 503, stream ``slow_down``) is not an error but is not
an answer either. Per target and transport it reports the highest level held, and
``ratio_vs_echo``: the SP's held reports/s over the echo endpoint's. Prints one line per
level; stops by itself (every level is bounded in time). Loopback only.

``--replicas N`` (PostgreSQL): the SP runs as N replica processes on the database
(``app.cluster``, as ``ccc serve --replicas N``) and the echo endpoint as N processes too;
vehicle i talks to the (i mod N)-th of each, as a balancer in front of them spreads the
connections (the project's own TCP balancer is not in the path: on a road that is the
operator's load balancer).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import loadgen
from echo import echo_server

from app.cluster import Replicas
from sim_client.embedded import embedded_server

RATE_HZ = 10.0
P99_MAX_MS = 50.0
ANSWERED_MIN = 0.95
TRANSPORTS = ("websocket", "rest")


async def register(base: str, operator_token: str, count: int, prefix: str) -> dict[str, str]:
    tokens: dict[str, str] = {}
    headers = {"Authorization": f"Bearer {operator_token}"}
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=30.0) as client:
        for i in range(count):
            vid = f"{prefix}{i}"
            r = await client.post("/v1/vehicles", json={"station_id": vid, "station_type": "HDV"})
            r.raise_for_status()
            tokens[vid] = r.json()["credential"]
    return tokens


def server_counters(bases: list[str]) -> dict[str, float]:
    """The servers' counters so far, summed over them: refused reports by reason
    (``refused_queue``, ``refused_busy``), the batch times' cumulative buckets
    (``batch_le_<bound>``), the collector's passes (``gc<generation>_count`` and
    ``_sum``). The echo endpoint has none."""
    found: dict[str, float] = {}
    for base in bases:
        try:
            text = httpx.get(f"{base}/metrics", timeout=10.0).text
        except httpx.HTTPError:
            continue
        for row in text.splitlines():
            if row.startswith('sp_reports_total{outcome="refused_'):
                key = row.split('"')[1]
            elif row.startswith(("sp_gc_pause_seconds_sum", "sp_gc_pause_seconds_count")):
                generation = row.split('generation="')[1][0]
                key = f"gc{generation}_{row.split('{')[0].rsplit('_', 1)[1]}"
            elif row.startswith("sp_report_batch_seconds_bucket"):
                key = "batch_le_" + row.split('le="')[1].split('"')[0]
            else:
                continue
            found[key] = found.get(key, 0.0) + float(row.rsplit(" ", 1)[1])
    return found


def batch_quantile(counts: dict[str, float], q: float) -> float | None:
    """The upper bound (ms) of the histogram bucket holding the q-quantile of the batch
    times counted in ``counts`` (cumulative ``batch_le_*`` entries)."""
    buckets = sorted(
        (float(k.removeprefix("batch_le_")), v)
        for k, v in counts.items()
        if k.startswith("batch_le_")
    )
    if not buckets or buckets[-1][1] <= 0:
        return None
    total = buckets[-1][1]
    return next(1000 * bound for bound, seen in buckets if seen >= q * total)


def play(spec: dict[str, Any], generators: int) -> dict[str, Any]:
    """One level from ``generators`` processes of the load generator, merged."""
    context = multiprocessing.get_context("spawn")
    shares = [spec["vehicles"][g::generators] for g in range(generators)]
    barrier = context.Barrier(generators) if generators > 1 else None
    results = context.Queue()
    workers = [
        context.Process(target=loadgen.worker, args=({**spec, "vehicles": s}, barrier, results))
        for s in shares
        if s
    ]
    for w in workers:
        w.start()
    parts = [results.get(timeout=spec["duration_s"] + 180) for _ in workers]
    for w in workers:
        w.join(timeout=30)
    failures = [p["failure"] for p in parts if "failure" in p]
    if failures:
        raise RuntimeError(f"the load generator failed: {failures[0]}")
    latencies = sorted(x for p in parts for x in p["latencies"])
    window_s = max(p["window_s"] for p in parts)
    errors = [e for p in parts for e in p["errors"]]
    cores = os.cpu_count() or 1

    def quantile(q: float) -> float | None:
        if not latencies:
            return None
        return 1000 * latencies[min(len(latencies) - 1, int(q * len(latencies)))]

    return {
        "transport": spec["transport"],
        "vehicles": spec["count"],
        "offered_per_s": spec["count"] * RATE_HZ,
        "reports_per_s": len(latencies) / window_s,
        "p50_ms": None if not latencies else 1000 * statistics.median(latencies),
        "p99_ms": quantile(0.99),
        "refused_per_s": sum(p["refused"] for p in parts) / window_s,
        "unanswered_at_end": sum(p["lost"] for p in parts),
        "errors": len(errors),
        "first_errors": errors[:3],
        "duration_s": window_s,
        "loadgen_cpu_share": sum(p["loadgen_cpu_s"] for p in parts) / window_s / cores,
        "server_cpu_share": parts[0]["server_cpu_s"] / window_s / cores,
    }


def held(row: dict[str, Any]) -> bool:
    return (
        row["errors"] == 0
        and row["reports_per_s"] >= ANSWERED_MIN * row["offered_per_s"]
        and (row["p99_ms"] if row["p99_ms"] is not None else 1e9) < P99_MAX_MS
    )


def summarize(rows: list[dict[str, Any]], backend: str) -> dict[str, Any]:
    """The highest level held (over both transports, and per transport)."""

    def best_of(candidates: list[dict[str, Any]]) -> dict[str, Any] | None:
        return max(
            (r for r in candidates if held(r)), key=lambda r: r["reports_per_s"], default=None
        )

    best = best_of(rows)
    per_transport = {}
    for transport in TRANSPORTS:
        top = best_of([r for r in rows if r["transport"] == transport])
        per_transport[transport] = {
            "vehicles": top["vehicles"] if top else 0,
            "reports_per_s": top["reports_per_s"] if top else 0.0,
            "p50_ms": top["p50_ms"] if top else None,
            "p99_ms": top["p99_ms"] if top else None,
        }
    websocket = per_transport["websocket"]
    return {
        "backend": backend,
        "transport": best["transport"] if best else None,
        "vehicles": best["vehicles"] if best else 0,
        "reports_per_s": best["reports_per_s"] if best else 0.0,
        "p50_ms": best["p50_ms"] if best else None,
        "p99_ms": best["p99_ms"] if best else None,
        "errors": sum(r["errors"] for r in rows),
        "target_met": websocket["vehicles"] >= 1000,
        "held": per_transport,
        "note": "the highest load level held (>= 95 % of the offered reports answered, no "
        "error, p99 under 50 ms); target: 1,000 vehicles at 10 Hz over WebSocket",
        "levels": rows,
    }


def line(target: str, row: dict[str, Any]) -> str:
    reasons = ", ".join(f"{k} {v:.0f}" for k, v in sorted(row.get("refused_by", {}).items()))
    gc = row.get("gc") or {}
    if gc.get("gc2_count"):
        reasons += (
            f"; full collections {gc['gc2_count']:.0f},"
            f" {1000 * gc['gc2_sum'] / gc['gc2_count']:.0f} ms each"
        )
    if row.get("batch_ms_p99_bucket") is not None:
        reasons += (
            f"; batches p50 <= {row['batch_ms_p50_bucket']:g} ms,"
            f" p99 <= {row['batch_ms_p99_bucket']:g} ms"
        )
    return (
        f"{target:>14} {row['transport']:>9} {row['vehicles']:>5} vehicles: "
        f"{row['reports_per_s']:7.0f}/s of {row['offered_per_s']:6.0f}, "
        f"refused {row['refused_per_s']:6.0f}/s, p50 {row['p50_ms'] or 0:6.1f} ms, "
        f"p99 {row['p99_ms'] or 0:7.1f} ms, errors {row['errors']}, "
        f"cpu loadgen {row['loadgen_cpu_share']:.0%} server {row['server_cpu_share']:.0%}"
        f"{' held' if held(row) else ''}{f' (refused: {reasons})' if reasons else ''}"
    )


@contextlib.contextmanager
def servers(
    url: str | None, replicas: int, environment: dict[str, str]
) -> Iterator[tuple[tuple[list[str], list[int]], tuple[list[str], list[int]], str]]:
    """The SP's and the echo endpoint's processes: their URLs and pids, and the operator
    token."""
    with contextlib.ExitStack() as stack:
        echoes = [stack.enter_context(echo_server()) for _ in range(replicas)]
        echo = ([u for u, _ in echoes], [p for _, p in echoes])
        if replicas == 1:
            sp = stack.enter_context(embedded_server(database_url=url, environment=environment))
            yield ([sp.url], [sp.pid]), echo, sp.operator_token
            return
        if url is None or not url.startswith("postgresql"):
            raise SystemExit("error: --replicas needs --database-url postgresql+psycopg://...")
        token = "operator-token-of-the-service-bench-0123456789"
        env = {
            **environment,
            "CCC_OPERATOR_TOKEN": token,
            "CCC_AUDITOR_TOKEN": "auditor-token-of-the-service-bench-012345678",
        }
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="sp-bench-")))
        cluster = stack.enter_context(Replicas(replicas, url, env, folder, restart=False))
        urls = [f"http://127.0.0.1:{r.port}" for r in cluster.replicas]
        pids = [r.process.pid for r in cluster.replicas if r.process is not None]
        yield (urls, pids), echo, token


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer, shorter levels")
    parser.add_argument("--database-url", help="default: a fresh SQLite file")
    parser.add_argument("--generators", type=int, default=1, help="load generator processes")
    parser.add_argument("--levels", help="comma-separated vehicle counts (overrides)")
    parser.add_argument("--duration", type=float, help="seconds per level (overrides)")
    parser.add_argument("--transports", default=",".join(TRANSPORTS))
    parser.add_argument("--replicas", type=int, default=1, help="SP (and echo) processes")
    parser.add_argument(
        "--ignore-retry-after",
        action="store_true",
        help="refused vehicles send their next report when due, not after "
        "the refusal's Retry-After (the SDK waits)",
    )
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    levels = (100, 300, 1000) if args.quick else (100, 300, 600, 1000, 1500, 2000)
    if args.levels:
        levels = tuple(int(x) for x in args.levels.split(","))
    duration_s = args.duration or (8.0 if args.quick else 20.0)
    transports = tuple(args.transports.split(","))
    url = args.database_url
    backend = "sqlite" if url is None else url.split(":", 1)[0].split("+", 1)[0]
    rows: dict[str, list[dict[str, Any]]] = {"sp": [], "echo": []}
    unlimited = {"CCC_WS_MESSAGES_PER_S": "1000", "CCC_WS_BURST": "1000", "CCC_ENVIRONMENT": "test"}
    epoch = time.time()
    with servers(url, args.replicas, unlimited) as (sp, echo, operator_token):
        tokens = asyncio.run(register(sp[0][0], operator_token, max(levels), f"b{int(epoch)}-"))
        vehicles = [(vid, token, i) for i, (vid, token) in enumerate(tokens.items())]
        for transport in transports:
            for count in levels:
                for target, (bases, pids) in (("echo", echo), (backend, sp)):
                    spec = {
                        "urls": bases,
                        "server_pids": pids,
                        "transport": transport,
                        "vehicles": vehicles[:count],
                        "count": count,
                        "rate_hz": RATE_HZ,
                        "duration_s": duration_s,
                        "time_offset_s": time.time() - epoch,
                        "retry_after": not args.ignore_retry_after,
                    }
                    before = server_counters(bases) if target != "echo" else {}
                    row = play(spec, args.generators)
                    after = server_counters(bases) if target != "echo" else {}
                    moved = {k: v - before.get(k, 0.0) for k, v in after.items()}
                    row["refused_by"] = {
                        k.removeprefix("refused_"): v
                        for k, v in moved.items()
                        if k.startswith("refused_")
                    }
                    row["gc"] = {k: v for k, v in moved.items() if k.startswith("gc")}
                    row["batch_ms_p50_bucket"] = batch_quantile(moved, 0.5)
                    row["batch_ms_p99_bucket"] = batch_quantile(moved, 0.99)
                    rows["echo" if target == "echo" else "sp"].append(row)
                    print(line(target, row), flush=True)
    summary = summarize(rows["sp"], backend)
    summary["echo"] = summarize(rows["echo"], "none")
    summary["ratio_vs_echo"] = {
        t: (
            summary["held"][t]["reports_per_s"] / summary["echo"]["held"][t]["reports_per_s"]
            if summary["echo"]["held"][t]["reports_per_s"]
            else None
        )
        for t in transports
    }
    every = rows["sp"] + rows["echo"]
    summary["loadgen_cpu_share"] = max(r["loadgen_cpu_share"] for r in every)
    summary["generators"] = args.generators
    summary["replicas"] = args.replicas
    summary["cores"] = os.cpu_count()
    summary["retry_after_honoured"] = not args.ignore_retry_after
    shown = {k: v for k, v in summary.items() if k not in ("levels", "echo")}
    print(json.dumps(shown | {"echo_held": summary["echo"]["held"]}))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
