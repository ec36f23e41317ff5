"""The report writer (``app.reports``): batches, a bounded queue, refusals while a queue
stands or the event loop runs late, and how far the service has listened. Time is a
virtual clock the tests advance (``tests/virtual_time.py``)."""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from app.errors import Overloaded
from app.main import create_app
from app.reports import ReportWriter
from registry import Outcome, StateReport
from tests.app.conftest import make_settings
from tests.virtual_time import VirtualTime, settle
from wire.clock import road_time_s

ONE = [StateReport("h1", 0.0, 0.0, 4.0, 0.0, 25.0)]


class InThread:
    """``Records`` over a test's write function, run in a worker thread."""

    def __init__(self, write: Any) -> None:
        self.write = write

    async def record(self, reports: Sequence[StateReport]) -> Any:
        return await asyncio.to_thread(self.write, list(reports))

    async def close(self) -> None:
        pass


def _blocked_write() -> tuple[threading.Event, threading.Event, Any]:
    """(entered, gate, write): the write says it has begun and waits for the gate."""
    entered, gate = threading.Event(), threading.Event()

    def blocked_write(reports: Sequence[StateReport]) -> list[bool]:
        entered.set()
        gate.wait(10.0)
        return [True] * len(reports)

    return entered, gate, blocked_write


def test_the_report_queue_is_bounded() -> None:
    """While a write is under way, at most ``max_queued`` requests wait for the next; one
    more is refused at once (and the waiting ones are all stored once the write is done)."""
    entered, gate, blocked_write = _blocked_write()
    clock = VirtualTime()

    async def scenario() -> None:
        writer = ReportWriter(
            InThread(blocked_write),
            max_wait_s=0.0,
            max_queued=2,
            retry_after_s=3.0,
            timing=clock.timing(),
        )
        writer.start()
        first = asyncio.ensure_future(writer.submit(ONE))
        await asyncio.to_thread(entered.wait, 10.0)  # the writer is inside its write
        queued = [asyncio.ensure_future(writer.submit(ONE)) for _ in range(2)]
        await settle()
        with pytest.raises(Overloaded) as refused:
            await writer.submit(ONE)
        assert refused.value.retry_after_s == 3.0
        gate.set()
        assert [await first, *[await f for f in queued]] == [[True]] * 3
        await writer.stop()

    asyncio.run(scenario())


def test_reports_arriving_together_are_written_as_one_batch() -> None:
    """A report waits ``max_wait_s`` for others to join it: the ones that arrive meanwhile
    are one write; one after the wait is the next."""
    writes: list[int] = []
    clock = VirtualTime()

    def write(reports: Sequence[StateReport]) -> list[Outcome]:
        writes.append(len(reports))
        return [Outcome.STORED] * len(reports)

    async def scenario() -> None:
        writer = ReportWriter(InThread(write), max_wait_s=0.002, timing=clock.timing())
        writer.start()
        together = [asyncio.ensure_future(writer.submit(ONE)) for _ in range(3)]
        await clock.advance(0.0015)
        together.append(asyncio.ensure_future(writer.submit(ONE)))
        await clock.advance(0.001)  # the wait is over: the four are written
        assert [await f for f in together] == [[Outcome.STORED]] * 4
        later = asyncio.ensure_future(writer.submit(ONE))
        await clock.advance(0.003)
        assert await later == [Outcome.STORED]
        assert writes == [4, 1]
        await writer.stop()

    asyncio.run(scenario())


def test_a_standing_queue_refuses_reports_and_a_burst_does_not() -> None:
    """While the oldest report not stored has waited past ``queue_delay_max_s`` for less
    than ``shed_interval_s``, reports are still taken (a burst); once it has stood that
    long, they are refused at once; when the queue has drained, taken again."""
    entered, gate, blocked_write = _blocked_write()
    clock = VirtualTime()

    async def scenario() -> None:
        writer = ReportWriter(
            InThread(blocked_write),
            max_wait_s=0.0,
            queue_delay_max_s=0.02,
            shed_interval_s=0.1,
            timing=clock.timing(),
        )
        writer.start()
        first = asyncio.ensure_future(writer.submit(ONE))
        await asyncio.to_thread(entered.wait, 10.0)
        await clock.advance(0.04)  # the batch in flight is 40 ms old: above the target
        queued = [asyncio.ensure_future(writer.submit(ONE))]
        await clock.advance(0.03)  # above it for 30 ms: still a burst
        queued.append(asyncio.ensure_future(writer.submit(ONE)))
        await settle()
        assert not writer.shedding and writer.refused == 0
        await clock.advance(0.1)  # above it for a whole interval: a standing queue
        with pytest.raises(Overloaded, match="too many reports waiting"):
            await writer.submit(ONE)
        assert writer.shedding
        gate.set()
        assert [await first, *[await f for f in queued]] == [[True]] * 3
        assert await writer.submit(ONE) == [True]  # drained: taken again
        assert not writer.shedding
        await writer.stop()

    asyncio.run(scenario())


def test_a_queue_that_keeps_standing_meets_refusals_more_and_more_often() -> None:
    """CoDel's control law: the n-th refusal comes interval / sqrt(n) after the one
    before, so each 100 ms of a standing queue refuses more arrivals than the last;
    back under the target, none."""
    writer = ReportWriter(
        InThread(lambda reports: [True] * len(reports)),
        queue_delay_max_s=0.02,
        shed_interval_s=0.03,
    )
    writer.batches.calling_since = 0.0  # a batch under way since t = 0 that never ends
    arrivals = [i * 0.001 for i in range(1, 601)]  # one a millisecond for 0.6 s
    refused = [t for t in arrivals if writer._shed(t)]
    assert refused and refused[0] == pytest.approx(0.05, abs=0.0015)  # 20 + 30 ms
    windows = [sum(a <= t < a + 0.1 for t in refused) for a in (0.1, 0.3, 0.5)]
    assert windows[0] < windows[1] < windows[2]
    writer.batches.calling_since = None  # stored: nothing waits
    assert not writer._shed(0.7) and not writer.shedding


