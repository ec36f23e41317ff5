"""The load generator of ``bench/service.py``: N vehicles, each sending one state report
every 1/rate s and waiting for its answer, over WebSocket or REST, as cheaply as Python
can: its own process(es), uvloop when installed, plain asyncio protocols (no coroutine per
message), every frame and request built before the measured window (a WebSocket frame is
masked with the zero key, which RFC 6455 allows, so a prebuilt frame is sent as it is).

The same code, with the same vehicles, rate and bytes, is played against the bare echo
endpoint (``bench/echo.py``) and the SP. It reports the answers, their latencies, the
refusals (REST 503, stream ``slow_down``), the errors, its own CPU time and the server's.

A refused vehicle waits as the SDK does (``sim_client.sdk``): its next report goes no
sooner than the refusal's ``Retry-After`` (REST) or ``retry_after_s`` (stream) from the
refusal, the reports due meanwhile are skipped (offered, not answered). With
``"retry_after": false`` in the spec it sends the next report when it is due, as before.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import time
from typing import Any

MASK = b"\x00\x00\x00\x00"
REPORT = (
    '{"type": "report", "report": {"generation_time_s": %.3f, "position": {"x_m": %.1f, '
    '"y_m": 4.0}, "heading_rad": 0.0, "speed_mps": 25.0}}'
)
"""A stream message; over REST the body is its inner ``report`` object."""
RETRY_AFTER_S = re.compile(rb'"retry_after_s":\s*([0-9.]+)')
TIMEOUT_S = 10.0
GRACE_S = 2.0


def ws_frame(text: str) -> bytes:
    data = text.encode()
    size = len(data)
    head = bytes([0x81, 0x80 | size]) if size < 126 else bytes([0x81, 0xFE]) + size.to_bytes(2)
    return head + MASK + data


def report_times(
    offset_s: float, index: int, count: int, rate_hz: float, frames: int
) -> list[float]:
    return [offset_s + (k + index / count) / rate_hz for k in range(frames)]


class Tally:
    """What one level measured, shared by its vehicles."""

    def __init__(self) -> None:
        self.latencies: list[float] = []
        self.refused = 0
        self.errors: list[str] = []
        self.running = True

    def error(self, text: str) -> None:
        self.errors.append(text[:200])


class Vehicle(asyncio.Protocol):
    """One vehicle's connection: sends ``frames[k]`` at ``start + (k + phase) / rate``, one
    in flight at a time (a late answer delays the next report, it never piles them up)."""

    def __init__(self, tally: Tally, opening: bytes, frames: list[bytes], phase_s: float) -> None:
        self.tally, self.opening, self.frames, self.phase_s = tally, opening, frames, phase_s
        self.transport: asyncio.Transport | None = None
        self.buffer = bytearray()
        self.opened: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.k, self.sent_at, self.waiting = 0, 0.0, False
        self.start, self.step_s = 0.0, 0.1
        self.host = ""
        """The server's ``host:port`` it talks to."""
        self.honour_retry_after = True

    def connection_made(self, transport: Any) -> None:
        self.transport = transport
        if self.opening:
            transport.write(self.opening)
        else:
            self.opened.set_result(None)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.opened.done():
            self.opened.set_exception(ConnectionError(f"closed while opening: {exc!r}"))
        elif self.tally.running:
            self.tally.error(f"connection lost: {exc!r}")
        self.transport = None

    def begin(self, start: float, step_s: float) -> None:
        self.start, self.step_s = start, step_s
        asyncio.get_running_loop().call_at(start + self.phase_s, self.send)

    def send(self) -> None:
        if not self.tally.running or self.transport is None or self.k >= len(self.frames):
            return
        self.sent_at = time.perf_counter()
        self.waiting = True
        self.transport.write(self.frames[self.k])
        self.k += 1

    def answered(self, outcome: str, retry_after_s: float = 0.0) -> None:
        if not self.waiting:
            self.tally.error("an answer nobody asked for")
            return
        self.waiting = False
        loop = asyncio.get_running_loop()
        if outcome == "ok":
            self.tally.latencies.append(time.perf_counter() - self.sent_at)
        elif outcome == "refused":
            self.tally.refused += 1
            if self.honour_retry_after and retry_after_s > 0:
                back = loop.time() + retry_after_s  # as the SDK: nothing sent before it
                while self.start + self.phase_s + self.k * self.step_s < back:
                    self.k += 1
        due = self.start + self.phase_s + self.k * self.step_s
        if due <= loop.time():
            self.send()
        else:
            loop.call_at(due, self.send)


