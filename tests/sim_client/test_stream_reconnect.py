"""The asynchronous stream reconnects as the synchronous one does. A TCP proxy in front of
a service process stands for the load balancer: cutting its connections (no close frame,
as when a replica dies) drops the stream, which is opened again with backoff and sends
the message in flight again; the service holds a report once however often it is sent,
pushes the advice under way on the new connection, refuses a rotated credential (4401,
not retried), and a stream that cannot be opened again gives up after the policy's tries."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
from sqlalchemy import create_engine

from registry import Registry
from sim_client.embedded import Server, embedded_server
from sim_client.sdk import (
    OperatorClient,
    RetryPolicy,
    ServiceUnreachable,
    Unauthorized,
    VehicleClient,
    state_report,
)
from sim_client.sdk.stream import AsyncVehicleStream, VehicleStream
from wire.clock import ClockMode
from wire.schemas import PushedAdvice, ReportAck, StationType

pytestmark = pytest.mark.slow  # a service process
QUICK = RetryPolicy(attempts=3, base_delay_s=0.0, max_delay_s=0.0)
FAR = 5000.0
"""Where the vehicles of the tests without a maneuver drive: out of any S(t) here."""


@dataclass(frozen=True)
class Service:
    server: Server
    database_url: str

    def stored_times(self, vehicle_id: str) -> list[float]:
        """The generation times of the vehicle's reports in the service's history."""
        engine = create_engine(self.database_url)
        try:
            kept = Registry(engine).reports.between([vehicle_id], -1.0, 1e9)
        finally:
            engine.dispose()
        return [r.generation_time_s for r in kept.get(vehicle_id, [])]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    url = f"sqlite:///{tmp_path_factory.mktemp('reconnect') / 'sp.sqlite3'}"
    # a rotated credential closes an open stream within 0.2 s (4401)
    environment = {"CCC_CREDENTIAL_RECHECK_S": "0.2"}
    with embedded_server(database_url=url, environment=environment) as server:
        yield Service(server, url)


Pair = tuple[asyncio.StreamWriter, asyncio.StreamWriter]
"""The vehicle's side of a proxied connection and the service's."""


class Proxy:
    """A TCP proxy to the service on this event loop, which the test cuts."""

    def __init__(self, target: str) -> None:
        host, _, port = target.removeprefix("http://").partition(":")
        self.target = host, int(port)
        self.connections = 0
        """Connections accepted (each a try of the stream to open)."""
        self.refusing = False
        """Cut every new connection at once (no replica left behind the balancer)."""
        self.swallowing = False
        """Cut everything when the service next answers, before the answer reaches the
        vehicle (a replica that died having stored a report, not yet acknowledged)."""
        self.open: list[Pair] = []
        self.server: asyncio.Server | None = None
        self.url = ""

    async def __aenter__(self) -> Proxy:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        self.url = f"http://127.0.0.1:{self.server.sockets[0].getsockname()[1]}"
        return self

    async def __aexit__(self, *_: object) -> None:
        self.cut()
        assert self.server is not None
        self.server.close()
        await self.server.wait_closed()

    def cut(self) -> None:
        """Abort every connection (a reset, no close frame)."""
        for pair in list(self.open):
            self._end(pair)

    def _end(self, pair: Pair) -> None:
        for writer in pair:
            writer.transport.abort()
        if pair in self.open:
            self.open.remove(pair)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        if self.refusing:
            writer.transport.abort()
            return
        up_reader, up_writer = await asyncio.open_connection(*self.target)
        pair = (writer, up_writer)
        self.open.append(pair)
        await asyncio.gather(
            self._pipe(reader, up_writer, pair, answers=False),
            self._pipe(up_reader, writer, pair, answers=True),
            return_exceptions=True,
        )

    async def _pipe(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        pair: Pair,
        answers: bool,
    ) -> None:
        with contextlib.suppress(ConnectionError):
            while data := await reader.read(65536):
                if answers and self.swallowing:
                    self.swallowing = False
                    self.cut()
                    return
                writer.write(data)
                await writer.drain()
        self._end(pair)  # one side ended: so does the other, and only that connection


def operator(service: Service) -> OperatorClient:
    return OperatorClient(service.server.url, service.server.operator_token)


def register(service: Service, station_id: str, kind: StationType = "HDV", **values: float) -> str:
    staff = operator(service)
    try:
        return staff.register(station_id, kind, **values).credential
    finally:
        staff.close()


def rotate(service: Service, station_id: str) -> None:
    staff = operator(service)
    try:
        staff.rotate_credential(station_id)
    finally:
        staff.close()


def test_a_cut_stream_reconnects_and_the_report_in_flight_is_stored_once(
    service: Service,
) -> None:
    credential = register(service, "drop-1")
    first, second = (state_report(t, FAR + 25.0 * t, 4.0, 0.0, 25.0) for t in (0.0, 0.1))

    async def drive() -> tuple[ReportAck, ReportAck, int, int]:
        async with (
            Proxy(service.server.url) as proxy,
            AsyncVehicleStream(proxy.url, "drop-1", credential, reconnect=QUICK) as stream,
        ):
            proxy.swallowing = True  # stored, then cut before the ack comes back
            again = await stream.report(first)
            after = await stream.report(second)
            return again, after, stream.reconnects, proxy.connections

    again, after, reconnects, connections = asyncio.run(drive())
    # sent again on the new connection: the service held it already and ignored it
    assert again == ReportAck(stored=0, ignored=1)
    assert after == ReportAck(stored=1, ignored=0)
    assert reconnects == 1 and connections == 2
    assert service.stored_times("drop-1") == [0.0, 0.1]  # each report once


def test_the_advice_under_way_is_pushed_again_after_a_reconnect(service: Service) -> None:
    """h's stream drops between two ticks; the next push read is the advice of the tick it
    missed, sent as the stream opened again."""
    tokens = {
        "cav-p": register(service, "cav-p", "CAV", desired_speed_mps=30.0),
        "obstacle-p": register(service, "obstacle-p", "obstacle"),
        "hdv-p": register(service, "hdv-p", proclivity=0.5),
    }
    road = {"cav-p": (30.0, 0.0, 23.0), "obstacle-p": (80.0, 0.0, 22.0), "hdv-p": (20.0, 4.0, 26.0)}
    url = service.server.url
    clients = {vid: VehicleClient(url, vid, token) for vid, token in tokens.items()}

    def tick(k: int) -> None:
        t = round(0.1 * k, 1)
        for vid, (x, y, v) in road.items():
            assert clients[vid].report(state_report(t, x + v * t, y, 0.0, v)).stored == 1
        if k == 0:
            clients["cav-p"].request_lane_change("m-push", "obstacle-p", clock=ClockMode.STEPPED)
        assert clients["cav-p"].tick("m-push", t).k == k

    async def drive() -> tuple[object, object, int]:
        async with (
            Proxy(url) as proxy,
            AsyncVehicleStream(proxy.url, "hdv-p", tokens["hdv-p"], reconnect=QUICK) as hdv,
        ):
            tick(0)
            before = await hdv.pushed(timeout_s=30.0)
            proxy.cut()
            tick(1)  # while the stream is down
            after = await hdv.pushed(timeout_s=30.0)
            return before, after, hdv.reconnects

    try:
        before, after, reconnects = asyncio.run(drive())
    finally:
        for client in clients.values():
            client.close()
    assert isinstance(before, PushedAdvice) and before.k == 0
    assert isinstance(after, PushedAdvice) and after.k == 1
    assert after.maneuver_id == "m-push" and after.station_id == "hdv-p"
    assert reconnects == 1


def test_a_rotated_credential_is_refused_and_not_retried(service: Service) -> None:
    """Closed with 4401 by the service: on the open stream (its credential is checked
    again) and on the connection that replaces a dropped one; never tried again."""
    credential = register(service, "rotated-1")
    report = state_report(0.0, FAR, 4.0, 0.0, 25.0)

    async def while_open() -> tuple[int, int]:
        async with (
            Proxy(service.server.url) as proxy,
            AsyncVehicleStream(proxy.url, "rotated-1", credential, reconnect=QUICK) as stream,
        ):
            assert await stream.report(report) == ReportAck(stored=1, ignored=0)
            rotate(service, "rotated-1")
            with pytest.raises(Unauthorized):
                await stream.pushed(timeout_s=30.0)  # the service closes it
            return stream.reconnects, proxy.connections

    assert asyncio.run(while_open()) == (0, 1)

    credential = register(service, "rotated-2")

    async def on_reconnect() -> tuple[int, int]:
        async with (
            Proxy(service.server.url) as proxy,
            AsyncVehicleStream(proxy.url, "rotated-2", credential, reconnect=QUICK) as stream,
        ):
            proxy.cut()
            rotate(service, "rotated-2")
            with pytest.raises(Unauthorized):
                await stream.report(report)
            return stream.reconnects, proxy.connections

    reconnects, connections = asyncio.run(on_reconnect())
    assert connections == 2  # one try, refused; not the policy's three
    assert reconnects == 1  # it opened, and was closed with 4401
    assert service.stored_times("rotated-2") == []


def test_reconnecting_gives_up_after_the_policys_tries(service: Service) -> None:
    credential = register(service, "lost-1")

    async def nothing_behind_the_balancer() -> tuple[str, int, int]:
        async with (
            Proxy(service.server.url) as proxy,
            AsyncVehicleStream(proxy.url, "lost-1", credential, reconnect=QUICK) as stream,
        ):
            proxy.refusing = True
            proxy.cut()
            with pytest.raises(ServiceUnreachable) as raised:
                await stream.report(state_report(0.0, FAR, 4.0, 0.0, 25.0))
            return str(raised.value), stream.reconnects, proxy.connections

    message, reconnects, connections = asyncio.run(nothing_behind_the_balancer())
    assert "report of lost-1: the stream dropped and could not be opened again" in message
    assert "in 3 tries" in message
    assert reconnects == 0 and connections == 1 + QUICK.attempts
    assert service.stored_times("lost-1") == []


def test_a_stream_the_service_closes_at_once_is_not_reopened_for_ever(service: Service) -> None:
    """A third stream of one vehicle is accepted and closed (4429, two per process): each
    close counts against the same tries, so the call ends with the policy's (either
    stream)."""
    credential = register(service, "crowded-1")
    url = service.server.url

    async def third_stream() -> tuple[str, int]:
        async with (
            AsyncVehicleStream(url, "crowded-1", credential),
            AsyncVehicleStream(url, "crowded-1", credential) as second,
            AsyncVehicleStream(url, "crowded-1", credential, reconnect=QUICK) as third,
        ):
            report = state_report(0.0, FAR, 4.0, 0.0, 25.0)
            assert await second.report(report) == ReportAck(stored=1, ignored=0)
            with pytest.raises(ServiceUnreachable) as raised:
                await third.report(report)
            return str(raised.value), third.reconnects

    message, reconnects = asyncio.run(third_stream())
    assert "in 3 tries" in message and "too many streams" in message
    assert reconnects == QUICK.attempts  # opened each time, closed each time

    async def two_held(sync: Callable[[], tuple[str, int]]) -> tuple[str, int]:
        async with (
            AsyncVehicleStream(url, "crowded-1", credential),
            AsyncVehicleStream(url, "crowded-1", credential),
        ):
            return await asyncio.to_thread(sync)

    def the_synchronous_one() -> tuple[str, int]:
        with VehicleStream(url, "crowded-1", credential, reconnect=QUICK) as third:
            with pytest.raises(ServiceUnreachable) as raised:
                third.report(state_report(0.1, FAR, 4.0, 0.0, 25.0))
            return str(raised.value), third.reconnects

    message, reconnects = asyncio.run(two_held(the_synchronous_one))
    assert "in 3 tries" in message and "too many streams" in message
    assert reconnects == QUICK.attempts  # the same bound, shared with VehicleStream
