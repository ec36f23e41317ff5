"""Load on the Social Planner service: N simulated vehicles streaming state reports at 10 Hz.

    python bench/service.py [--quick] [--database-url URL] --json FILE

Starts the service (uvicorn, one worker) in a subprocess on 127.0.0.1 on a fresh SQLite
file (or on --database-url), registers the vehicles, then this process plays them: each
vehicle sends one report every 100 ms over its WebSocket stream (or over REST, one
keep-alive connection per vehicle) and waits for the acknowledgement. Prints sustained
reports/s, p50/p99 latency and the error count per load level; stops by itself (every level
is bounded in time). Loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import websockets

from sim_client.embedded import embedded_server

RATE_HZ = 10.0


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


def report(t: float, i: int) -> dict[str, Any]:
    return {
        "generation_time_s": t,
        "position": {"x_m": 10.0 * i, "y_m": 4.0},
        "heading_rad": 0.0,
        "speed_mps": 25.0,
    }


async def ws_vehicle(
    url: str, token: str, index: int, duration_s: float, latencies: list[float], errors: list[str]
) -> None:
    try:
        async with websockets.connect(
            url, additional_headers={"Authorization": f"Bearer {token}"}, open_timeout=30
        ) as ws:
            start = time.monotonic()
            k = 0
            while (now := time.monotonic()) - start < duration_s:
                sent = time.perf_counter()
                await ws.send(json.dumps({"type": "report", "report": report(k / RATE_HZ, index)}))
                answer = json.loads(await asyncio.wait_for(ws.recv(), timeout=10.0))
                if answer.get("type") == "ack":
                    latencies.append(time.perf_counter() - sent)
                else:
                    errors.append(str(answer)[:200])
                k += 1
                await asyncio.sleep(max(0.0, start + k / RATE_HZ - time.monotonic()))
                del now
    except Exception as exc:  # noqa: BLE001 - a failed connection counts as an error
        errors.append(f"{type(exc).__name__}: {exc}"[:200])


class KeepAliveConnection:
    """A minimal HTTP/1.1 keep-alive client over one asyncio connection: a vehicle's REST
    link. (httpx's async client spends more CPU per request than the service does, so with
    it the load generator, not the service, sets the REST rate on a 2-core machine.)"""

    def __init__(self, base: str) -> None:
        host, port = base.removeprefix("http://").split(":")
        self.host, self.port = host, int(port)
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post_json(self, path: str, body: Any, token: str) -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        data = json.dumps(body).encode()
        head = (
            f"POST {path} HTTP/1.1\r\nHost: {self.host}\r\nAuthorization: Bearer {token}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n\r\n"
        )
        self.writer.write(head.encode() + data)
        await self.writer.drain()
        response = await self.reader.readuntil(b"\r\n\r\n")
        lines = response.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        length = next(
            int(line.split(":", 1)[1])
            for line in lines
            if line.lower().startswith("content-length")
        )
        return status, await self.reader.readexactly(length)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


async def rest_vehicle(
    base: str,
    vid: str,
    token: str,
    index: int,
    duration_s: float,
    latencies: list[float],
    errors: list[str],
) -> None:
    link = KeepAliveConnection(base)
    start = time.monotonic()
    k = 0
    try:
        while time.monotonic() - start < duration_s:
            sent = time.perf_counter()
            try:
                status, body = await asyncio.wait_for(
                    link.post_json(
                        f"/v1/vehicles/{vid}/reports", report(k / RATE_HZ, index), token
                    ),
                    timeout=10.0,
                )
                if status == 200:
                    latencies.append(time.perf_counter() - sent)
                else:
                    errors.append(f"{status}: {body[:200]!r}")
            except (OSError, asyncio.IncompleteReadError, TimeoutError, ValueError) as exc:
                errors.append(f"{type(exc).__name__}: {exc}"[:200])
                link.close()  # a fresh connection for the next report
            k += 1
            await asyncio.sleep(max(0.0, start + k / RATE_HZ - time.monotonic()))
    finally:
        link.close()


async def run_level(
    base: str, transport: str, tokens: dict[str, str], duration_s: float
) -> dict[str, Any]:
    latencies: list[float] = []
    errors: list[str] = []
    ws_base = base.replace("http://", "ws://")
    started = time.monotonic()
    if transport == "websocket":
        await asyncio.gather(
            *(
                ws_vehicle(
                    f"{ws_base}/v1/vehicles/{vid}/stream", token, i, duration_s, latencies, errors
                )
                for i, (vid, token) in enumerate(tokens.items())
            )
        )
    else:
        await asyncio.gather(
            *(
                rest_vehicle(base, vid, token, i, duration_s, latencies, errors)
                for i, (vid, token) in enumerate(tokens.items())
            )
        )
    elapsed = time.monotonic() - started
    ordered = sorted(latencies)

    def quantile(q: float) -> float | None:
        return None if not ordered else 1000 * ordered[min(len(ordered) - 1, int(q * len(ordered)))]

    return {
        "transport": transport,
        "vehicles": len(tokens),
        "offered_per_s": len(tokens) * RATE_HZ,
        "reports_per_s": len(latencies) / elapsed,
        "p50_ms": None if not ordered else 1000 * statistics.median(ordered),
        "p99_ms": quantile(0.99),
        "errors": len(errors),
        "first_errors": errors[:3],
        "duration_s": elapsed,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small load, under a minute")
    parser.add_argument("--database-url", help="default: a fresh SQLite file")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    levels = (50, 200) if args.quick else (100, 300, 1000)
    duration_s = 8.0 if args.quick else 20.0
    url = args.database_url
    backend = "sqlite" if url is None else url.split(":", 1)[0].split("+", 1)[0]
    rows = []
    unlimited = {"CCC_WS_MESSAGES_PER_S": "1000", "CCC_WS_BURST": "1000", "CCC_ENVIRONMENT": "test"}
    with embedded_server(database_url=url, environment=unlimited) as server:
        tokens = asyncio.run(
            register(server.url, server.operator_token, max(levels), f"b{int(time.time())}-")
        )
        for transport in ("websocket", "rest"):
            for count in levels:
                subset = dict(list(tokens.items())[:count])
                row = asyncio.run(run_level(server.url, transport, subset, duration_s))
                row["backend"] = backend
                rows.append(row)
                print(
                    f"{backend:>10} {transport:>9} {count:>5} vehicles: "
                    f"{row['reports_per_s']:8.0f} reports/s of {row['offered_per_s']:6.0f}"
                    f" offered, p50 {row['p50_ms'] or 0:7.1f} ms, "
                    f"p99 {row['p99_ms'] or 0:7.1f} ms, errors {row['errors']}",
                    flush=True,
                )
    # the highest load held: every report answered, none failed; its latency as measured
    held = [r for r in rows if r["errors"] == 0 and r["reports_per_s"] >= 0.95 * r["offered_per_s"]]
    best = max(held, key=lambda r: r["reports_per_s"], default=None)
    summary = {
        "backend": backend,
        "transport": best["transport"] if best else None,
        "vehicles": best["vehicles"] if best else 0,
        "reports_per_s": best["reports_per_s"] if best else 0.0,
        "p50_ms": best["p50_ms"] if best else None,
        "p99_ms": best["p99_ms"] if best else None,
        "errors": sum(r["errors"] for r in rows),
        "target_met": bool(best and best["vehicles"] >= 1000 and (best["p99_ms"] or 1e9) < 50),
        "note": "the highest load level held (>= 95 % of the offered reports answered, no "
        "error); target: 1,000 vehicles at 10 Hz with p99 under 50 ms",
        "levels": rows,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "levels"}))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