class WsVehicle(Vehicle):
    def data_received(self, data: bytes) -> None:
        self.buffer += data
        if not self.opened.done():
            end = self.buffer.find(b"\r\n\r\n")
            if end < 0:
                return
            head = bytes(self.buffer[:end])
            del self.buffer[: end + 4]
            if b" 101 " not in head.split(b"\r\n", 1)[0]:
                self.opened.set_exception(ConnectionError(head[:200].decode("latin-1")))
                return
            self.opened.set_result(None)
        self._frames()

    def _frames(self) -> None:
        buffer = self.buffer
        while len(buffer) >= 2:
            opcode, size, start = buffer[0] & 0x0F, buffer[1] & 0x7F, 2
            if size == 126:
                if len(buffer) < 4:
                    return
                size, start = int.from_bytes(buffer[2:4]), 4
            elif size == 127:
                if len(buffer) < 10:
                    return
                size, start = int.from_bytes(buffer[2:10]), 10
            if len(buffer) < start + size:
                return
            payload = bytes(buffer[start : start + size])
            del buffer[: start + size]
            self._frame(opcode, payload)

    def _frame(self, opcode: int, payload: bytes) -> None:
        if opcode == 0x1:
            if b'"ack"' in payload[:24]:
                self.answered("ok")
            elif b'"slow_down"' in payload[:32]:
                found = RETRY_AFTER_S.search(payload)
                self.answered("refused", float(found.group(1)) if found else 0.0)
            else:
                self.tally.error(payload.decode(errors="replace"))
                self.answered("error")
        elif opcode == 0x9 and self.transport is not None:  # ping: pong, same payload
            self.transport.write(bytes([0x8A, 0x80 | len(payload)]) + MASK + payload)
        elif opcode == 0x8 and self.tally.running:
            self.tally.error(f"closed by the server: {payload[2:].decode(errors='replace')}")


class RestVehicle(Vehicle):
    def data_received(self, data: bytes) -> None:
        self.buffer += data
        while True:
            end = self.buffer.find(b"\r\n\r\n")
            if end < 0:
                return
            head = bytes(self.buffer[:end]).decode("latin-1").split("\r\n")
            length = next(
                (int(h.split(":", 1)[1]) for h in head if h.lower().startswith("content-length")),
                0,
            )
            if len(self.buffer) < end + 4 + length:
                return
            body = bytes(self.buffer[end + 4 : end + 4 + length])
            del self.buffer[: end + 4 + length]
            status = int(head[0].split()[1])
            if status == 200:
                self.answered("ok")
            elif status == 503:
                after = next(
                    (h.split(":", 1)[1] for h in head if h.lower().startswith("retry-after")), ""
                )
                self.answered("refused", float(after) if after.strip().isdigit() else 0.0)
            else:
                self.tally.error(f"{status}: {body[:150]!r}")
                self.answered("error")


def _ws_opening(host: str, path: str, token: str) -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    return (
        f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        f"Authorization: Bearer {token}\r\n\r\n"
    ).encode()


def _rest_request(host: str, path: str, token: str, body: str) -> bytes:
    data = body.encode()
    return (
        f"POST {path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {token}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n\r\n"
    ).encode() + data


def targets(spec: dict[str, Any]) -> list[str]:
    """The servers' ``host:port``: vehicle i talks to the (i mod n)-th (several processes
    of one service, as a balancer in front of them spreads the connections)."""
    return [u.removeprefix("http://") for u in spec.get("urls") or [spec["url"]]]