def test_a_late_event_loop_refuses_reports_until_it_catches_up() -> None:
    """Several late probes in a row mean the process has no CPU to spare: reports are
    refused at once; one late probe is not overload."""
    clock = VirtualTime()

    async def scenario() -> None:
        writer = ReportWriter(
            InThread(lambda reports: [True] * len(reports)),
            max_wait_s=0.0,
            loop_lag_max_s=0.005,
            timing=clock.timing(),
        )
        writer.start()
        assert await writer.submit(ONE) == [True]
        clock.jump(0.03)  # the loop blocked 30 ms: one late probe
        await clock.advance(0.001)
        assert writer.lag_s > 0.005 and await writer.submit(ONE) == [True]
        for _ in range(3):  # blocked 30 ms at a time: every probe late
            clock.jump(0.03)
            await clock.advance(0.001)
        with pytest.raises(Overloaded) as refused:
            await writer.submit(ONE)
        assert refused.value.retry_after_s == 1.0
        await clock.advance(0.1)  # on time again
        assert writer.lag_s == 0.0
        assert await writer.submit(ONE) == [True]
        await writer.stop()

    asyncio.run(scenario())


def test_a_vehicle_is_heard_by_its_reports_but_not_by_an_implausible_one() -> None:
    """The writer's ``heard`` keeps a vehicle from being declared lost while the service
    lags: a report refused for overload counts, one refused as implausible (a far-future
    time) does not, or one such report would keep its vehicle from ever being lost."""

    def write(reports: list[StateReport]) -> list[Outcome]:
        return [
            Outcome.IMPLAUSIBLE if r.generation_time_s > 1e6 else Outcome.STORED for r in reports
        ]

    async def scenario() -> None:
        writer = ReportWriter(InThread(write), max_wait_s=0.0, timing=VirtualTime().timing())
        writer.start()
        await writer.submit(
            [
                StateReport("h1", 1.0, 0.0, 4.0, 0.0, 25.0),
                StateReport("h2", 1e8, 0.0, 4.0, 0.0, 25.0),
            ]
        )
        assert writer.heard == {"h1": 1.0}

        def overloaded(count: int) -> None:
            raise Overloaded("the service is busy", 1.0)

        writer.admit = overloaded  # type: ignore[method-assign]
        with pytest.raises(Overloaded):
            await writer.submit([StateReport("h3", 2.0, 0.0, 4.0, 0.0, 25.0)])
        assert writer.heard == {"h1": 1.0, "h3": 2.0}
        await writer.stop()

    asyncio.run(scenario())


def test_a_stalled_event_loop_holds_back_how_far_the_service_has_listened() -> None:
    """While the loop is blocked the service hears no one: the road time up to which it
    has been reading its streams stays where the stall began, and moves on after it."""
    clock = VirtualTime()

    async def scenario() -> None:
        writer = ReportWriter(
            InThread(lambda reports: []), loop_lag_max_s=0.02, timing=clock.timing()
        )
        assert writer.listened_s() == math.inf  # no bound before the first probes
        writer.start()
        await clock.advance(0.1)
        before = road_time_s(clock.now)
        assert before - 0.02 <= writer.listened_s() <= before
        clock.jump(0.4)  # the loop stalls: a tick's solve holding it, say
        await settle()
        assert writer.listened_s() <= before
        await clock.advance(0.1)  # on time again: it has read what came meanwhile
        assert writer.listened_s() >= before + 0.4
        await writer.stop()

    asyncio.run(scenario())


def test_a_report_waiting_to_be_stored_holds_back_how_far_the_service_has_listened() -> None:
    entered, gate, blocked_write = _blocked_write()
    clock = VirtualTime()

    async def scenario() -> None:
        writer = ReportWriter(InThread(blocked_write), max_wait_s=0.0, timing=clock.timing())
        writer.start()
        await clock.advance(0.05)
        sent = road_time_s(clock.now)
        first = asyncio.ensure_future(writer.submit([StateReport("h1", 0.0, 0.0, 4.0, 0, 25)]))
        await asyncio.to_thread(entered.wait, 10.0)  # in the batch being written
        second = asyncio.ensure_future(writer.submit([StateReport("h2", 0.0, 0.0, 4.0, 0, 25)]))
        await clock.advance(0.2)  # the loop runs on time all along
        assert writer.listened_s() <= sent
        gate.set()
        assert await first == [True] and await second == [True]
        await clock.advance(0.1)
        assert writer.listened_s() >= sent + 0.2
        await writer.stop()

    asyncio.run(scenario())


def test_the_service_gathers_its_batches_as_configured(tmp_path: Path) -> None:
    """``CCC_REPORT_BATCH_WAIT_S`` is the writer's wait; out of its range, refused."""
    with TestClient(
        create_app(make_settings(tmp_path / "sp.sqlite3", report_batch_wait_s=0))
    ) as api:
        writer: ReportWriter = api.app.state.report_writer  # type: ignore[attr-defined]
        assert writer.batches.max_wait_s == 0
    with pytest.raises(ValidationError, match="report_batch_wait_s"):
        make_settings(tmp_path / "sp.sqlite3", report_batch_wait_s=0.5)