def build(spec: dict[str, Any], tally: Tally) -> list[Vehicle]:
    """Every vehicle with all its frames, before anything is measured."""
    hosts = targets(spec)
    count, rate = spec["count"], spec["rate_hz"]
    frames_each = int(spec["duration_s"] * rate) + 2
    vehicles: list[Vehicle] = []
    for vid, token, index in spec["vehicles"]:
        host = hosts[index % len(hosts)]
        times = report_times(spec["time_offset_s"], index, count, rate, frames_each)
        texts = [REPORT % (t, 10.0 * index) for t in times]
        phase_s = index / count / rate
        if spec["transport"] == "websocket":
            opening = _ws_opening(host, f"/v1/vehicles/{vid}/stream", token)
            vehicles.append(WsVehicle(tally, opening, [ws_frame(x) for x in texts], phase_s))
        else:
            path = f"/v1/vehicles/{vid}/reports"
            bodies = [x[x.index('"report": ') + 10 : -1] for x in texts]
            requests = [_rest_request(host, path, token, b) for b in bodies]
            vehicles.append(RestVehicle(tally, b"", requests, phase_s))
        vehicles[-1].host = host
        vehicles[-1].honour_retry_after = spec.get("retry_after", True)
    return vehicles


def _cpu_of(pid: int) -> float:
    """A process's user + system CPU seconds (Linux)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _servers_cpu(pids: list[int]) -> float:
    return sum(_cpu_of(pid) for pid in pids)


async def _connect(vehicles: list[Vehicle]) -> None:
    loop = asyncio.get_running_loop()
    gate = asyncio.Semaphore(100)

    async def one(vehicle: Vehicle) -> None:
        host, port = vehicle.host.split(":")
        async with gate:
            await loop.create_connection(lambda: vehicle, host, int(port))
            await asyncio.wait_for(vehicle.opened, 30.0)

    await asyncio.gather(*(one(v) for v in vehicles))


async def _level(spec: dict[str, Any], barrier: Any) -> dict[str, Any]:
    tally = Tally()
    vehicles = build(spec, tally)
    await _connect(vehicles)
    if barrier is not None:
        barrier.wait(60)
    loop = asyncio.get_running_loop()
    pids = spec.get("server_pids") or [spec["server_pid"]]
    cpu0, server0, wall0 = time.process_time(), _servers_cpu(pids), time.monotonic()
    start = loop.time() + 0.05
    for vehicle in vehicles:
        vehicle.begin(start, 1.0 / spec["rate_hz"])
    await asyncio.sleep(spec["duration_s"] + 0.05)
    tally.running = False
    cpu, server, wall = time.process_time() - cpu0, _servers_cpu(pids) - server0, 0.0
    wall = time.monotonic() - wall0
    late = time.monotonic() + GRACE_S
    while any(v.waiting for v in vehicles) and time.monotonic() < late:
        await asyncio.sleep(0.05)
    lost = sum(v.waiting for v in vehicles)
    for vehicle in vehicles:
        if vehicle.transport is not None:
            vehicle.transport.close()
    return {
        "latencies": tally.latencies,
        "refused": tally.refused,
        "errors": tally.errors,
        "lost": lost,
        "window_s": wall,
        "loadgen_cpu_s": cpu,
        "server_cpu_s": server,
    }


def run_level(spec: dict[str, Any], barrier: Any = None) -> dict[str, Any]:
    """One load level in this process (the entry point of a generator process)."""
    try:
        import uvloop

        runner = uvloop.run
    except ImportError:  # pragma: no cover - the bench runs without it too, slower
        runner = asyncio.run
    return runner(_level(spec, barrier))


def worker(spec: dict[str, Any], barrier: Any, results: Any) -> None:
    try:
        results.put(run_level(spec, barrier))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, never lost
        if barrier is not None:
            barrier.abort()
        results.put({"failure": f"{type(exc).__name__}: {exc}"})


if __name__ == "__main__":  # a smoke run: python bench/loadgen.py SPEC.json
    import sys

    print(
        json.dumps(
            {k: v for k, v in run_level(json.load(open(sys.argv[1]))).items() if k != "latencies"}
        )
    )
